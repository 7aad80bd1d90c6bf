"""--split-diagnostics and grad_cos_prev: how much of a batch's estimate is signal."""

from __future__ import annotations

import numpy as np
import pytest

from dfd.learner.diagnostics import result_contributions, split_diagnostics
from dfd.learner.estimators import estimate
from dfd.learner.options import LearnerOptions
from dfd.learner.service import Learner
from dfd.protocol.noise import NoiseTable
from dfd.protocol.records import Result, ResultColumns
from tests.learner.test_estimators import (
    SIGMA,
    explicit_lambda,
    perturbed_results,
    theta_history,
    window_of,
)


@pytest.fixture(scope="module")
def noise() -> NoiseTable:
    return NoiseTable.in_memory(5, 2**17)


def batch_of(noise, d=16, n=60, updates=5, staleness=(0, 1, 2), reward_fn=None, seed=0):
    rng = np.random.default_rng(seed)
    thetas = theta_history(rng, d, updates, step=0.05)
    a = rng.normal(size=d)
    fn = reward_fn or (lambda alpha: float(a @ alpha))
    stale = [staleness[i % len(staleness)] for i in range(n)]
    return thetas, perturbed_results(rng, noise, thetas, stale, fn), a


@pytest.mark.parametrize(
    ("method", "direction", "current_nu"),
    [
        ("dfd", "lambda", False),
        ("dfd", "lambda", True),
        ("dfd", "epsilon", False),
        ("fd", "auto", False),
        ("es", "auto", False),
    ],
)
def test_the_terms_add_up_to_the_estimate(noise, method, direction, current_nu) -> None:
    thetas, batch, _ = batch_of(noise)
    u = len(thetas) - 1
    window = window_of(thetas)
    # with the lookahead the optimizer's θ_u is not the published one the results ran on
    theta_u = (thetas[u] + 0.01).astype(np.float32) if current_nu else thetas[u]
    est = estimate(
        method, batch, theta_u=theta_u, update=u, window=window, noise=noise, sigma=SIGMA,
        direction=direction, current_nu=current_nu,
    )  # fmt: skip
    update_n = np.array([r.update for r in batch if method == "dfd" or r.update == u])
    terms = result_contributions(est, update_n, noise, SIGMA, theta_u, window)
    assert terms.shape == (est.used, len(theta_u))
    np.testing.assert_allclose(terms.sum(0) / est.used, est.grad, atol=1e-6 * terms.std())
    if method == "dfd" and direction == "lambda" and not current_nu:
        # each term is w_i λ_i, λ_i = σ s_i ε_i + θ_{u_i} − θ_u written out one at a time
        for i, r in enumerate(batch):
            lam = explicit_lambda(r, thetas, u, noise, SIGMA)
            np.testing.assert_allclose(terms[i], est.weights_n[i] * lam, rtol=1e-4, atol=1e-9)


def test_a_mismatched_update_list_is_an_error(noise) -> None:
    thetas, batch, _ = batch_of(noise)
    window = window_of(thetas)
    est = estimate("dfd", batch, theta_u=thetas[-1], update=4, window=window, noise=noise,
                   sigma=SIGMA)  # fmt: skip
    with pytest.raises(ValueError, match="updates for"):
        result_contributions(est, np.zeros(3, np.int64), noise, SIGMA, thetas[-1], window)


def test_halves_agree_when_the_batch_is_signal_and_not_when_it_is_noise(noise) -> None:
    # a linear objective in 8 dimensions, 400 results: both halves find its slope
    thetas, batch, a = batch_of(noise, d=8, n=400, staleness=(0,))
    window = window_of(thetas)
    est = estimate("dfd", batch, theta_u=thetas[-1], update=4, window=window, noise=noise,
                   sigma=SIGMA)  # fmt: skip
    out = split_diagnostics(batch, est, window, 4, noise, SIGMA)
    assert out["split_half_cos"] > 0.9
    assert out["current_delayed_cos"] is None  # nothing delayed
    cos_a = est.grad @ a / (np.linalg.norm(est.grad) * np.linalg.norm(a))
    assert cos_a > 0.9
    # rewards that do not depend on θ, in 2000 dimensions: two halves share nothing
    rng = np.random.default_rng(3)
    thetas, batch, _ = batch_of(noise, d=2000, n=80, staleness=(0,),
                                reward_fn=lambda _: float(rng.normal()))  # fmt: skip
    window = window_of(thetas)
    est = estimate("dfd", batch, theta_u=thetas[-1], update=4, window=window, noise=noise,
                   sigma=SIGMA)  # fmt: skip
    out = split_diagnostics(batch, est, window, 4, noise, SIGMA)
    assert abs(out["split_half_cos"]) < 0.15  # ~N(0, 1/√2000): 0.15 is 6.7 of its sd
    # no signal: ‖G‖² estimated near 0 against the noise, so the noise scale is huge
    assert abs(out["grad_sq_est"]) < 0.15 * out["grad_noise_trace"] / 40


