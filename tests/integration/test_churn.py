"""Worker churn: worker processes killed with SIGKILL and started again at random moments.

Paper, section "DFD Implementation": the learner collects N results from whichever workers send
them and never waits for a particular worker (DFD's point is that no update waits for the slowest
episode). Here three worker processes run next to a learner process over TCP; 8 times during the
run one of them, chosen at random, is killed with SIGKILL (no exit path runs, its episodes in
flight are lost) and a new one is started in its place. Each kill comes 1 to 3 updates (chosen at
random) and at least 1 s after the previous one, so that the learner must go on updating through
the churn, and every kill lands inside the run whatever the machine's speed: the run has no budget
to spend before the churn is over. The test ends it with SIGINT once every surviving worker's
results have reached the learner. The learner's `workers` count (liveliness tokens) must follow
the kills and starts down and up, and the replacement workers' results must be used.
"""

from __future__ import annotations

import random
import signal
import socket
import subprocess
import time
from pathlib import Path

import pytest

from dfd.protocol.keys import Keys
from tests.integration.helpers import (
    Observer,
    checkpoint_counter,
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
WAIT_S = 300.0
"""Bound on each wait for an event: only a hang reaches it, however busy the machine is."""


def _learner_cmd(run_dir: Path, port: int) -> list[str]:
    return learner_cmd(
        run_dir, listen=f"tcp/127.0.0.1:{port}", budget="1e9", run_id=RUN_ID, env=ENV
    )


def _worker_cmd(port: int) -> list[str]:
    return worker_cmd(f"tcp/127.0.0.1:{port}", RUN_ID, envs=1)


def _rows(run_dir: Path) -> list[dict]:
    if not (run_dir / "metrics.jsonl").exists():
        return []
    return [m for m in read_metrics(run_dir) if "timesteps" in m]


def _last_update(run_dir: Path) -> int:
    rows = _rows(run_dir)
    return rows[-1]["update"] if rows else 0


def run_churn(tmp_path: Path, kills: int = 8, workers: int = 3, seed: int = 0) -> dict:
    """The scenario; returns its figures (checked by the test, printed by bench/fault_matrix)."""
    rng = random.Random(seed)
    port = free_port()
    run_dir = tmp_path / "run"
    log_dir = tmp_path / "logs"
    log_dir.mkdir()
    keys = Keys(RUN_ID)
    learner = spawn(_learner_cmd(run_dir, port), log_dir / "learner.log")
    alive: list[subprocess.Popen] = []
    started: list[subprocess.Popen] = []
    events: list[tuple[float, str, int]] = []  # (time, "kill" | "start", pid)
    observer = None

    def start() -> None:
        p = spawn(_worker_cmd(port), log_dir / f"worker-{len(started)}.log")
        alive.append(p)
        started.append(p)
        events.append((time.monotonic(), "start", p.pid))

    try:
        observer = Observer(port, keys)
        for _ in range(workers):
            start()
        assert wait_for(lambda: _last_update(run_dir) >= 3, timeout=WAIT_S), "no updates"
        incarnation = observer.wait_incarnation(timeout=WAIT_S)
        assert incarnation is not None, "the learner's config queryable never answered"
        t_churn = time.monotonic()
        updates_at_churn_start = _last_update(run_dir)
        last_kill = 0.0
        for _ in range(kills):
            # each kill comes 1 to 3 updates after the previous one (the learner must go on
            # updating through the churn) and at least MIN_GAP_S after it
            after = _last_update(run_dir) + rng.randint(1, 3)
            assert wait_for(lambda a=after: _last_update(run_dir) >= a, timeout=WAIT_S), (
                "the learner stopped updating during the churn"
            )
            time.sleep(max(0.0, last_kill + MIN_GAP_S - time.monotonic()))
            last_kill = time.monotonic()
            victim = alive.pop(rng.randrange(len(alive)))
            victim.kill()
            victim.wait(timeout=30)
            events.append((time.monotonic(), "kill", victim.pid))
            start()
        t_churn_end = time.monotonic()
        updates_at_churn_end = _last_update(run_dir)
        survivors = {f"{socket.gethostname()}-{p.pid}-0" for p in alive}
        # the run goes on after the churn until every survivor's results reach the learner and
        # it counts all of them again (both wait for worker processes to start, however long
        # that takes on this machine)
        assert wait_for(
            lambda: (
                all(observer.of_worker(w) > 0 for w in survivors)
                and _last_update(run_dir) > updates_at_churn_end
                and _rows(run_dir)[-1]["workers"] == workers
            ),
            timeout=WAIT_S,
        ), "the survivors' results never reached the learner"
        # then a malformed message of the test: counted in a checkpoint, it was drained from
        # the learner's inbox after the survivors' results it forwarded to the test
        observer.send_sentinel(incarnation)
        assert wait_for(
            lambda: checkpoint_counter(run_dir, "rejected_malformed") >= 1, timeout=WAIT_S
        ), "the learner did not count the test's malformed message"
        learner.send_signal(signal.SIGINT)
        code = learner.wait(timeout=WAIT_S)
        worker_codes = [p.wait(timeout=60) for p in alive]
    finally:
        if observer is not None:
            observer.close()
        for p in [learner, *started]:
            if p.poll() is None:
                p.kill()
                p.wait()
    rows = _rows(run_dir)
    return {
        "code": code,
        "summary": read_summary(run_dir),
        "rows": rows,
        "kills": len([e for e in events if e[1] == "kill"]),
        "kills_asked": kills,
        "events": events,
        "t_churn": t_churn,
        "t_churn_end": t_churn_end,
        "updates_at_churn_start": updates_at_churn_start,
        "updates_at_churn_end": updates_at_churn_end,
        "worker_codes": worker_codes,
        "survivor_ids": survivors,
        "all_ids": {f"{socket.gethostname()}-{p.pid}-0" for p in started},
        "log_dir": log_dir,
    }


def check_churn(out: dict) -> None:
    """The scenario's claims about `out`; raises AssertionError naming the first that fails."""
    summary, rows = out["summary"], out["rows"]
    assert out["kills"] == out["kills_asked"]
    assert out["code"] == 0
    assert summary["stop_reason"] == "SIGINT", summary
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
