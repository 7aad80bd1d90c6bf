"""--lookahead F: workers evaluate θ_u + F × (θ_u − θ_{u−1}), the optimizer's θ_u stays the point
every λ_i is measured from (the default under --batch-size auto, F following the staleness).

Checked against explicit λ_i = σ s_i ε_i + ψ_{u_i} − φ_u (ψ: the published θs, φ: the
optimizer's), against Adam called directly, through a checkpoint, and for auto's F (the mean
staleness of the last updates' results). Values it cannot take are refused by name.
"""

from __future__ import annotations

import numpy as np
import pytest

from dfd.learner.batcher import ThetaWindow
from dfd.learner.cli import build_options
from dfd.learner.estimators import estimate
from dfd.learner.optim import make_optimizer
from dfd.learner.options import LearnerOptions, OptionError
from dfd.learner.service import LOOKAHEAD_UPDATES, Learner
from dfd.protocol.noise import NoiseTable
from dfd.protocol.records import Result
from tests.learner.test_estimators import (
    SIGMA,
    assert_matches,
    offset_sign,
    perturbed_results,
    theta_history,
    window_of,
)


def _learner(**kw) -> Learner:
    kw = {"batch_size": 12, **kw}
    opts = LearnerOptions(
        env="InvertedPendulum-v5", run_id="la", noise_size=2**20, hidden=(8,), **kw
    ).validate()
    return Learner.create(opts, 4, 1, 1000)


def _mixed_batch(learner: Learner, rng: np.random.Generator) -> list[Result]:
    """12 results of θ_u, θ_{u−1} and θ_{u−2} (as far back as there are θs)."""
    d = learner.spec.num_params
    u = learner.update
    return [
        Result(float(rng.normal()), learner.noise.sample_offset(rng, d), 20, max(0, u - (i % 3)))
        for i in range(learner.batcher.batch_size)
    ]


def test_the_estimate_is_about_the_given_theta_with_every_result_displaced() -> None:
    """With current_nu, current results too carry ν = ψ_u − φ: λ_i = σ s_i ε_i + ψ_{u_i} − φ."""
    noise = NoiseTable.in_memory(11, 2**16)
    d = 29
    rng = np.random.default_rng(5)
    published = theta_history(rng, d, updates=6, step=0.1)
    u = len(published) - 1
    phi = (published[u] - 0.05 * rng.normal(size=d) / np.sqrt(d)).astype(np.float32)
    results = perturbed_results(rng, noise, published, [0, 0, 0, 1, 1, 2, 3, 0] * 4, np.sum)

    est = estimate(
        "dfd",
        results,
        theta_u=phi,
        update=u,
        window=window_of(published),
        noise=noise,
        sigma=SIGMA,
        current_nu=True,
    )

    rewards = np.array([r.reward for r in results])
    z = (rewards - rewards.mean()) / rewards.std()
    current = np.array([r.update == u for r in results])
    z_ref = z[current].mean() if 5 * current.sum() >= len(results) else 0.0
    want = np.zeros(d)
    for r, z_i in zip(results, z, strict=True):
        offset, sign = offset_sign(r.seed)
        lam = (
            SIGMA * sign * noise.get(offset, d).astype(np.float64)
            + published[r.update].astype(np.float64)
            - phi.astype(np.float64)
        )
        want += (z_i - z_ref) * lam / (lam @ lam)
    assert_matches(est.grad, want / len(results))
    # without current_nu the current results would point along σε alone: a different estimate
    plain = estimate(
        "dfd", results, theta_u=phi, update=u, window=window_of(published), noise=noise, sigma=SIGMA
    )
    assert not np.allclose(plain.grad, est.grad)


@pytest.mark.parametrize("factor", [1.0, 2.5])
def test_published_theta_runs_factor_steps_ahead_of_adams(factor: float) -> None:
    lr = _learner(lookahead=factor)
    d = lr.spec.num_params
    opt = make_optimizer("adam", d, lr.opts.lr)
    phi = lr.theta.copy()
    window = ThetaWindow(lr.opts.max_staleness)
    window.push(0, lr.theta.copy())
    rng = np.random.default_rng(3)
    for u in range(8):
        batch = _mixed_batch(lr, rng)
        for r in batch:
            lr.ingest_result(r)
        fields = lr.step()
        est = estimate(
            "dfd",
            batch,
            theta_u=phi,
            update=u,
            window=window,
            noise=lr.noise,
            sigma=lr.opts.sigma,
            current_nu=True,
        )
        new_phi = (phi.astype(np.float64) + opt.step(est.grad)).astype(np.float32)
        ahead = (new_phi + factor * (new_phi.astype(np.float64) - phi)).astype(np.float32)
        phi = new_phi
        window.push(u + 1, ahead)
        assert np.array_equal(lr.theta_target, phi), f"update {u}"
        assert np.array_equal(lr.theta, ahead), f"update {u}"
        assert np.array_equal(lr.window.get(u + 1), ahead)
        assert lr.theta_message(1).theta is lr.theta  # what workers get is the one ahead
        assert fields["lookahead"] == factor
    assert not np.array_equal(lr.theta, lr.theta_target)


def test_auto_takes_the_mean_staleness_of_the_last_updates() -> None:
    lr = _learner(lookahead="auto", batch_size="auto")
    assert lr.opts.resolved_lookahead == "staleness"
    rng = np.random.default_rng(4)
    stale: list[tuple[float, int]] = []
    for _ in range(LOOKAHEAD_UPDATES + 4):
        batch = _mixed_batch(lr, rng)
        for r in batch:
            lr.ingest_result(r)
        u = lr.update
        stale.append((sum(u - r.update for r in batch), len(batch)))
        fields = lr.step()
        last = stale[-LOOKAHEAD_UPDATES:]
        want = sum(s for s, _ in last) / sum(c for _, c in last)
        assert fields["lookahead"] == pytest.approx(want)
    assert 0.5 < fields["lookahead"] < 1.5  # staleness 0, 1, 2 in turn


