"""θ as exact replays over real Zenoh (`--theta-delta replay`): a real worker trains on replayed
θs, a probe that joins late starts from the learner's replay state, follows every update bit for
bit, and after a learner restart follows the new incarnation from its state; no θ it handed out
was ever unverified, and its last θ is, byte for byte, the θ in the learner's final checkpoint.
"""

from __future__ import annotations

from dfd.learner.state import load_state
from dfd.protocol.keys import Keys
from dfd.protocol.replay import ReplayFollower
from tests.integration.helpers import (
    DELTA_TRAIN,
    LearnerThread,
    Probe,
    WorkerThread,
    final_theta,
    free_port,
    learner_options,
    probe_ends_at,
    read_metrics,
    read_summary,
    wait_for,
    worker_options,
)

TRAIN = {**DELTA_TRAIN, "theta_delta": "replay"}


def test_replayed_theta_reaches_a_late_joiner_and_survives_a_restart(tmp_path):
    port = free_port()
    opts = learner_options(tmp_path, port, total_timesteps=10**9, **TRAIN)
    first = LearnerThread(opts).start()
    worker = WorkerThread(worker_options(port, envs_per_worker=4, seed=2)).start()
    probe = None
    second = None
    try:
        run_dir = opts.resolved_run_dir
        assert wait_for(lambda: (run_dir / "metrics.jsonl").exists() and read_metrics(run_dir), 120)
        assert wait_for(lambda: read_metrics(run_dir)[-1]["update"] >= 4, 120)
        probe = Probe(
            port, Keys("test"), replay=True
        )  # joins at update ≥ 4: needs the replay state first
        assert wait_for(lambda: probe.current is not None, 30)
        joined_at = probe.current.update
        assert joined_at >= 4
        assert wait_for(lambda: probe.current.update >= joined_at + 5, 120)
        first.stop_event.set()
        assert first.join(60) == 0
        old_update, old_theta = final_theta(run_dir)
        old_inc = load_state(run_dir / "checkpoint.npz").incarnation
        assert wait_for(lambda: probe_ends_at(probe, old_update, old_theta, old_inc), 20)
        rows = read_metrics(run_dir)
        staleness = [r["mean_staleness"] for r in rows if r.get("mean_staleness") is not None]
        # the worker evaluated the replayed θs, not only the keyframes every 500 updates
        assert staleness and sum(staleness) / len(staleness) < 3

        worker.stop()  # a stopped learner ends the run for its workers; the probe stays
        budget = read_summary(run_dir)["timesteps"] + 5_000
        second = LearnerThread(
            learner_options(tmp_path, port, total_timesteps=budget, resume=True, **TRAIN)
        ).start()
        worker = WorkerThread(worker_options(port, envs_per_worker=4, seed=3)).start()
        assert second.join(240) == 0
        new_update, new_theta = final_theta(run_dir)
        new_inc = load_state(run_dir / "checkpoint.npz").incarnation
        assert new_inc != old_inc and new_update > old_update
        assert wait_for(lambda: probe_ends_at(probe, new_update, new_theta, new_inc), 20), (
            f"probe at {probe.current.incarnation, probe.current.update}, learner at "
            f"{new_inc, new_update}"
        )
    finally:
        worker.stop()
        if probe is not None:
            probe.close()
        first.stop_event.set()
        if second is not None:
            second.stop_event.set()
    follower = probe.transport.follower
    assert isinstance(follower, ReplayFollower)
    assert follower.mismatches == 0 and follower.missing == 0
    assert follower.replays_applied > 5 and follower.states >= 2  # one per incarnation
    counts = probe.transport.theta_counts()  # what the worker logs at exit
    assert counts["applied"] == follower.replays_applied and counts["states"] == follower.states
    assert counts["mismatches"] == counts["missing"] == counts["bad"] == 0
    assert counts["queries"] >= counts["states"]  # every state came from a query
    seen = [(m.incarnation, m.update) for m in probe.seen]
    assert seen[0][0] == old_inc and seen[-1][0] == new_inc
    first_new = [i for i, (inc, _) in enumerate(seen) if inc == new_inc][0]
    assert all(inc == new_inc for inc, _ in seen[first_new:])
    updates = [u for inc, u in seen if inc == old_inc]
    assert updates == sorted(set(updates))
