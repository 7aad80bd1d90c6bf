"""--batch-size auto follows the envs in flight that workers report; a number keeps the paper's N.

The auto rule is N = max(--batch-min, ⌈--batch-per-env × E⌉) (even for es), with E the envs in
lockstep of every worker that reported in the last STATUS_FRESH_S seconds. A number is the paper's
fixed N: whatever the workers report, every batch has exactly N results and θ follows the paper's
estimator and Adam step for step (checked against the estimator and optimizer called directly).
"""

from __future__ import annotations

import numpy as np
import pytest

from dfd.learner.batcher import ThetaWindow, auto_batch_size
from dfd.learner.estimators import estimate
from dfd.learner.optim import make_optimizer
from dfd.learner.options import LearnerOptions, OptionError
from dfd.learner.service import STATUS_FRESH_S, Learner
from dfd.protocol.keys import Keys
from dfd.protocol.records import Result
from dfd.protocol.status import WorkerStatus, encode_status

KEYS = Keys("bs")


def _learner(**kw) -> Learner:
    opts = LearnerOptions(
        env="InvertedPendulum-v5", run_id="bs", noise_size=2**20, hidden=(8,), **kw
    ).validate()
    return Learner.create(opts, 4, 1, 1000)


def _status(envs: int) -> bytes:
    return encode_status(WorkerStatus(busy=1.0, env_steps=0, rss=0, envs=envs, episodes=0))


def _results(learner: Learner, n: int, rng: np.random.Generator) -> list[Result]:
    d = learner.spec.num_params
    return [
        Result(float(rng.normal()), learner.noise.sample_offset(rng, d), 20, learner.update)
        for _ in range(n)
    ]


def test_the_rule() -> None:
    assert auto_batch_size(0, 1.25, 40) == 40
    assert auto_batch_size(32, 1.25, 40) == 40
    assert auto_batch_size(64, 1.25, 40) == 80
    assert auto_batch_size(33, 2.0, 8) == 66
    assert auto_batch_size(33, 1.5, 8) == 50  # ⌈49.5⌉
    assert auto_batch_size(33, 1.5, 8, even=True) == 50
    assert auto_batch_size(3, 1.0, 7, even=True) == 8
    with pytest.raises(ValueError):
        auto_batch_size(4, 0.0, 8)


def test_the_default_rule_is_20_up_to_128_envs_then_five_per_thirty_two() -> None:
    """The defaults' N (docs/scaling.md, "N = E / 6.4"): at 128 and 256 one-env workers N = E / 6.4
    reached Hopper-v5's 2000 in less virtual time than N = E / 3.2, at 64 in less than N = 40."""
    lr = _learner(batch_size="auto")
    for envs, n in ((8, 20), (64, 20), (128, 20), (129, 21), (256, 40), (1024, 160)):
        lr.ingest_status(KEYS.status("a"), _status(envs), now=0.0)
        assert lr.batcher.batch_size == n, envs


def test_auto_follows_the_envs_workers_report() -> None:
    lr = _learner(batch_size="auto", batch_per_env=2.0, batch_min=10)
    assert lr.batcher.batch_size == 10  # nobody has reported yet
    lr.ingest_status(KEYS.status("a"), _status(16), now=0.0)
    assert lr.batcher.batch_size == 32
    lr.ingest_status(KEYS.status("b"), _status(16), now=1.0)
    assert lr.batcher.batch_size == 64 and lr.envs_in_flight(1.0) == 32
    # "a" falls silent: once its report is stale, only "b"'s envs count
    lr.ingest_status(KEYS.status("b"), _status(16), now=STATUS_FRESH_S + 0.5)
    assert lr.batcher.batch_size == 32
    rng = np.random.default_rng(0)
    for r in _results(lr, 40, rng):
        lr.ingest_result(r)
    fields = lr.step()
    assert fields["batch_size"] == 32 and len(lr.batcher.pending_results()) == 8


