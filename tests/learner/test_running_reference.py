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


def test_each_update_uses_the_mean_of_this_and_the_last_batches() -> None:
    opts = LearnerOptions(
        env="InvertedPendulum-v5",
        run_id="running",
        noise_size=2**16,
        hidden=(4,),
        batch_size=4,
        reference="running",
        reward_shift=0.0,
    ).validate()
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
