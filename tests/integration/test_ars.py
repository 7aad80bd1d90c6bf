"""--method ars end to end: a real learner and two real workers (Zenoh over TCP on 127.0.0.1) on
InvertedPendulum-v5, at ARS's defaults (linear policy from zero, 8 directions, b = 4, SGD).

Workers evaluate each ε as an antithetic pair because the run config says ars; every update is
made of 8 complete pairs of θ_u, and what the workers finish on a θ that has been replaced (the
episodes in flight at each update, and + halves whose − half never came) is discarded and
counted, never used.
"""

from __future__ import annotations

import numpy as np
import pytest

from dfd.learner.state import load_state
from tests.integration.helpers import (
    LearnerThread,
    WorkerThread,
    free_port,
    learner_options,
    read_metrics,
    read_summary,
    worker_options,
)


@pytest.mark.slow
def test_ars_run_updates_from_pairs_and_counts_stale_results(tmp_path):
    port = free_port()
    budget = 30_000
    opts = learner_options(
        tmp_path, port, method="ars", total_timesteps=budget, eval_episodes=2, eval_every=5
    )
    assert opts.initial_batch_size == 16 and opts.resolved_policy == "linear"
    learner = LearnerThread(opts).start()
    workers = [
        WorkerThread(worker_options(port, envs_per_worker=2, seed=10 * i), i).start()
        for i in range(2)
    ]
    try:
        assert learner.join(timeout=600) == 0  # the bound only catches a hang
    finally:
        for w in workers:
            w.stop()
    run_dir = opts.resolved_run_dir
    summary = read_summary(run_dir)
    rows = [m for m in read_metrics(run_dir) if "timesteps" in m]
    assert summary["completed"] is True and summary["timesteps"] >= budget
    assert summary["method"] == "ars" and summary["policy"] == "linear"
    assert summary["updates"] >= 10 and summary["updates"] == rows[-1]["update"]
    # only θ_u's own pairs enter an update: 16 results, none delayed
    assert all(m["batch_size"] == 16 and m["delayed_fraction"] == 0.0 for m in rows)
    assert all(m["lr"] == 0.01 for m in rows)
    # results of replaced θs were dropped and counted, in the summary and the checkpoint
    state = load_state(run_dir / "checkpoint.npz")
    assert summary["discarded"] > 0
    assert (
        state.counters["batcher_discarded"]
        + state.counters["batcher_stale_dropped"]
        + state.counters["batcher_overflow_dropped"]
        == summary["discarded"]
    )
    assert state.counters["batcher_taken"] == 16 * summary["updates"]
    assert state.optimizer_name == "sgd"
    # θ left zero, and the workers' pairs reached the learner (results taken in from both)
    assert np.abs(state.theta).max() > 0
    assert len(summary["results_by_worker"]) == 2
