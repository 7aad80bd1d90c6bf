"""--adam-beta1: Adam's first-moment decay, the paper's 0.9 unless given.

The learner's step must be Adam's at that β1 exactly (checked against the optimizer called
directly), the value must survive a checkpoint, and a value Adam cannot take, or one given to
another optimizer, is refused by name.
"""

from __future__ import annotations

import numpy as np
import pytest

from dfd.learner.batcher import ThetaWindow
from dfd.learner.estimators import estimate
from dfd.learner.optim import make_optimizer
from dfd.learner.options import LearnerOptions, OptionError
from dfd.learner.service import Learner
from dfd.protocol.records import Result


def _learner(**kw) -> Learner:
    opts = LearnerOptions(
        env="InvertedPendulum-v5", run_id="b1", noise_size=2**20, hidden=(8,), batch_size=12, **kw
    ).validate()
    return Learner.create(opts, 4, 1, 1000)


def _batch(learner: Learner, rng: np.random.Generator) -> list[Result]:
    d = learner.spec.num_params
    return [
        Result(float(rng.normal()), learner.noise.sample_offset(rng, d), 20, learner.update)
        for _ in range(learner.batcher.batch_size)
    ]


@pytest.mark.parametrize("beta1", [0.9, 0.5, 0.0])
def test_the_step_is_adams_at_that_beta1(beta1: float) -> None:
    lr = _learner(adam_beta1=beta1)
    assert lr.optimizer.beta1 == beta1
    opt = make_optimizer("adam", lr.spec.num_params, 0.01, beta1=beta1)
    theta = lr.theta.copy()
    rng = np.random.default_rng(7)
    for u in range(4):
        window = ThetaWindow(lr.opts.max_staleness)
        window.push(u, theta)
        batch = _batch(lr, rng)
        for r in batch:
            lr.ingest_result(r)
        lr.step()
        est = estimate(
            "dfd", batch, theta_u=theta, update=u, window=window, noise=lr.noise, sigma=0.02
        )
        theta = (theta.astype(np.float64) + opt.step(est.grad)).astype(np.float32)
        assert np.array_equal(lr.theta, theta), f"update {u}"


def test_beta1_changes_the_steps_after_the_first() -> None:
    """Adam's bias correction makes the first step the same for any β1; the second differs."""
    thetas = {}
    for beta1 in (0.9, 0.0):
        lr = _learner(adam_beta1=beta1)
        rng = np.random.default_rng(3)
        out = []
        for _ in range(2):
            for r in _batch(lr, rng):
                lr.ingest_result(r)
            lr.step()
            out.append(lr.theta.copy())
        thetas[beta1] = out
    assert np.allclose(thetas[0.9][0], thetas[0.0][0], rtol=0, atol=1e-7)
    assert not np.allclose(thetas[0.9][1], thetas[0.0][1], rtol=0, atol=1e-6)


def test_beta1_is_kept_in_the_checkpointed_state() -> None:
    lr = _learner(adam_beta1=0.3)
    state = lr.optimizer.state_dict()
    assert state["beta1"] == 0.3
    fresh = make_optimizer("adam", lr.spec.num_params, 0.01)
    fresh.load_state_dict(state)
    assert fresh.beta1 == 0.3


@pytest.mark.parametrize("bad", [1.0, -0.1, 1.5])
def test_out_of_range_is_refused(bad: float) -> None:
    with pytest.raises(OptionError, match=r"--adam-beta1 must be in \[0, 1\)"):
        LearnerOptions(adam_beta1=bad).validate()


def test_refused_for_sgd() -> None:
    with pytest.raises(OptionError, match="--adam-beta1 is Adam's"):
        LearnerOptions(method="ars", adam_beta1=0.5).validate()
    LearnerOptions(method="ars").validate()  # the default is no choice made