@pytest.mark.parametrize("n", [40, 41])
def test_the_estimate_is_signal_plus_noise_over_n(noise, n) -> None:
    """With halves a, b of h results each and g = (a + b) / 2: ‖g‖² = a·b + h‖a − b‖²/2 / (2h),
    i.e. grad_sq_est + grad_noise_trace / 2h; an odd result out sits out of both halves."""
    thetas, batch, a = batch_of(noise, d=30, n=n, staleness=(0, 1, 2))
    window = window_of(thetas)
    est = estimate("dfd", batch, theta_u=thetas[-1], update=4, window=window, noise=noise,
                   sigma=SIGMA)  # fmt: skip
    out = split_diagnostics(batch, est, window, 4, noise, SIGMA)
    h = n // 2
    update_n = np.array([r.update for r in batch])
    terms = result_contributions(est, update_n, noise, SIGMA, thetas[-1], window)
    perm = np.random.default_rng(4).permutation(n)
    g_halves = terms[perm[: 2 * h]].mean(0)
    want = float(g_halves @ g_halves)
    assert out["grad_sq_est"] + out["grad_noise_trace"] / (2 * h) == pytest.approx(want)
    if n % 2 == 0:
        assert want == pytest.approx(float(est.grad @ est.grad))
    assert out["grad_noise_trace"] > 0


def test_current_and_delayed_parts_point_the_same_way_on_one_slope(noise) -> None:
    # half current, half one update old, all on one linear objective
    thetas, batch, _ = batch_of(noise, d=8, n=400, staleness=(0, 1))
    window = window_of(thetas)
    est = estimate("dfd", batch, theta_u=thetas[-1], update=4, window=window, noise=noise,
                   sigma=SIGMA, direction="lambda")  # fmt: skip
    out = split_diagnostics(batch, est, window, 4, noise, SIGMA)
    assert out["current_delayed_cos"] > 0.8
    # fd drops the delayed half; its halves are of the current results
    est_fd = estimate("fd", batch, theta_u=thetas[-1], update=4, window=window, noise=noise,
                      sigma=SIGMA)  # fmt: skip
    out_fd = split_diagnostics(batch, est_fd, window, 4, noise, SIGMA)
    assert out_fd["split_half_cos"] > 0.8 and out_fd["current_delayed_cos"] is None


def test_the_split_is_the_same_for_the_same_update(noise) -> None:
    rng = np.random.default_rng(9)
    thetas, batch, _ = batch_of(noise, d=50, n=40, reward_fn=lambda _: float(rng.normal()))
    window = window_of(thetas)
    est = estimate("dfd", batch, theta_u=thetas[-1], update=4, window=window, noise=noise,
                   sigma=SIGMA)  # fmt: skip
    first = split_diagnostics(batch, est, window, 4, noise, SIGMA)
    assert split_diagnostics(batch, est, window, 4, noise, SIGMA) == first


def learner(**kw) -> Learner:
    opts = LearnerOptions(
        env="InvertedPendulum-v5", run_id="split", noise_size=2**16, hidden=(4,), batch_size=8,
        reward_shift=0.0, **kw,
    ).validate()  # fmt: skip
    return Learner.create(opts, 4, 1, 1000)


def feed(lr: Learner, u: int, stale: int = 0) -> None:
    rows = [
        Result(float((7 * i + 3 * u) % 5), 100 * u + 13 * i, 10 + i, max(0, u - stale * (i % 2)))
        for i in range(8)
    ]
    lr.ingest_records(None, ResultColumns.from_results(rows), 0.0)


def test_the_learner_reports_them_only_when_asked() -> None:
    plain, split = learner(), learner(split_diagnostics=True)
    rows_plain, rows_split = [], []
    for u in range(4):
        feed(plain, u, stale=1), feed(split, u, stale=1)
        rows_plain.append(plain.step())
        rows_split.append(split.step())
    # the same estimates either way: the option only adds figures
    np.testing.assert_array_equal(plain.theta, split.theta)
    assert "split_half_cos" not in rows_plain[-1]
    assert rows_split[0]["grad_cos_prev"] is None  # no estimate before the first
    for row in rows_split[1:]:
        assert -1.0 <= row["grad_cos_prev"] <= 1.0
        assert -1.0 <= row["split_half_cos"] <= 1.0
        assert -1.0 <= row["current_delayed_cos"] <= 1.0
        assert row["grad_noise_trace"] >= 0 and row["grad_sq_est"] is not None
    # grad_cos_prev is the cosine of the consecutive estimates the learner made
    g_prev = None
    again = learner()
    for u in range(4):
        feed(again, u, stale=1)
        row = again.step()
        g = again.last_estimate.grad
        if g_prev is not None:
            want = g_prev @ g / (np.linalg.norm(g_prev) * np.linalg.norm(g))
            assert row["grad_cos_prev"] == pytest.approx(want)
        g_prev = g.copy()


def test_grad_cos_prev_survives_a_checkpoint() -> None:
    lr = learner()
    for u in range(3):
        feed(lr, u, stale=1)
        lr.step()
    state = lr.to_state(1.0)
    assert state.last_grad is not None and np.array_equal(state.last_grad, lr.last_estimate.grad)
    back = Learner.restore(lr.opts, state, 4, 1, 1000)
    feed(lr, 3, stale=1), feed(back, 3, stale=1)
    row, row_back = lr.step(), back.step()
    assert row_back["grad_cos_prev"] is not None
    assert row_back["grad_cos_prev"] == row["grad_cos_prev"]
