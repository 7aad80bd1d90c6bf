"""`dfd-learner serve --tensorboard DIR` with a real local worker, stopped by SIGINT and resumed.

The learner runs as a process on InvertedPendulum-v5 over TCP on 127.0.0.1, first with a worker
process of the test's own. Once that worker is paused (SIGSTOP: no results, so no new rows) the
running learner's event file must come to hold every metrics.jsonl row by its periodic flush
alone, field by field, stepped by timesteps. After SIGINT it must still hold them all: the writer
was closed on the way out. The run is then resumed with `--local-workers 1`, the directory given
this time by DFD_TENSORBOARD: the resumed learner opens a second event file in the same
DIR/RUN_ID whose session start lies just past the checkpoint's timesteps, holding exactly the
rows appended after the restart, while the first file stays as it was.
Every wait is for an event; the budget is more than any run reaches.
"""

from __future__ import annotations

import os
import signal
import subprocess
from pathlib import Path

import pytest

from dfd.learner.state import load_state
from tests.integration.helpers import (
    free_port,
    learner_cmd,
    read_metrics,
    terminate,
    wait_for,
    worker_cmd,
)
from tests.tb_events import event_files, scalar_events, session_starts
from tests.tensorboard_check import assert_events_match_rows, metrics_rows

RUN_ID = "tb"
WAIT_S = 300.0
"""Bound on each wait for an event: only a hang reaches it, however busy the machine is."""
LIVE_S = 60.0
"""Longest wait for rows already in metrics.jsonl to reach the event file of a running learner
(it flushes every second; without that, its writer would hold them for two minutes)."""


def _rows(run_dir: Path) -> list[dict]:
    return read_metrics(run_dir) if (run_dir / "metrics.jsonl").exists() else []


def _live_events(logdir: Path) -> list[tuple[int, dict[str, float]]]:
    files = event_files(logdir)
    return scalar_events(files[-1], partial=True) if files else []


def _start(cmd: list[str], log: Path, env: dict[str, str] | None = None) -> subprocess.Popen:
    with log.open("a") as out:
        return subprocess.Popen(
            cmd,
            stdout=out,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=env,
            start_new_session=True,
        )


@pytest.mark.slow
def test_serve_writes_its_rows_as_they_happen_and_a_resume_appends(tmp_path: Path) -> None:
    run_dir, tb = tmp_path / "run", tmp_path / "tb"
    logdir = tb / RUN_ID
    log = tmp_path / "learner.log"
    port = free_port()

    def cmd(*extra: str) -> list[str]:
        return learner_cmd(
            run_dir, listen=f"tcp/127.0.0.1:{port}", budget="1e9", run_id=RUN_ID, extra=extra
        )

    # first run: one worker of the test's own, so that it can be paused
    learner = _start(cmd("--tensorboard", str(tb)), log)
    worker = _start(worker_cmd(f"tcp/127.0.0.1:{port}", RUN_ID), tmp_path / "worker.log")
    try:
        assert wait_for(
            lambda: any(r.get("eval_return") is not None for r in _rows(run_dir)[2:]),
            timeout=WAIT_S,
        ), log.read_text()[-3000:]
        # no more results, so no more rows, while the learner keeps running: what it wrote
        # must reach the event file by its flushing alone
        os.killpg(worker.pid, signal.SIGSTOP)

        def caught_up() -> bool:
            rows = _rows(run_dir)
            return len(_live_events(logdir)) == len(rows) and rows == _rows(run_dir)

        assert wait_for(caught_up, timeout=LIVE_S), "rows of a running learner not in its events"
        assert learner.poll() is None
        assert_events_match_rows(_live_events(logdir), _rows(run_dir))
    finally:
        code = terminate(learner, timeout=60)
        os.killpg(worker.pid, signal.SIGKILL)
        worker.wait()
    assert code == 0, log.read_text()[-3000:]

    assert f"TensorBoard scalars to {logdir} (view: tensorboard --logdir {tb})" in log.read_text()
    rows = metrics_rows(run_dir)
    (old,) = event_files(logdir)
    assert_events_match_rows(scalar_events(old), rows)
    assert session_starts(old) == [0]
    assert any(r.get("eval_return") is not None for r in rows)
    old_bytes = old.read_bytes()
    resumed_from = load_state(run_dir / "checkpoint.npz").timesteps
    assert resumed_from >= rows[-1].get("timesteps", 0)

    # resumed with a local worker, the directory from the environment
    env = {**os.environ, "DFD_TENSORBOARD": str(tb)}
    learner = _start(cmd("--resume", "--local-workers", "1", "--envs-per-worker", "2"), log, env)
    try:
        assert wait_for(lambda: len(_rows(run_dir)) >= len(rows) + 3, timeout=WAIT_S), (
            log.read_text()[-3000:]
        )
    finally:
        code = terminate(learner, timeout=60)
    assert code == 0, log.read_text()[-3000:]

    assert event_files(logdir)[0] == old and old.read_bytes() == old_bytes
    _, new = event_files(logdir)
    assert session_starts(new) == [resumed_from + 1]
    after = metrics_rows(run_dir)[len(rows) :]
    assert len(after) >= 3
    assert_events_match_rows(scalar_events(new), after, step0=resumed_from)
