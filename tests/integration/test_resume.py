"""Exactness across restarts: kill -9 the learner, resume it, and no pre-crash result meets a new θ.

Paper, section "DFD Implementation": a result is paired with the θ it was evaluated on, θ_{u_i}.
After a crash the resumed learner recomputes updates the dead one had already made, so an update
number no longer names one θ: a result of the dead learner's θ_u (u past the checkpoint) must
never be paired with the resumed learner's θ_u. Results carry the learner incarnation in their
key (docs/design.md, "Identity of a θ"); the resumed learner draws a new one and counts every
result for another incarnation as `other_incarnation`.

The unit test drives two `Learner`s without a transport: one that goes on and one restored from
its checkpoint file. Fed the same results, they compute bit-identical θ; a result on the old
incarnation's key is rejected although its update number and seed are valid.

The integration test runs a learner and two workers as processes over TCP, kills the learner with
SIGKILL once a checkpoint exists, and starts it again with `--resume` on the same port while the
workers keep running; they reconnect on their own. A Zenoh session of the test records result
messages; once the resumed learner has passed the update the dead one reached, it replays real
pre-crash messages (valid records of the old θ_u, for update numbers the new learner has now
produced), which must all be counted as `other_incarnation`. The resumed run is ended with SIGINT
once its checkpoint shows them counted: every step waits for an event, none for a budget that a
busy machine could spend before the event.
"""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from dfd.learner.batcher import Verdict
from dfd.learner.options import LearnerOptions
from dfd.learner.service import Learner
from dfd.learner.state import load_state, save_state
from dfd.protocol.keys import Keys
from dfd.protocol.records import Result, decode_results, encode_results, signed_seed
from tests.integration.helpers import (
    SMALL_NOISE,
    Observer,
    free_port,
    learner_cmd,
    read_metrics,
    read_summary,
    spawn,
    wait_for,
    worker_cmd,
)

ENV = "InvertedPendulum-v5"
OBS_DIM, ACT_DIM, MAX_EPISODE_STEPS = 4, 1, 1000
RUN_ID = "resume"
BUDGET = "1e9"
"""Timesteps: more than any run of the test reaches (the test stops the resumed run itself)."""
WAIT_S = 300.0
"""Bound on each wait for an event: only a hang reaches it, however busy the machine is."""


# ====================================================================== the Learner class


def _batch(learner: Learner, n: int, rng: np.random.Generator) -> list[Result]:
    d = learner.spec.num_params
    return [
        Result(
            float(rng.normal(50, 20)),
            signed_seed(learner.noise.sample_offset(rng, d), int(rng.choice([1, -1]))),
            int(rng.integers(1, MAX_EPISODE_STEPS + 1)),
            int(learner.update - rng.integers(0, min(3, learner.update) + 1)),
        )
        for _ in range(n)
    ]


def test_a_resumed_learner_is_exact_and_rejects_the_old_incarnation(tmp_path):
    opts = LearnerOptions(
        env=ENV,
        run_id=RUN_ID,
        policy="linear",
        noise_size=SMALL_NOISE,
        batch_size=8,
        max_staleness=10,
        seed=4,
    ).validate()
    keys = Keys(RUN_ID)
    rng = np.random.default_rng(0)
    old = Learner.create(opts, OBS_DIM, ACT_DIM, MAX_EPISODE_STEPS)
    for _ in range(6):
        old.ingest_results(
            keys.results_for(old.incarnation, "w0"), encode_results(_batch(old, 8, rng))
        )
        old.step()
    # three results wait for the next batch when the checkpoint is written
    old.ingest_results(keys.results_for(old.incarnation, "w0"), encode_results(_batch(old, 3, rng)))
    save_state(tmp_path / "checkpoint.npz", old.to_state(wall_s=1.0))
    new = Learner.restore(
        opts, load_state(tmp_path / "checkpoint.npz"), OBS_DIM, ACT_DIM, MAX_EPISODE_STEPS
    )
    assert new.incarnation != old.incarnation
    assert new.update == old.update == 6
    assert np.array_equal(new.theta, old.theta)
    assert new.batcher.pending_results() == old.batcher.pending_results()

    for i in range(5):
        batch = _batch(old, 8, rng)
        payload = encode_results(batch)
        # a result the old learner would take, update number and seed valid for the new one too
        counts = new.batcher.counts
        new.ingest_results(keys.results_for(old.incarnation, "w0"), payload)
        assert new.rejected["other_incarnation"] == i + 1
        assert new.batcher.counts == counts, "a result of the old incarnation was taken in"
        # the same results on each learner's own key: the same θ, bit for bit
        old.ingest_results(keys.results_for(old.incarnation, "w0"), payload)
        new.ingest_results(keys.results_for(new.incarnation, "w0"), payload)
        old.step()
        new.step()
        assert new.update == old.update
        assert np.array_equal(new.theta, old.theta)
        assert new.theta.dtype == np.float32
    assert new.batcher.counts[Verdict.ACCEPTED] == old.batcher.counts[Verdict.ACCEPTED]
    # the per-worker counts carry over the restart: the run's whole history
    assert new.results_by_worker["w0"] == old.results_by_worker["w0"] == 6 * 8 + 3 + 5 * 8
    assert new.staleness_by_worker == old.staleness_by_worker
    assert old.rejected["other_incarnation"] == 0


