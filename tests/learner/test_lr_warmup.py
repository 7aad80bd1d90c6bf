"""--lr-warmup U: update u takes (u + 1) / U of the optimizer's step, then the whole of it."""

from __future__ import annotations

import numpy as np
import pytest

from dfd.learner.options import LearnerOptions, OptionError
from dfd.learner.service import Learner
from dfd.protocol.records import Result, ResultColumns


def learner(**kw) -> Learner:
    opts = LearnerOptions(
        env="InvertedPendulum-v5", run_id="warm", noise_size=2**16, hidden=(4,), batch_size=4,
        reward_shift=0.0, **kw,
    ).validate()  # fmt: skip
    return Learner.create(opts, 4, 1, 1000)


def feed(lr: Learner, u: int) -> None:
    rows = [Result(float((7 * i + u) % 5), 100 * u + 11 * i, 10 + i, u) for i in range(4)]
    lr.ingest_records(None, ResultColumns.from_results(rows), 0.0)


@pytest.mark.parametrize("theta_delta", ["sign", "replay"])
def test_the_step_grows_to_its_full_size_over_the_warmup(theta_delta: str) -> None:
    """Also where workers replay the step (--theta-delta replay): the learner's θ is then the
    replayed one, so the warmed-up rate must be in what is replayed."""
    every = 25 if theta_delta == "replay" else 1
    warm = learner(lr_warmup=4, theta_delta=theta_delta, keyframe_every=every)
    plain = learner(theta_delta=theta_delta, keyframe_every=every)
    assert warm.replaying == (theta_delta == "replay")
    start = plain.theta.copy()
    assert np.array_equal(warm.theta, start)
    feed(warm, 0), feed(plain, 0)
    f_warm, f_plain = warm.step(), plain.step()
    # the same batch on the same θ_0: the same estimate, a quarter of the step
    np.testing.assert_allclose(warm.theta - start, 0.25 * (plain.theta - start), rtol=1e-5)
    assert f_warm["lr"] == pytest.approx(0.25 * f_plain["lr"])
    lrs = [f_warm["lr"]]
    for u in range(1, 6):
        feed(warm, u)
        lrs.append(warm.step()["lr"])
    assert lrs == pytest.approx([0.25 * plain.opts.lr * k for k in (1, 2, 3, 4, 4, 4)])


def test_lr_warmup_is_checked() -> None:
    assert LearnerOptions(env="Hopper-v5", lr_warmup=30).validate().lr_warmup == 30
    for bad in (-1, 2.5, True):
        with pytest.raises(OptionError, match="--lr-warmup must be a whole number"):
            LearnerOptions(env="Hopper-v5", lr_warmup=bad).validate()
