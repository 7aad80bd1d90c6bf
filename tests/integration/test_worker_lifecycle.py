"""A worker's life outside the happy path: no learner yet, a learner that comes later, signals."""

from __future__ import annotations

import signal
import subprocess
import time

import pytest

from tests.integration.helpers import (
    LearnerThread,
    cli,
    free_port,
    learner_options,
    read_summary,
    terminate,
    wait_for,
)

WAIT_S = 300.0
"""Bound on each wait for an event: only a hang reaches it, however busy the machine is."""
EXIT_S = 60.0
"""Bound on a process's exit once it is told to stop: only a hang reaches it."""


def _worker(tmp_path, port: int, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        cli(
            "dfd-worker",
            "--connect",
            f"tcp/127.0.0.1:{port}",
            "--run-id",
            "test",
            "--workers",
            "1",
            *extra,
        ),
        stdout=(tmp_path / "worker.log").open("w"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
@pytest.mark.parametrize("procs", ["1", "2"])
def test_worker_without_learner_waits_and_exits_on_signal(tmp_path, sig, procs):
    port = free_port()
    proc = _worker(tmp_path, port, "--workers", procs)
    try:
        assert wait_for(
            lambda: "waiting for the learner" in (tmp_path / "worker.log").read_text(),
            timeout=WAIT_S,
        ), (tmp_path / "worker.log").read_text()
        proc.send_signal(sig)
        code = proc.wait(timeout=EXIT_S)
        assert code == 0, (tmp_path / "worker.log").read_text()
    finally:
        if proc.poll() is None:
            terminate(proc)


def test_worker_gives_up_after_wait_s(tmp_path):
    port = free_port()
    proc = _worker(tmp_path, port, "--wait-s", "3")
    try:
        assert proc.wait(timeout=WAIT_S) == 1
    finally:
        if proc.poll() is None:
            terminate(proc)
    assert "could not connect" in (tmp_path / "worker.log").read_text()


@pytest.mark.slow
def test_worker_started_before_the_learner_joins_when_it_comes(tmp_path):
    port = free_port()
    proc = _worker(tmp_path, port, "--envs-per-worker", "2")
    try:
        assert wait_for(
            lambda: "waiting for the learner" in (tmp_path / "worker.log").read_text(),
            timeout=WAIT_S,
        )
        opts = learner_options(tmp_path, port, total_timesteps=10_000, policy="linear")
        learner = LearnerThread(opts).start()
        assert learner.join(timeout=WAIT_S) == 0
        assert proc.wait(timeout=EXIT_S) == 0  # the end-of-run message
    finally:
        if proc.poll() is None:
            terminate(proc)
    summary = read_summary(opts.resolved_run_dir)
    assert summary["completed"] and len(summary["results_by_worker"]) == 1


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process and its children so far (from /proc)."""
    import os

    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    ticks = sum(int(x) for x in fields[11:15])  # utime stime cutime cstime
    return ticks / os.sysconf("SC_CLK_TCK")


@pytest.mark.slow
def test_worker_pauses_while_the_learner_is_gone_and_resumes_with_it(tmp_path):
    port = free_port()
    run_dir = tmp_path / "run"
    learner_cmd = cli(
        "dfd-learner",
        "serve",
        "--env",
        "InvertedPendulum-v5",
        "--run-dir",
        str(run_dir),
        "--run-id",
        "test",
        "--listen",
        f"tcp/127.0.0.1:{port}",
        "--noise-size",
        "4194304",
        "--total-timesteps",
        "5e7",
        "--policy",
        "linear",
        "--progress",
        "log",
    )
    log = (tmp_path / "learner.log").open("w")
    learner = subprocess.Popen(
        learner_cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
    )
    worker = _worker(tmp_path, port, "--envs-per-worker", "2", "--pause-after-s", "3")
    wlog = tmp_path / "worker.log"
    try:
        assert wait_for(lambda: " on run " in wlog.read_text(), timeout=WAIT_S), wlog.read_text()
        learner.send_signal(signal.SIGKILL)
        learner.wait(timeout=10)
        assert wait_for(lambda: "pausing until it is back" in wlog.read_text(), timeout=WAIT_S)
        before = _cpu_s(worker.pid)
        time.sleep(3.0)
        idle_cpu = _cpu_s(worker.pid) - before
        assert idle_cpu < 1.0, f"a paused worker used {idle_cpu:.2f} CPU s in 3 s"
        learner = subprocess.Popen(
            [*learner_cmd, "--resume"], stdout=log, stderr=subprocess.STDOUT, start_new_session=True
        )
        assert wait_for(lambda: "resuming" in wlog.read_text(), timeout=WAIT_S), wlog.read_text()
        # stepping again: it uses a CPU second (within 2 s on an idle machine, later on a busy one)
        before = _cpu_s(worker.pid)
        assert wait_for(lambda: _cpu_s(worker.pid) - before > 1.0, timeout=WAIT_S), (
            "the worker did not start stepping again"
        )
    finally:
        for p in (learner, worker):
            if p.poll() is None:
                terminate(p)
        log.close()


def test_a_worker_whose_noise_table_differs_refuses_the_run(tmp_path):
    """The learner's run config carries its table's digest; a worker mapping another table (here
    a file of the right name and size in its DFD_NOISE_DIR, one entry changed) exits 1 and says
    why, instead of sending results whose seeds name other ε."""
    import os

    import numpy as np

    from dfd.protocol.noise import NoiseTable

    port = free_port()
    opts = learner_options(tmp_path, port, total_timesteps=10**9)
    noise_dir = tmp_path / "noise"
    noise_dir.mkdir()
    good = NoiseTable.shared(opts.noise_seed, opts.noise_size)
    bad = good.data.copy()
    bad[12345] += np.float32(1.0)
    bad.tofile(noise_dir / f"dfd-noise-{opts.noise_seed}-{opts.noise_size}.f32")
    learner = LearnerThread(opts).start()
    proc = subprocess.Popen(
        cli("dfd-worker", "--connect", f"tcp/127.0.0.1:{port}", "--run-id", "test",
            "--workers", "1", "--wait-s", "60"),
        stdout=(tmp_path / "worker.log").open("w"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
        env={**os.environ, "DFD_NOISE_DIR": str(noise_dir)},
    )  # fmt: skip
    try:
        assert proc.wait(timeout=WAIT_S) == 1, (tmp_path / "worker.log").read_text()
    finally:
        if proc.poll() is None:
            terminate(proc)
        learner.stop_event.set()
        assert learner.join(timeout=WAIT_S) == 0
    log = (tmp_path / "worker.log").read_text()
    assert "noise table" in log and "is not the learner's" in log, log
    assert good.digest() in log
    assert not read_summary(tmp_path / "run")["results_by_worker"]


@pytest.mark.slow
def test_a_worker_keeps_stepping_for_a_learner_slower_than_its_pause(tmp_path):
    """A learner that takes longer an update than --pause-after-s (here: a batch it will not fill
    within the test) still repeats θ every few seconds; those repeats say it is up, so the worker
    neither pauses nor fetches θ again, and keeps stepping."""
    port = free_port()
    learner = subprocess.Popen(
        cli(
            "dfd-learner", "serve", "--env", "InvertedPendulum-v5", "--run-dir",
            str(tmp_path / "run"), "--run-id", "test", "--listen", f"tcp/127.0.0.1:{port}",
            "--noise-size", "4194304", "--total-timesteps", "5e7", "--policy", "linear",
            "--batch-size", "1000000", "--keyframe-every", "500", "--theta-delta", "replay",
            "--progress", "log",
        ),
        stdout=(tmp_path / "learner.log").open("w"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )  # fmt: skip
    worker = _worker(tmp_path, port, "--envs-per-worker", "2", "--pause-after-s", "5")
    wlog = tmp_path / "worker.log"
    try:
        assert wait_for(lambda: " on run " in wlog.read_text(), timeout=WAIT_S), wlog.read_text()
        time.sleep(16.0)  # three pause windows without a new θ; the learner repeats every 2 s
        worker.send_signal(signal.SIGINT)
        assert worker.wait(timeout=60) == 0
    finally:
        for p in (learner, worker):
            if p.poll() is None:
                terminate(p)
    text = wlog.read_text()
    assert "pausing until it is back" not in text, text[-3000:]
    followed = [line for line in text.splitlines() if "followed θ:" in line]
    assert len(followed) == 1, text[-3000:]
    counts = {
        name: int(n)
        for n, name in (
            part.strip().split(" ", 1) for part in followed[0].split("followed θ:", 1)[1].split(",")
        )
    }
    # the learner's repeats of the θ it held: keyframes before the first update
    assert counts["stale"] + counts["beats"] >= 3, followed
    assert counts["behind"] == 0, followed
    assert counts["queries"] <= 3, followed  # its first fetches only, none for a pause
