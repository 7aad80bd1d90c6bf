"""--reward-shift: training rewards R − shift × length, auto = the env's alive bonus.

auto resolves to the env's per-step alive bonus (gymnasium MuJoCo ``healthy_reward``) under
--batch-size auto and to 0 with a number, so `--batch-size 40` stays the paper's estimator.
The learner's update is the estimator's on the shifted rewards; evaluation returns never shift.
"""

from __future__ import annotations

import numpy as np
import pytest

from dfd.learner.batcher import ThetaWindow
from dfd.learner.cli import build_options
from dfd.learner.estimators import estimate
from dfd.learner.optim import make_optimizer
from dfd.learner.options import LearnerOptions, OptionError, env_alive_bonus
from dfd.learner.service import Learner
from dfd.protocol.records import Result


@pytest.mark.parametrize(
    ("env", "bonus"),
    [
        ("Hopper-v5", 1.0),
        ("Walker2d-v5", 1.0),
        ("Humanoid-v5", 5.0),
        ("HalfCheetah-v5", 0.0),
        ("InvertedPendulum-v5", 0.0),
        ("NoSuchEnv-v0", 0.0),
    ],
)
def test_alive_bonus_of_envs(env: str, bonus: float) -> None:
    assert env_alive_bonus(env) == bonus


def test_auto_resolves_with_the_batch_size_rule() -> None:
    assert LearnerOptions(env="Hopper-v5", reward_shift="auto").resolved_reward_shift == 1.0
    paper = LearnerOptions(env="Hopper-v5", reward_shift="auto", batch_size=40)
    assert paper.resolved_reward_shift == 0.0
    assert LearnerOptions(env="HalfCheetah-v5", reward_shift="auto").resolved_reward_shift == 0.0
    given = LearnerOptions(env="Hopper-v5", reward_shift=2.5, batch_size=40)
    assert given.resolved_reward_shift == 2.5


@pytest.mark.parametrize("text", ["auto", "AUTO", "1", "0.5", "-2"])
def test_cli_values(text: str) -> None:
    opts = build_options({"reward_shift": text}).validate()
    assert opts.reward_shift == ("auto" if text.lower() == "auto" else float(text))


@pytest.mark.parametrize("bad", ["many", "nan", "inf", ""])
def test_bad_values_are_refused(bad: str) -> None:
    with pytest.raises(OptionError, match="reward-shift"):
        build_options({"reward_shift": bad}).validate()


@pytest.mark.parametrize(("batch_size", "shift"), [("auto", 1.0), (12, 0.0)])
def test_the_learner_steps_on_shifted_rewards(batch_size, shift: float) -> None:
    """Hopper-v5 with the default --reward-shift: θ follows the estimator on R − shift × length
    and Adam, step for step; a number for --batch-size keeps the rewards as they came. (No
    --lookahead here: it has its own test, tests/learner/test_lookahead.py.)"""
    opts = LearnerOptions(
        env="Hopper-v5",
        run_id="rs",
        noise_size=2**20,
        hidden=(8,),
        batch_size=batch_size,
        batch_min=12,
        lookahead=0.0,
    ).validate()
    lr = Learner.create(opts, 11, 3, 1000)
    assert lr.reward_shift == shift
    window = ThetaWindow(opts.max_staleness)
    window.push(0, lr.theta)
    theta = lr.theta.copy()
    opt = make_optimizer("adam", lr.spec.num_params, opts.lr)
    rng = np.random.default_rng(3)
    d = lr.spec.num_params
    for u in range(4):
        batch = [
            Result(
                float(rng.normal(300.0, 50.0)),
                lr.noise.sample_offset(rng, d),
                int(rng.integers(20, 400)),
                max(0, u - i % 2),
            )
            for i in range(12)
        ]
        for r in batch:
            lr.ingest_result(r)
        lr.step()
        shifted = [Result(r.reward - shift * r.length, r.seed, r.length, r.update) for r in batch]
        est = estimate(
            "dfd",
            shifted,
            theta_u=theta,
            update=u,
            window=window,
            noise=lr.noise,
            sigma=opts.sigma,
            reference=opts.resolved_reference,
        )
        theta = (theta.astype(np.float64) + opt.step(est.grad)).astype(np.float32)
        window.push(u + 1, theta)
        assert np.array_equal(lr.theta, theta)
