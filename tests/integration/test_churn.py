"""Worker churn: worker processes killed with SIGKILL and started again at random moments.

Paper, section "DFD Implementation": the learner collects N results from whichever workers send
them and never waits for a particular worker (DFD's point is that no update waits for the slowest
episode). Here three worker processes run next to a learner process over TCP; 8 times during the
run one of them, chosen at random, is killed with SIGKILL (no exit path runs, its episodes in
flight are lost) and a new one is started in its place. The kills fall at random points of the
timestep budget, at least 1 s apart, so that all of them land inside the run whatever the
machine's speed (here they come 1 to 3 s apart). The run must complete its budget, the learner's
`workers` count (liveliness tokens) must follow the kills and starts down and up, and the
replacement workers' results must be used.
"""

from __future__ import annotations

import random
import socket
import subprocess
import time
from pathlib import Path

import pytest

from tests.integration.helpers import (
    free_port,
    learner_cmd,
    read_metrics,
    read_summary,
    spawn,
    wait_for,
    worker_cmd,
)

ENV = "InvertedPendulum-v5"
RUN_ID = "churn"
MIN_GAP_S = 1.0


def _learner_cmd(run_dir: Path, port: int, budget: int) -> list[str]:
    return learner_cmd(
        run_dir, listen=f"tcp/127.0.0.1:{port}", budget=budget, run_id=RUN_ID, env=ENV
    )


def _worker_cmd(port: int) -> list[str]:
    return worker_cmd(f"tcp/127.0.0.1:{port}", RUN_ID, envs=1)



def _rows(run_dir: Path) -> list[dict]:
    if not (run_dir / "metrics.jsonl").exists():
        return []
    return [m for m in read_metrics(run_dir) if "timesteps" in m]


def run_churn(
    tmp_path: Path, kills: int = 8, budget: int = 800_000, workers: int = 3, seed: int = 0
) -> dict:
    """The scenario; returns its figures (checked by the test, printed by bench/fault_matrix)."""
    rng = random.Random(seed)
    port = free_port()
    run_dir = tmp_path / "run"
    log_dir = tmp_path / "logs"
    log_dir.mkdir()
    learner = spawn(_learner_cmd(run_dir, port, budget), log_dir / "learner.log")
    alive: list[subprocess.Popen] = []
    started: list[subprocess.Popen] = []
    events: list[tuple[float, str, int]] = []  # (time, "kill" | "start", pid)

    def start() -> None:
        p = spawn(_worker_cmd(port), log_dir / f"worker-{len(started)}.log")
        alive.append(p)
        started.append(p)
        events.append((time.monotonic(), "start", p.pid))

    try:
        for _ in range(workers):
            start()
        # the kills fall at random points of the budget, so that they all land inside the run
        # whatever the machine's speed (here 1 to 3 s apart), and at least MIN_GAP_S apart
        marks = sorted(rng.uniform(0.1, 0.8) * budget for _ in range(kills))
        assert wait_for(lambda: len(_rows(run_dir)) >= 3, timeout=90), "no updates"
        t_churn = time.monotonic()
        updates_at_churn_start = 0
        done = 0
        last_kill = 0.0
        while done < kills and learner.poll() is None:
            rows = _rows(run_dir)
            if rows[-1]["timesteps"] < marks[done] or time.monotonic() - last_kill < MIN_GAP_S:
                time.sleep(0.05)
                continue
            if done == 0:
                t_churn = time.monotonic()
                updates_at_churn_start = rows[-1]["update"]
            last_kill = time.monotonic()
            victim = alive.pop(rng.randrange(len(alive)))
            victim.kill()
            victim.wait(timeout=30)
            events.append((time.monotonic(), "kill", victim.pid))
            done += 1
            start()
        t_churn_end = time.monotonic()
        updates_at_churn_end = _rows(run_dir)[-1]["update"]
        code = learner.wait(timeout=180)
        worker_codes = [p.wait(timeout=30) for p in alive]
    finally:
        for p in [learner, *started]:
            if p.poll() is None:
                p.kill()
                p.wait()
    rows = _rows(run_dir)
    return {
        "code": code,
        "summary": read_summary(run_dir),
        "rows": rows,
        "kills": done,
        "kills_asked": kills,
        "events": events,
        "t_churn": t_churn,
        "t_churn_end": t_churn_end,
        "updates_at_churn_start": updates_at_churn_start,
        "updates_at_churn_end": updates_at_churn_end,
        "worker_codes": worker_codes,
        "survivor_ids": {f"{socket.gethostname()}-{p.pid}-0" for p in alive},
        "all_ids": {f"{socket.gethostname()}-{p.pid}-0" for p in started},
        "log_dir": log_dir,
    }


def check_churn(out: dict) -> None:
    """The scenario's claims about `out`; raises AssertionError naming the first that fails."""
    summary, rows = out["summary"], out["rows"]
    assert out["kills"] == out["kills_asked"], "the run ended before the churn did"
    assert out["code"] == 0
    assert summary["completed"] is True and summary["stop_reason"] == "budget", summary
    # updates went on through the churn and after it
    churn_updates = out["updates_at_churn_end"] - out["updates_at_churn_start"]
    assert churn_updates >= out["kills"], churn_updates
    assert summary["updates"] > out["updates_at_churn_end"]
    # the learner saw workers leave and join: its count went below 3 and back up again
    counts = [m["workers"] for m in rows]
    low = [i for i, c in enumerate(counts) if c < 3]
    assert low, "no kill was seen in the workers count"
    assert any(c == 3 for c in counts[low[0] :]), "no restarted worker was seen joining"
    assert max(counts) == 3
    # workers started during the churn contributed results, and every survivor did
    used = set(summary["results_by_worker"])
    assert used <= out["all_ids"]
    assert out["survivor_ids"] <= used
    assert len(used) > 3, "no replacement worker's result was used"
    # the survivors exited on the learner's end-of-run message
    assert out["worker_codes"] == [0, 0, 0]


@pytest.mark.slow
def test_workers_killed_and_restarted_during_a_run(tmp_path):
    check_churn(run_churn(tmp_path))