@pytest.mark.parametrize(("scale", "factor"), [("none", 1.0), ("sqrt", 8**0.5)])
def test_lr_scale_follows_n(scale: str, factor: float) -> None:
    """--lr-scale sqrt: the optimizer's lr is --lr × √(N / --batch-min) at the N in force, and
    the step it makes is Adam's at that lr; none keeps --lr whatever N is."""
    lr = _learner(batch_size="auto", batch_per_env=1.0, batch_min=10, lr_scale=scale)
    assert lr.optimizer.lr == pytest.approx(0.01)
    lr.ingest_status(KEYS.status("a"), _status(80), now=0.0)
    assert lr.batcher.batch_size == 80 and lr.optimizer.lr == pytest.approx(0.01 * factor)
    rng = np.random.default_rng(4)
    batch = _results(lr, 80, rng)
    for r in batch:
        lr.ingest_result(r)
    theta, window = lr.theta.copy(), ThetaWindow(lr.opts.max_staleness)
    window.push(0, theta)
    fields = lr.step()
    assert fields["lr"] == pytest.approx(0.01 * factor)
    est = estimate("dfd", batch, theta_u=theta, update=0, window=window, noise=lr.noise, sigma=0.02)
    opt = make_optimizer("adam", lr.spec.num_params, 0.01 * factor)
    want = (theta.astype(np.float64) + opt.step(est.grad)).astype(np.float32)
    assert np.array_equal(lr.theta, want)
    lr.ingest_status(KEYS.status("a"), _status(20), now=1.0)  # fewer envs: N and lr back down
    back = 2**0.5 if scale == "sqrt" else 1.0
    assert lr.batcher.batch_size == 20 and lr.optimizer.lr == pytest.approx(0.01 * back)


def test_bad_lr_scale_is_refused() -> None:
    with pytest.raises(OptionError, match="lr-scale"):
        LearnerOptions(lr_scale="linear").validate()


def test_auto_follows_a_worker_that_changes_its_envs_at_once() -> None:
    """The fleet's figures are refreshed at most once a second of reports, but a worker that
    joins or changes its envs moves N with the very report that says so."""
    lr = _learner(batch_size="auto", batch_per_env=1.0, batch_min=4)
    for i in range(50):
        lr.ingest_status(KEYS.status(f"w{i}"), _status(4), now=0.001 * i)
    assert lr.batcher.batch_size == 200
    lr.ingest_status(KEYS.status("w7"), _status(20), now=0.2)  # same worker, more envs
    assert lr.batcher.batch_size == 216 and lr.envs_in_flight(0.2) == 216
    lr.ingest_status(KEYS.status("w7"), _status(20), now=0.3)  # the same report again
    assert lr.batcher.batch_size == 216


def test_auto_is_even_for_es() -> None:
    lr = _learner(method="es", batch_size="auto", batch_per_env=1.0, batch_min=4)
    lr.ingest_status(KEYS.status("a"), _status(7), now=0.0)
    assert lr.batcher.batch_size == 8


def test_a_number_is_the_papers_fixed_batch_whatever_workers_report() -> None:
    lr = _learner(batch_size=12)
    window = ThetaWindow(lr.opts.max_staleness)
    window.push(0, lr.theta)
    theta = lr.theta.copy()
    opt = make_optimizer("adam", lr.spec.num_params, lr.opts.lr)
    rng = np.random.default_rng(1)
    for u in range(6):
        lr.ingest_status(KEYS.status(f"w{u}"), _status(1000), now=float(u))
        # a mix of current and delayed results (of the previous two θ)
        batch = _results(lr, 12, rng)
        batch = [
            Result(r.reward, r.seed, r.length, max(0, u - (i % 3))) for i, r in enumerate(batch)
        ]
        for r in batch:
            lr.ingest_result(r)
        fields = lr.step()
        assert fields["batch_size"] == 12 and lr.batcher.batch_size == 12
        est = estimate(
            "dfd", batch, theta_u=theta, update=u, window=window, noise=lr.noise, sigma=0.02
        )
        theta = (theta.astype(np.float64) + opt.step(est.grad)).astype(np.float32)
        window.push(u + 1, theta)
        assert np.array_equal(lr.theta, theta)


@pytest.mark.parametrize("bad", ["many", "0", 1.5])
def test_bad_batch_sizes_are_refused(bad) -> None:
    from dfd.learner.cli import build_options

    with pytest.raises(OptionError):
        build_options({"batch_size": bad}).validate()