# ====================================================================== real processes


def _learner_cmd(run_dir: Path, port: int, budget: int | str, *extra: str) -> list[str]:
    return learner_cmd(
        run_dir,
        listen=f"tcp/127.0.0.1:{port}",
        budget=budget,
        run_id=RUN_ID,
        env=ENV,
        extra=("--checkpoint-every", "5", *extra),
    )


def _worker_cmd(port: int, seed: int) -> list[str]:
    return worker_cmd(f"tcp/127.0.0.1:{port}", RUN_ID, envs=2, seed=seed)


def _rows(run_dir: Path) -> list[dict]:
    if not (run_dir / "metrics.jsonl").exists():
        return []
    return [m for m in read_metrics(run_dir) if "timesteps" in m]


def _last_update(run_dir: Path) -> int:
    rows = _rows(run_dir)
    return rows[-1]["update"] if rows else 0


def _stop_past_checkpoint(learner: subprocess.Popen, run_dir: Path, timeout: float) -> None:
    """Leave the learner SIGSTOPped at least one update past its newest checkpoint.

    It is stopped before the test looks, so that no checkpoint can be written between the look
    and the SIGKILL; if the newest checkpoint is as new as the metrics, it goes on for a while.
    """
    ckpt = run_dir / "checkpoint.npz"
    deadline = time.monotonic() + timeout
    while True:
        # the next checkpoint comes 5 updates after this one (--checkpoint-every 5)
        assert wait_for(
            lambda: _last_update(run_dir) >= load_state(ckpt).update + 3,
            timeout=max(1.0, deadline - time.monotonic()),
        ), "no update past the checkpoint"
        learner.send_signal(signal.SIGSTOP)
        if _last_update(run_dir) > load_state(ckpt).update:
            return
        learner.send_signal(signal.SIGCONT)
        assert time.monotonic() < deadline, "the learner never got past its checkpoint"


def _counted_other_incarnation(run_dir: Path) -> int:
    """`other_incarnation` rejections in the newest checkpoint (written every few updates)."""
    return load_state(run_dir / "checkpoint.npz").counters.get("rejected_other_incarnation", 0)


