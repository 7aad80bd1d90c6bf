"""`dfd-learner serve` on a real terminal (a pty): the rich bar; SIGINT gives the terminal back.

The learner and its two local workers run as a user would start them, with stdout and stderr on
a pseudo-terminal, so `--progress auto` draws the bar. After a few updates the test sends SIGINT
to the learner: it must exit 0, leave the cursor shown, and the workers' log lines and its own
must have been printed (above the bar, not through it).
"""

from __future__ import annotations

import os
import pty
import re
import signal
import subprocess
import threading

import pytest

from tests.integration.helpers import (
    SMALL_NOISE,
    cli,
    free_port,
    read_metrics,
    terminate,
    wait_for,
)

WAIT_S = 300.0
"""Bound on each wait: only a hang reaches it, however busy the machine is."""
HIDE, SHOW = b"\x1b[?25l", b"\x1b[?25h"


@pytest.mark.slow
def test_bar_on_a_terminal_and_sigint_gives_the_terminal_back(tmp_path):
    port = free_port()
    run_dir = tmp_path / "run"
    master, slave = pty.openpty()
    out = bytearray()

    def read() -> None:  # drained all along: a full pty would block the learner's writes
        while True:
            try:
                data = os.read(master, 65536)
            except OSError:  # EIO once every holder of the slave side has closed it
                return
            if not data:
                return
            out.extend(data)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    env = {**os.environ, "COLUMNS": "200", "TERM": "xterm-256color"}
    env.pop("NO_COLOR", None)
    learner = subprocess.Popen(
        cli(
            "dfd-learner", "serve", "--env", "InvertedPendulum-v5", "--local-workers", "2",
            "--total-timesteps", "5e7", "--run-dir", str(run_dir),
            "--listen", f"tcp/127.0.0.1:{port}", "--noise-size", str(SMALL_NOISE),
            "--batch-size", "20", "--eval-every", "2", "--eval-episodes", "2", "--hidden", "16,16",
        ),
        stdin=subprocess.DEVNULL,
        stdout=slave,
        stderr=slave,
        env=env,
        start_new_session=True,
    )  # fmt: skip
    os.close(slave)
    try:
        assert wait_for(
            lambda: (run_dir / "metrics.jsonl").exists() and len(read_metrics(run_dir)) >= 20,
            timeout=WAIT_S,
        ), bytes(out).decode(errors="replace")[-2000:]
        # both workers in the bar: on a busy machine a worker's link can drop and come back, and
        # the bar counts the workers whose status is fresh, so wait for it rather than assume it
        assert wait_for(
            lambda: b" updates" in out and b"env steps/s" in out and b"2 workers" in out,
            timeout=WAIT_S,
        ), bytes(out).decode(errors="replace")[-2000:]
        learner.send_signal(signal.SIGINT)
        assert learner.wait(timeout=WAIT_S) == 0, bytes(out).decode(errors="replace")[-2000:]
    finally:
        if learner.poll() is None:
            terminate(learner)
    reader.join(timeout=WAIT_S)  # EOF once the learner and its workers have all exited
    assert not reader.is_alive(), "a process still holds the terminal"
    os.close(master)
    text = bytes(out)
    # the bar was drawn with the run's figures, and the cursor it hid is shown again at the end
    assert HIDE in text and text.rfind(SHOW) > text.rfind(HIDE)
    plain = re.sub(rb"\x1b\[[0-9;?]*[A-Za-z]", b"", text).decode(errors="replace")
    assert re.search(r"[\d,]+/50,000,000 steps", plain), plain[-2000:]
    assert re.search(r"\d+ updates", plain) and "env steps/s" in plain and "2 workers" in plain
    # what was logged meanwhile came through whole: the workers' lines and the learner's last
    assert re.search(r"worker\[\d+\] INFO worker \S+ on run run: InvertedPendulum-v5", plain)
    ended = re.search(r"run run ended \(SIGINT\): [\d,]+ updates, .*", plain)
    assert ended, plain[-2000:]
    # its figures rounded: a rate to 3 significant figures, the return to one decimal
    assert re.search(
        r"[\d,]+ timesteps, [\d,.]+ env steps/s, final eval (-|-?\d+\.\d) "
        r"\(mean of \d+ evaluations in timesteps 0-[\d,]+\)\s*$",
        ended[0],
    )
    assert re.search(r"worker \S+ exits: \d+ episodes", plain), plain[-2000:]
