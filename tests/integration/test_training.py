"""A real learner and two real workers (Zenoh over TCP on 127.0.0.1) train InvertedPendulum-v5.

InvertedPendulum-v5 pays +1 per step while the pole is up, for at most 1000 steps. The initial
policy (normc init, output layer scaled to 0.01: nearly zero force) keeps the pole up for only a
handful of steps (the test measures it: the first evaluation), so an evaluation return of several
hundred means the policy learned to balance. DFD gets a longer budget and a high bar; FD and ES a
shorter run that must still clearly improve on the initial policy.

The policy is linear (ARS-style) with σ = 0.1: on this 4-parameter-per-action problem the paper's
σ = 0.02 leaves reward differences buried in reset noise, and some runs stall for 10^5 steps. With
σ = 0.1, five seeds of DFD each reached 1000 within 1.5·10^5 steps, and five seeds of FD and ES each
reached 57–1000 (2.5× to 40× their first evaluation) within 6·10^4. The runs are not repeatable
(which worker's result comes first is timing), and at those budgets 1 run in 4 fell short of the
bars (DFD reaching 1000 only at its last evaluation; FD at 1.8× its first): the budgets were
twice that, and 15 runs of each passed. On a busy machine (the whole suite beside two
simulations) ES at 1.2·10^5 once ended at 1.85× its first evaluation (52.75 against 28.5),
where six runs beside the simulations alone ended at 2.8–3.6×: a busy machine's timing makes FD
and ES discard more delayed results, so fewer updates come from the same timesteps. Their
budget is 2.4·10^5.

On a busy machine (load ≈ 7: two simulations and three busy loops beside the test) DFD at Adam's
lr 0.01 climbed slowly in 2 runs of 3 (evaluations 130–170 at 300k timesteps, ~1 per update) while
idle runs jumped to 1000 within 40 updates; at lr 0.05 9 runs of 9 on the busy machine reached
1000 (the first ≥ 500 at evaluation 7–19), and one of them fell back afterwards and climbed
again (to 230 at the end). DFD's case therefore uses lr 0.05 and asserts that the bar was reached,
and that the end is still more than twice the start.
"""

from __future__ import annotations

import numpy as np
import pytest

from tests.integration.helpers import (
    LearnerThread,
    WorkerThread,
    free_port,
    learner_options,
    read_metrics,
    read_summary,
    worker_options,
)

CASES = [
    # method, budget (timesteps), required final eval return
    pytest.param("dfd", 300_000, 500.0, id="dfd"),
    pytest.param("fd", 240_000, 40.0, id="fd"),
    pytest.param("es", 240_000, 40.0, id="es"),
    pytest.param("ars", 120_000, 40.0, id="ars"),
]

LR = {"dfd": 0.05}


@pytest.mark.slow
@pytest.mark.parametrize(("method", "budget", "threshold"), CASES)
def test_learner_and_two_workers_train(tmp_path, method, budget, threshold):
    port = free_port()
    opts = learner_options(
        tmp_path,
        port,
        method=method,
        total_timesteps=budget,
        batch_size=20,
        eval_episodes=4,
        eval_every=2,
        seed=3,
        policy="linear",
        sigma=0.1,
        lr=LR.get(method, 0.01),
    )
    learner = LearnerThread(opts).start()
    workers = [
        WorkerThread(worker_options(port, envs_per_worker=2, seed=10 * i), i).start()
        for i in range(2)
    ]
    try:
        # the bound only catches a hang: 20-50 s on an idle 2-core machine, more on a busy one
        assert learner.join(timeout=900) == 0
    finally:
        for w in workers:
            w.stop()
    summary = read_summary(opts.resolved_run_dir)
    metrics = read_metrics(opts.resolved_run_dir)
    assert summary["completed"] is True
    assert summary["timesteps"] >= budget
    assert summary["updates"] == max(m["update"] for m in metrics if "timesteps" in m)
    evals = [m["eval_return"] for m in metrics if m.get("eval_return") is not None]
    assert len(evals) >= 3, "evaluation episodes did not reach the learner"
    first = evals[0]
    assert summary["final_eval_return"] is not None
    # the median of the last five evaluations, not only those of the last 5% of timesteps: with
    # 1000-step episodes that tail may hold one evaluation, and a policy at 1000 can dip for one
    recent = float(np.median(evals[-5:]))
    if method == "dfd":
        # reaching the bar once proves it learned to balance (from ~27); a policy at 1000 can
        # fall back for a while after (one run in ten on a busy machine), so the end is held
        # to the weaker bar below
        assert max(evals) >= threshold, (first, evals)
    else:
        assert recent >= threshold, (first, evals[-5:])
    assert recent > 2 * first, (first, evals[-5:])
    assert max(m["workers"] for m in metrics if "workers" in m) == 2
    if method == "dfd":
        assert any(m["delayed_fraction"] > 0 for m in metrics if "delayed_fraction" in m)
    else:
        assert summary["discarded"] > 0 or all(
            m["delayed_fraction"] == 0 for m in metrics if "delayed_fraction" in m
        )
