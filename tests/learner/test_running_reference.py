"""--reference running: the learner keeps the rewards of its last batches and every update
compares its results with one baseline, their mean with this batch's (learner/estimators.py
RUNNING_BATCHES)."""

from __future__ import annotations

import pytest

from dfd.learner.estimators import RUNNING_BATCHES
from dfd.learner.options import LearnerOptions, OptionError
from dfd.learner.service import Learner
from dfd.protocol.records import Result, ResultColumns


def batch(rewards: list[float], update: int, first_seed: int) -> ResultColumns:
    return ResultColumns.from_results(
        [Result(r, first_seed + 7 * i, 10, update) for i, r in enumerate(rewards)]
    )


def options(run_id: str, **kw) -> LearnerOptions:
    """A small InvertedPendulum learner's validated options."""
    return LearnerOptions(
        env="InvertedPendulum-v5", run_id=run_id, noise_size=2**16, hidden=(4,), **kw
    ).validate()


def test_each_update_uses_the_mean_of_this_and_the_last_batches() -> None:
    opts = options("running", batch_size=4, reference="running", reward_shift=0.0)
    lr = Learner.create(opts, 4, 1, 1000)
    means = []
    for u in range(6):
        rewards = [10.0 * u + j for j in range(4)]  # mean 10 u + 1.5, std √1.25
        lr.ingest_records(None, batch(rewards, u, first_seed=100 * u), 0.0)
        lr.step()
        est = lr.last_estimate
        means.append(10.0 * u + 1.5)
        window = means[-RUNNING_BATCHES:]
        baseline = sum(window) / len(window)
        assert est.reference == "running"
        assert est.r_ref == pytest.approx((baseline - means[-1]) / 1.25**0.5)
    # from the fourth update on the baseline lags the improving rewards: every R̃_i − R̃_ref > 0
    assert est.r_ref < 0 and (est.weights_n > 0).all()


def test_running_is_a_reference_the_options_accept() -> None:
    assert LearnerOptions(reference="running").validate().resolved_reference == "running"
    with pytest.raises(OptionError, match="--reference must be one of"):
        LearnerOptions(reference="ema").validate()


def mixed(first_seed: int, current: int, delayed: int, update: int) -> ResultColumns:
    """`current` results of θ_update and `delayed` of θ_{update−1}, of mixed lengths."""
    rows = [Result(float(i % 5), first_seed + 7 * i, 10 + i, update) for i in range(current)]
    rows += [
        Result(float(i % 3) + 2.0, first_seed + 7 * (current + i), 50 + i, update - 1)
        for i in range(delayed)
    ]
    return ResultColumns.from_results(rows)


def test_the_default_learner_uses_the_running_reference_and_epsilon_for_delayed_batches() -> None:
    """Under the defaults a batch mostly of delayed results of mixed lengths is measured against
    the running baseline with each delayed result along its own σε_i (metrics say so); a batch
    mostly of current results keeps the paper's R̃_ref and λ_i, and so does any batch under a
    numeric --batch-size (the paper's estimator)."""
    auto = options("auto", eval_episodes=0)
    paper = options("n40", eval_episodes=0, batch_size=40)
    for opts, want_delayed in ((auto, (True, True)), (paper, (False, False))):
        lr = Learner.create(opts, 4, 1, 1000)
        n = lr.batcher.batch_size
        lr.ingest_records(None, batch([float(i % 7) for i in range(n)], 0, 100), 0.0)
        lr.step()  # θ_1 now exists; the next batch is 80 % of θ_0
        lr.ingest_records(None, mixed(1000, n // 5, n - n // 5, 1), 0.0)
        fields = lr.step()
        assert (fields["running_reference"], fields["epsilon_direction"]) == want_delayed
        assert lr.last_estimate.delayed == n - n // 5
        lr.ingest_records(None, mixed(5000, n - n // 5, n // 5, 2), 0.0)
        fields = lr.step()  # mostly current: the paper's reference either way
        assert not fields["running_reference"] and not fields["epsilon_direction"]
        assert lr.last_estimate.reference == "paper" and lr.last_estimate.direction == "lambda"


def test_the_running_scale_is_the_spread_of_this_and_the_last_batches() -> None:
    """--running-scale running: each update divides R_i − b by the standard deviation of the
    rewards of this batch and the last RUNNING_BATCHES − 1 (its running_scale_factor is the
    batch's own over it); a checkpoint keeps the sums, and one from before them (pairs of sum
    and count) restores with an empty history instead of a wrong one."""
    import dataclasses
    import json

    import numpy as np

    opts = options("scale", batch_size=4, reference="running", running_scale="running",
                   reward_shift=0.0)  # fmt: skip
    lr = Learner.create(opts, 4, 1, 1000)
    seen: list[list[float]] = []
    for u in range(6):
        rewards = [10.0 * u + (1 + u) * j for j in range(4)]  # spread grows with u
        lr.ingest_records(None, batch(rewards, u, first_seed=100 * u), 0.0)
        lr.step()
        seen.append(rewards)
        window = np.concatenate(seen[-RUNNING_BATCHES:])
        est = lr.last_estimate
        assert est.running_scale_factor == pytest.approx(np.std(rewards) / window.std())
    assert lr.last_estimate.running_scale_factor < 1.0  # the window spans the climb

    state = lr.to_state(1.0)
    back = Learner.restore(lr.opts, state, 4, 1, 1000)
    extra = json.loads(state.config)
    extra["running_history"] = [x[:2] for x in extra["running_history"]]
    old = Learner.restore(lr.opts, dataclasses.replace(state, config=json.dumps(extra)), 4, 1, 1000)
    rewards = [70.0 + 2.0 * j for j in range(4)]
    for learner in (lr, back, old):
        learner.ingest_records(None, batch(rewards, 6, first_seed=700), 0.0)
        learner.step()
    assert back.last_estimate.running_scale_factor == lr.last_estimate.running_scale_factor
    assert np.array_equal(back.theta, lr.theta)
    assert old.last_estimate.running_scale_factor == pytest.approx(1.0)  # this batch alone
