"""A sweep of real runs (learner + local workers over Zenoh TCP on 127.0.0.1) killed mid-cell
with SIGKILL, then run again: the finished cell is not touched, the killed one resumes from its
checkpoint and completes.

Killing the sweep process with SIGKILL gives it no chance to stop its cell; the cell's learner
gets SIGTERM from the kernel when its parent dies (the sweep sets the parent-death signal), so
it writes its checkpoint and summary (stop reason SIGTERM) and exits like a learner stopped by
a user. The test holds the learner with SIGSTOP once it is past a checkpoint, so the cell
cannot finish its budget between the test's look and the kill, however fast or slow the machine.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from dfd.learner.state import load_state
from tests.integration.helpers import SMALL_NOISE, read_metrics, read_summary, wait_for

WAIT_S = 600.0
"""Bound on each wait for an event: only a hang reaches it, however busy the machine is."""
BUDGET = 100_000
SWEEP = f"""
out = "out"
[grid]
method = ["dfd", "fd"]
seed = [3]
[options]
env = "InvertedPendulum-v5"
total-timesteps = {BUDGET}
policy = "linear"
sigma = 0.1
batch-size = 20
eval-every = 2
eval-episodes = 4
noise-size = {SMALL_NOISE}
checkpoint-every = 5
local-workers = 2
envs-per-worker = 2
"""
FIRST, SECOND = "InvertedPendulum-v5/dfd/s3", "InvertedPendulum-v5/fd/s3"


def _children(pid: int) -> list[int]:
    path = Path(f"/proc/{pid}/task/{pid}/children")
    try:
        return [int(x) for x in path.read_text().split()]
    except (FileNotFoundError, ProcessLookupError):
        return []


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False
    return state != "Z"


def _updates(run_dir: Path) -> int:
    if not (run_dir / "metrics.jsonl").exists():
        return 0
    rows = [m for m in read_metrics(run_dir) if "timesteps" in m]
    return rows[-1]["update"] if rows else 0


def _ckpt_update(run_dir: Path) -> int:
    return load_state(run_dir / "checkpoint.npz").update


@pytest.mark.slow
def test_a_sweep_killed_mid_cell_resumes_it_and_skips_the_finished_one(tmp_path: Path) -> None:
    (tmp_path / "sweep.toml").write_text(SWEEP)
    out = tmp_path / "out"
    first_dir, second_dir = out / FIRST, out / SECOND
    cmd = [sys.executable, "-m", "dfd.learner", "sweep", "sweep.toml"]
    log1 = tmp_path / "sweep1.log"
    sweep = subprocess.Popen(
        cmd, cwd=tmp_path, stdout=log1.open("w"), stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
    )  # fmt: skip
    learner = None
    try:
        assert wait_for(
            lambda: (second_dir / "checkpoint.npz").exists() or sweep.poll() is not None,
            timeout=WAIT_S,
        ), "the second cell never wrote a checkpoint"
        assert sweep.poll() is None, log1.read_text()
        (learner,) = _children(sweep.pid)
        # hold the learner one update or more past its newest checkpoint, still short of its budget
        assert wait_for(lambda: _updates(second_dir) > _ckpt_update(second_dir), timeout=WAIT_S), (
            "no update past the checkpoint"
        )
        os.kill(learner, signal.SIGSTOP)
        assert not (second_dir / "summary.json").exists(), "the cell finished before the kill"
        sweep.kill()
        sweep.wait(timeout=WAIT_S)
        os.kill(learner, signal.SIGCONT)  # its parent-death SIGTERM is delivered now
        assert wait_for(lambda: (second_dir / "summary.json").exists(), timeout=WAIT_S)
        assert wait_for(lambda: not _alive(learner), timeout=WAIT_S), "the cell outlived the sweep"
    finally:
        if sweep.poll() is None:
            sweep.kill()
            sweep.wait()
        if learner is not None and _alive(learner):
            os.kill(learner, signal.SIGCONT)
            os.kill(learner, signal.SIGTERM)
    first_out = log1.read_text()
    assert f"[1/2] done   {FIRST}: final eval" in first_out, first_out
    assert f"[2/2] start  {SECOND} (new run)" in first_out, first_out
    stopped = read_summary(second_dir)
    assert stopped["stop_reason"] == "SIGTERM" and stopped["completed"] is False
    resumed_from = _ckpt_update(second_dir)
    assert resumed_from == stopped["updates"] > 0
    before = (second_dir / "metrics.jsonl").read_text()
    stamps = {p: p.stat().st_mtime_ns for p in first_dir.iterdir()}

    again = subprocess.run(
        cmd, cwd=tmp_path, capture_output=True, text=True, timeout=WAIT_S,
        stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert again.returncode == 0, again.stdout + again.stderr
    lines = again.stdout.splitlines()
    assert lines[0].startswith(f"[1/2] skip   {FIRST}: finished, final eval"), again.stdout
    assert lines[1] == f"[2/2] start  {SECOND} (resuming from update {resumed_from})"
    assert lines[2].startswith(f"[2/2] done   {SECOND}: final eval"), again.stdout
    assert lines[-1] == "sweep: 2 of 2 cells finished"
    # the finished cell: not rerun, not touched
    assert {p: p.stat().st_mtime_ns for p in first_dir.iterdir()} == stamps
    assert read_summary(first_dir)["stop_reason"] == "budget"
    # the killed cell: continued from its checkpoint to the end of its budget
    summary = read_summary(second_dir)
    assert summary["stop_reason"] == "budget" and summary["completed"] is True
    assert summary["timesteps"] >= BUDGET and summary["updates"] > resumed_from
    after = (second_dir / "metrics.jsonl").read_text()
    assert after.startswith(before) and len(after) > len(before)
    resumed_rows = [json.loads(x) for x in after[len(before) :].splitlines() if x.strip()]
    assert resumed_rows[0]["update"] == resumed_from + 1
    cell_log = (second_dir / "sweep.log").read_text()
    assert f"resumed out/{SECOND}/checkpoint.npz at update {resumed_from}" in cell_log