def run_kill_and_resume(tmp_path: Path, replay_n: int = 20) -> dict:
    """The scenario; returns its figures (checked by the test, printed by bench/fault_matrix).

    Nothing in it is a budget the machine's speed could spend early: the dead learner is killed
    once it is past a checkpoint, and the resumed one runs until its checkpoint shows it counted
    the replayed messages, then gets SIGINT.
    """
    port = free_port()
    run_dir = tmp_path / "run"
    keys = Keys(RUN_ID)
    learner_log = tmp_path / "learner.log"
    procs: list[subprocess.Popen] = []
    observer = None
    try:
        procs.append(spawn(_learner_cmd(run_dir, port, BUDGET), learner_log))
        observer = Observer(port, keys)
        workers = [spawn(_worker_cmd(port, 10 * i), tmp_path / f"worker{i}.log") for i in range(2)]
        procs += workers
        old_inc = None
        deadline = time.monotonic() + WAIT_S
        while old_inc is None and time.monotonic() < deadline:
            old_inc = observer.incarnation()
        assert old_inc is not None, "the learner's config queryable never answered"
        ckpt = run_dir / "checkpoint.npz"
        assert wait_for(ckpt.exists, timeout=WAIT_S), "no checkpoint was written"
        # the dead learner's updates past its checkpoint will be made again by the resumed one
        _stop_past_checkpoint(procs[0], run_dir, timeout=WAIT_S)
        procs[0].kill()  # SIGKILL: no exit path runs, no final checkpoint
        procs[0].wait(timeout=30)
        t_kill = time.monotonic()
        metrics_before = (run_dir / "metrics.jsonl").read_text()
        state = load_state(ckpt)
        killed_at = _last_update(run_dir)
        # the dead learner's results for update numbers the resumed one will produce again
        old_msgs = [m for m in observer.since(0.0, old_inc) if m[0] < t_kill]
        redone = [m for m in old_msgs if _min_update(m[3]) > state.update]
        replay = (redone or old_msgs)[-replay_n:]
        assert replay, "no pre-crash result was seen"

        procs[0] = spawn(_learner_cmd(run_dir, port, BUDGET, "--resume"), learner_log)
        new_inc = None
        deadline = time.monotonic() + WAIT_S
        while new_inc in (None, old_inc) and time.monotonic() < deadline:
            new_inc = observer.incarnation()
            time.sleep(0.05)
        assert new_inc not in (None, old_inc), "the resumed learner never answered"
        t_resumed = time.monotonic()
        # replay once the resumed learner is past the crash: the pre-crash θ's update numbers
        # then name θ of the resumed learner
        assert wait_for(lambda: _last_update(run_dir) > killed_at, timeout=WAIT_S), (
            "the resumed learner never got past the crash: " + _tail(learner_log)
        )
        observer.replay(replay)
        # stop the run once a checkpoint shows the replayed messages and the stragglers of the
        # old θ seen so far all counted (SIGINT ends the loop before the inbox is drained again)
        counted = wait_for(
            lambda: (
                _counted_other_incarnation(run_dir)
                >= len(replay) + len(observer.since(t_resumed, old_inc))
            ),
            timeout=WAIT_S,
        )
        assert counted, "the replayed messages were not counted: " + _tail(learner_log)
        procs[0].send_signal(signal.SIGINT)
        assert procs[0].wait(timeout=WAIT_S) == 0, _tail(learner_log)
        worker_codes = [w.wait(timeout=60) for w in workers]
        stragglers = observer.since(t_resumed, old_inc)
        new_msgs = observer.since(t_resumed, new_inc)
    finally:
        if observer is not None:
            observer.close()
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGCONT)
                p.kill()
                p.wait()
    summary = read_summary(run_dir)
    return {
        "summary": summary,
        "rows": _rows(run_dir),
        "metrics_before": metrics_before,
        "metrics_after": (run_dir / "metrics.jsonl").read_text(),
        "checkpoint": state,
        "killed_at": killed_at,
        "replayed": len(replay),
        "replayed_redone": bool(redone),
        "stragglers": len(stragglers),
        "new_messages": len(new_msgs),
        "worker_ids": {f"{socket.gethostname()}-{w.pid}-0" for w in workers},
        "worker_codes": worker_codes,
        "worker_logs": [(tmp_path / f"worker{i}.log").read_text() for i in range(2)],
        "old_inc": old_inc,
        "new_inc": new_inc,
    }


def _min_update(payload: bytes) -> int:
    return min(r.update for r in decode_results(payload))


def _tail(path: Path, n: int = 30) -> str:
    return "\n".join(path.read_text().splitlines()[-n:])


def check_kill_and_resume(out: dict) -> None:
    """The scenario's claims about `out`; raises AssertionError naming the first that fails."""
    summary, state = out["summary"], out["checkpoint"]
    assert summary["stop_reason"] == "SIGINT", summary
    # metrics.jsonl was appended to, and the resumed updates continue from the checkpoint
    assert out["metrics_after"].startswith(out["metrics_before"])
    n_before = len([ln for ln in out["metrics_before"].splitlines() if ln.strip()])
    resumed = [json.loads(ln) for ln in out["metrics_after"].splitlines()[n_before:] if ln.strip()]
    resumed = [m for m in resumed if "timesteps" in m]
    assert resumed, "the resumed learner wrote no metrics"
    assert resumed[0]["update"] == state.update + 1
    assert [m["update"] for m in resumed] == list(range(state.update + 1, summary["updates"] + 1))
    assert resumed[0]["timesteps"] > state.timesteps
    assert summary["updates"] > out["killed_at"], "the resumed run never got past the crash"
    # every replayed pre-crash message, and every straggler of the dead learner's θ that reached
    # the resumed learner, was counted as another incarnation's (none before the crash)
    before = Counter(
        {k[len("rejected_") :]: v for k, v in state.counters.items() if k.startswith("rejected_")}
    )
    assert before["other_incarnation"] == 0
    other = summary["rejected_by_reason"].get("other_incarnation", 0)
    assert other >= out["replayed"] + out["stragglers"], (other, out["replayed"], out["stragglers"])
    assert out["replayed_redone"], "the checkpoint was as new as the crash: nothing to replay"
    # the same two worker processes, never restarted, fed the resumed learner; they saw the new
    # incarnation, dropped their episodes in flight and exited at the end of the run
    assert set(summary["results_by_worker"]) == out["worker_ids"]
    assert all(n > 0 for n in summary["results_by_worker"].values())
    for log in out["worker_logs"]:
        assert f"learner restarted (incarnation {out['new_inc']})" in log, log
    assert out["worker_codes"] == [0, 0]


@pytest.mark.slow
def test_kill_9_and_resume_with_workers_running(tmp_path):
    check_kill_and_resume(run_kill_and_resume(tmp_path))