@pytest.mark.parametrize(
    "kw, want",
    [
        ({}, "staleness"),  # the defaults: --batch-size auto, dfd, full θ
        ({"keyframe_every": 10, "theta_delta": "sign"}, "staleness"),
        ({"batch_size": 40}, 0.0),  # a number: the paper's learner
        ({"method": "fd"}, 0.0),
        ({"method": "es"}, 0.0),
        ({"keyframe_every": 10, "theta_delta": "replay"}, 0.0),  # workers recompute θ exactly
        ({"lookahead": 1.5, "batch_size": 40}, 1.5),
        ({"lookahead": 0.0}, 0.0),
    ],
)
def test_what_auto_resolves_to(kw: dict, want) -> None:
    opts = LearnerOptions(env="InvertedPendulum-v5", run_id="la", **kw).validate()
    assert opts.resolved_lookahead == want


def test_zero_is_the_papers_learner() -> None:
    """F = 0 (with a numeric --batch-size, auto's too) publishes the optimizer's θ and adds no
    metrics field."""
    lr, plain = _learner(lookahead=0.0), _learner()
    rng = np.random.default_rng(6)
    for _ in range(5):
        batch = _mixed_batch(lr, rng)
        for r in batch:
            lr.ingest_result(r)
            plain.ingest_result(r)
        fields = lr.step()
        plain.step()
        assert "lookahead" not in fields
        assert np.array_equal(lr.theta, plain.theta) and lr.theta is lr.theta_target


def test_a_checkpoint_keeps_both_thetas() -> None:
    lr = _learner(lookahead=1.5)
    rng = np.random.default_rng(8)
    for _ in range(4):
        for r in _mixed_batch(lr, rng):
            lr.ingest_result(r)
        lr.step()
    state = lr.to_state(1.0)
    back = Learner.restore(lr.opts, state, 4, 1, 1000)
    assert np.array_equal(back.theta, lr.theta)
    assert np.array_equal(back.theta_target, lr.theta_target)
    batch = _mixed_batch(lr, rng)
    for r in batch:
        lr.ingest_result(r)
        back.ingest_result(r)
    lr.step()
    back.step()
    assert np.array_equal(back.theta, lr.theta)
    assert np.array_equal(back.theta_target, lr.theta_target)


@pytest.mark.parametrize("reference", ["running", "auto"])
def test_a_resumed_run_continues_auto_s_lookahead_bit_for_bit(reference: str) -> None:
    """auto's F and the running reference average over the last updates: a checkpoint keeps
    those histories, so the restored learner publishes the θ the original one does."""
    lr = _learner(lookahead="auto", batch_size="auto", reference=reference)
    rng = np.random.default_rng(9)
    for _ in range(LOOKAHEAD_UPDATES - 3):
        for r in _mixed_batch(lr, rng):
            lr.ingest_result(r)
        lr.step()
    back = Learner.restore(lr.opts, lr.to_state(1.0), 4, 1, 1000)
    for _ in range(3):
        batch = _mixed_batch(lr, rng)
        for r in batch:
            lr.ingest_result(r)
            back.ingest_result(r)
        want, got = lr.step(), back.step()
        assert got["lookahead"] == want["lookahead"] > 0
        assert np.array_equal(back.theta, lr.theta)
        assert np.array_equal(back.theta_target, lr.theta_target)


def test_the_flag_parses_numbers_and_auto() -> None:
    assert build_options({"lookahead": "auto"}).lookahead == "auto"
    assert build_options({"lookahead": "2.5"}).lookahead == 2.5


@pytest.mark.parametrize(
    "kw, says",
    [
        ({"lookahead": -1.0}, "--lookahead must be"),
        ({"lookahead": float("inf")}, "--lookahead must be"),
        ({"lookahead": "soon"}, "--lookahead must be"),
        ({"lookahead": 1.0, "method": "fd"}, "--lookahead is dfd's"),
        ({"lookahead": 1.0, "method": "es"}, "--lookahead is dfd's"),
        (
            {"lookahead": 1.0, "keyframe_every": 10, "theta_delta": "replay"},
            "--theta-delta replay",
        ),
    ],
)
def test_values_it_cannot_take_are_refused(kw: dict, says: str) -> None:
    with pytest.raises(OptionError, match=says):
        LearnerOptions(env="InvertedPendulum-v5", run_id="la", **kw).validate()
    with pytest.raises(OptionError, match="--lookahead must be"):
        build_options({"lookahead": "soon"})


def test_sign_deltas_follow_the_theta_ahead() -> None:
    """Under sign deltas the published θ tracks θ_u + F × step, not the optimizer's θ_u."""
    lr = _learner(lookahead=3.0, keyframe_every=50, theta_delta="sign")
    rng = np.random.default_rng(9)
    for _ in range(30):
        before = lr.theta_target.astype(np.float64)
        for r in _mixed_batch(lr, rng):
            lr.ingest_result(r)
        lr.step()
    phi = lr.theta_target.astype(np.float64)
    ahead = phi + 3.0 * (phi - before)
    published = lr.theta.astype(np.float64)
    assert not np.array_equal(published, ahead)  # a sign delta's lag: not exact
    assert np.linalg.norm(published - ahead) < np.linalg.norm(published - phi)
