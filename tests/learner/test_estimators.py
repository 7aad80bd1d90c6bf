"""The DFD / FD / ES estimators against independent references and known gradients."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from dfd.learner import estimators
from dfd.learner.batcher import ThetaWindow
from dfd.learner.estimators import centered_ranks, estimate
from dfd.protocol.noise import NoiseTable
from dfd.protocol.records import Result, ResultColumns

SIGMA = 0.02
METHODS = ("dfd", "fd", "es")
"""The estimators of one result at a time; ars (antithetic pairs, top-b) has its own reference in
tests/learner/test_ars.py."""


def assert_matches(got: np.ndarray, want: np.ndarray) -> None:
    """The estimator's passes over ε are float32 (the table's type); an explicit float64 λ_i
    reference agrees to within float32 rounding of the largest component."""
    np.testing.assert_allclose(got, want, rtol=0, atol=2e-6 * np.abs(want).max())


@pytest.fixture(scope="module")
def noise() -> NoiseTable:
    return NoiseTable.in_memory(11, 2**16)


def seed_of(offset: int, sign: int) -> int:
    # Written out here rather than imported: the reference must not share the code under test.
    return offset if sign > 0 else -offset - 1


def offset_sign(seed: int) -> tuple[int, int]:
    return (seed, 1) if seed >= 0 else (-seed - 1, -1)


def theta_history(rng: np.random.Generator, d: int, updates: int, step: float) -> list[np.ndarray]:
    """θ_0 … θ_{updates−1}: a float32 random walk with steps of norm ≈ `step`."""
    thetas = [rng.normal(size=d).astype(np.float32)]
    for _ in range(updates - 1):
        thetas.append((thetas[-1] + step * rng.normal(size=d) / np.sqrt(d)).astype(np.float32))
    return thetas


def window_of(thetas: list[np.ndarray], max_staleness: int = 20) -> ThetaWindow:
    window = ThetaWindow(max_staleness)
    for u, theta in enumerate(thetas):
        window.push(u, theta)
    return window


def perturbed_results(
    rng: np.random.Generator,
    noise: NoiseTable,
    thetas: list[np.ndarray],
    staleness: list[int],
    reward_fn,
) -> list[Result]:
    """One result per entry of `staleness`, of θ_{u−k} ± σε at a random offset."""
    u = len(thetas) - 1
    d = thetas[0].size
    out = []
    for k in staleness:
        offset = int(rng.integers(0, noise.size - d + 1))
        sign = int(rng.choice([1, -1]))
        alpha = thetas[u - k].astype(np.float64) + SIGMA * sign * noise.get(offset, d)
        out.append(
            Result(
                float(reward_fn(alpha)), seed_of(offset, sign), int(rng.integers(1, 1000)), u - k
            )
        )
    return out


def explicit_lambda(r: Result, thetas, u: int, noise: NoiseTable, sigma: float) -> np.ndarray:
    """λ_i = σ s_i ε_i + θ_{u_i} − θ_u in float64, one result at a time."""
    offset, sign = offset_sign(r.seed)
    d = thetas[u].size
    return (
        sigma * sign * noise.get(offset, d).astype(np.float64)
        + thetas[r.update].astype(np.float64)
        - thetas[u].astype(np.float64)
    )


def reference_fd(
    method: str,
    results: list[Result],
    thetas: list[np.ndarray],
    u: int,
    noise: NoiseTable,
    sigma: float,
) -> np.ndarray:
    """The paper's estimator, one explicit λ_i at a time."""
    used = [r for r in results if method == "dfd" or r.update == u]
    d = thetas[u].size
    g = np.zeros(d)
    if not used:
        return g
    rewards = np.array([r.reward for r in used])
    if rewards.max() == rewards.min():
        return g
    standardized = (rewards - rewards.mean()) / np.sqrt(np.mean((rewards - rewards.mean()) ** 2))
    current = [r.update == u for r in used]
    r_ref = standardized[current].mean() if 5 * sum(current) >= len(used) else 0.0
    for r, r_std in zip(used, standardized, strict=True):
        lam = explicit_lambda(r, thetas, u, noise, sigma)
        g += (r_std - r_ref) * lam / (lam @ lam)
    return g / len(used)


def reference_ranks(x: np.ndarray) -> np.ndarray:
    """Centered ranks by counting: rank_i = #{x_j < x_i} + (#{x_j = x_i} − 1) / 2."""
    n = x.size
    if n < 2:
        return np.zeros(n)
    ranks = np.array([np.sum(x < v) + (np.sum(x == v) - 1) / 2 for v in x])
    return ranks / (n - 1) - 0.5


def reference_es(
    results: list[Result], u: int, noise: NoiseTable, d: int, sigma: float
) -> np.ndarray:
    used = [r for r in results if r.update == u]
    g = np.zeros(d)
    fitness = reference_ranks(np.array([r.reward for r in used]))
    for r, f in zip(used, fitness, strict=True):
        offset, sign = offset_sign(r.seed)
        g += f * sign * noise.get(offset, d).astype(np.float64)
    return g / (sigma * max(len(used), 1))


def reference(method, results, thetas, u, noise, sigma):
    if method == "es":
        return reference_es(results, u, noise, thetas[u].size, sigma)
    return reference_fd(method, results, thetas, u, noise, sigma)


def cosine(a: np.ndarray, b: np.ndarray) -> float:
    return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))


def run(method, results, thetas, noise, sigma=SIGMA, window=None, **kw):
    u = len(thetas) - 1
    return estimate(
        method,
        results,
        theta_u=thetas[u],
        update=u,
        window=window if window is not None else window_of(thetas),
        noise=noise,
        sigma=sigma,
        **kw,
    )


# None: the whole batch in one chunk; 64: one row per chunk (d = 37); 259: seven rows, so
# chunks cut through the groups of results of one θ and one chunk holds several groups
@pytest.mark.parametrize("chunk_elements", [None, 64, 259])
@pytest.mark.parametrize("method", METHODS)
def test_matches_per_sample_reference(
    method: str, chunk_elements: int | None, noise: NoiseTable, monkeypatch
) -> None:
    d = 37
    if chunk_elements is not None:
        monkeypatch.setattr(estimators, "CHUNK_ELEMENTS", chunk_elements)
    rng = np.random.default_rng(1)
    thetas = theta_history(rng, d, updates=9, step=0.1)
    staleness = list(rng.integers(0, 6, size=60)) + [0, 0]
    results = perturbed_results(rng, noise, thetas, staleness, lambda a: rng.normal())
    # offset 0 with the minus sign: seed −1, the edge of the seed encoding
    results[-1] = Result(2.5, -1, 7, len(thetas) - 1)
    results[-2] = Result(-1.5, 0, 3, len(thetas) - 1)

    est = run(method, results, thetas, noise)

    want = reference(method, results, thetas, len(thetas) - 1, noise, SIGMA)
    assert_matches(est.grad, want)
    assert est.grad.dtype == np.float64 and est.grad.shape == (d,)
    u = len(thetas) - 1
    used = [r for r in results if method == "dfd" or r.update == u]
    assert est.used == len(used)
    assert est.discarded == len(results) - len(used)
    assert est.timesteps_used == sum(r.length for r in used)
    assert est.timesteps_discarded == sum(r.length for r in results) - est.timesteps_used
    stale = np.array([u - r.update for r in used])
    assert est.mean_staleness == pytest.approx(stale.mean())
    assert est.max_staleness == stale.max()
    assert est.delayed == np.count_nonzero(stale)
    assert est.delayed_fraction == pytest.approx(np.count_nonzero(stale) / len(used))


@pytest.mark.parametrize("method", METHODS)
def test_per_result_diagnostics_are_explicit_lambda(method: str, noise: NoiseTable) -> None:
    """weights_n, ‖λ_i‖² and ⟨λ_i, ν_i⟩ agree with λ_i built explicitly, and g = (1/N) Σ w_i λ_i."""
    d = 23
    rng = np.random.default_rng(2)
    thetas = theta_history(rng, d, updates=6, step=0.2)
    staleness = list(rng.integers(0, 5, size=30)) + [0] * 10
    results = perturbed_results(rng, noise, thetas, staleness, lambda a: rng.normal())
    u = len(thetas) - 1
    est = run(method, results, thetas, noise)
    used = [r for r in results if method == "dfd" or r.update == u]
    lams = []
    for r in used:
        offset, sign = offset_sign(r.seed)
        nu = thetas[u].astype(np.float64) - thetas[r.update].astype(np.float64)
        lams.append(SIGMA * sign * noise.get(offset, d).astype(np.float64) - nu)
        lam = lams[-1]
        i = len(lams) - 1
        np.testing.assert_allclose(est.lambda_sq_n[i], lam @ lam, rtol=2e-6)
        scale = np.abs(lam).sum() * np.abs(nu).max()  # |λ·ν| ≤ this: float32 rounds on it
        np.testing.assert_allclose(est.lambda_dot_nu_n[i], lam @ nu, rtol=0, atol=2e-6 * scale)
    assert_matches(est.grad, (est.weights_n @ np.array(lams)) / len(used))


def test_reference_reward_rule_at_the_20_percent_boundary(noise: NoiseTable) -> None:
    """R̃_ref is the mean of the current perturbations at B/N = 3/15 exactly, the batch mean
    (0) just below it (appendix, eq. average_calculation)."""
    d = 12
    rng = np.random.default_rng(3)
    thetas = theta_history(rng, d, updates=4, step=0.1)
    u = len(thetas) - 1
    for n_current, from_current in ((3, True), (2, False)):
        staleness = [0] * n_current + [1, 2, 3] * 4
        results = perturbed_results(rng, noise, thetas, staleness, lambda a: rng.normal())
        est = run("dfd", results, thetas, noise)
        assert est.r_ref_from_current is from_current
        rewards = np.array([r.reward for r in results])
        standardized = (rewards - rewards.mean()) / rewards.std()
        want = standardized[:n_current].mean() if from_current else 0.0
        assert est.r_ref == pytest.approx(want, abs=1e-12)
        want_g = reference_fd("dfd", results, thetas, u, noise, SIGMA)
        assert_matches(est.grad, want_g)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("reward", [0.0, 3.7, -1e6 / 3])
def test_equal_rewards_give_zero_gradient(method: str, reward: float, noise: NoiseTable) -> None:
    rng = np.random.default_rng(4)
    thetas = theta_history(rng, 9, updates=3, step=0.1)
    results = perturbed_results(rng, noise, thetas, [0] * 30 + [1] * 10, lambda a: reward)
    est = run(method, results, thetas, noise)
    assert est.zero_variance
    assert np.all(np.isfinite(est.grad))
    assert not np.any(est.grad)


def quadratic(rng: np.random.Generator, d: int):
    """f(x) = b·x − ½ xᵀHx with H symmetric positive definite; ∇f(x) = b − Hx."""
    q, _ = np.linalg.qr(rng.normal(size=(d, d)))
    h = q @ np.diag(rng.uniform(0.5, 2.0, d)) @ q.T
    b = rng.normal(size=d)
    return (lambda x: b @ x - 0.5 * x @ h @ x), (lambda x: b - h @ x)


@pytest.mark.parametrize("method", METHODS)
def test_current_perturbations_point_along_the_true_gradient(
    method: str, noise: NoiseTable
) -> None:
    """With λ_i = σ s_i ε_i, R_i − R(θ) ≈ σ s_i ε_i·∇f, so each term is (û_i·∇f) û_i up to a
    positive factor, û_i uniform on the sphere: its mean is ∇f/d and its second moment ‖∇f‖²/d,
    so cos(g, ∇f) ≈ (1 + d/N)^(−1/2) = 0.992 at d = 16, N = 1000 (ES's centered ranks are a
    monotone transform with the same symmetry). 0.95 leaves room for the σ² curvature term and
    the sampling spread."""
    d, n = 16, 1000
    rng = np.random.default_rng(5)
    f, grad_f = quadratic(rng, d)
    thetas = theta_history(rng, d, updates=1, step=0.0)
    results = perturbed_results(rng, noise, thetas, [0] * n, f)
    est = run(method, results, thetas, noise)
    assert est.used == n and est.delayed == 0
    assert cosine(est.grad, grad_f(thetas[0].astype(np.float64))) > 0.95


def test_delayed_perturbations_still_point_uphill(noise: NoiseTable) -> None:
    """A batch of only delayed perturbations (staleness 1–4, ‖θ_u − θ_{u−1}‖ = σ‖ε‖/2) still
    gives an ascent direction. Delay tilts E[g] toward the past updates (the paper's Section 4
    bias), so the cosine is below the current-only case: over 40 seeds it ranged 0.84–0.99."""
    d, n = 16, 400
    rng = np.random.default_rng(6)
    f, grad_f = quadratic(rng, d)
    thetas = theta_history(rng, d, updates=11, step=SIGMA * np.sqrt(d) / 2)
    results = perturbed_results(rng, noise, thetas, list(rng.integers(1, 5, size=n)), f)
    est = run("dfd", results, thetas, noise)
    assert est.delayed_fraction == 1.0 and not est.r_ref_from_current
    assert cosine(est.grad, grad_f(thetas[-1].astype(np.float64))) > 0.5
    for method in ("fd", "es"):
        dropped = run(method, results, thetas, noise)
        assert dropped.used == 0 and dropped.discarded == n
        assert not np.any(dropped.grad)


def test_delay_bias_identity(noise: NoiseTable) -> None:
    """Paper Section 4: E⟨α' − θ_u, θ_u − θ_{u−k}⟩ = −‖θ_u − θ_{u−k}‖² for a perturbation α' of
    θ_{u−k}; here α' − θ_u = λ_i and θ_u − θ_{u−k} = ν_i. Each term is σsε·ν − ‖ν‖², so the
    sample mean must sit within a few standard errors (σ‖ν‖/√n) of −‖ν‖²."""
    d = 40
    rng = np.random.default_rng(7)
    thetas = theta_history(rng, d, updates=6, step=0.05)
    u = len(thetas) - 1
    staleness = [k for k in range(6) for _ in range(500)]
    results = perturbed_results(rng, noise, thetas, staleness, lambda a: rng.normal())
    est = run("dfd", results, thetas, noise)
    stale = np.array(staleness)
    for k in range(6):
        dots = est.lambda_dot_nu_n[stale == k]
        nu = thetas[u].astype(np.float64) - thetas[u - k].astype(np.float64)
        if k == 0:
            assert not np.any(dots)
            continue
        se = SIGMA * np.linalg.norm(nu) / np.sqrt(dots.size)
        assert abs(dots.mean() + nu @ nu) < 4 * se
        assert dots.mean() < 0


@pytest.mark.parametrize("method", ["fd", "es"])
def test_fd_and_es_discard_delayed_results_and_count_them(method: str, noise: NoiseTable) -> None:
    d = 10
    rng = np.random.default_rng(8)
    thetas = theta_history(rng, d, updates=5, step=0.1)
    results = perturbed_results(rng, noise, thetas, [0, 2, 0, 1, 0, 0, 4, 0, 3, 0, 0, 1], np.sum)
    current = [r for r in results if r.update == len(thetas) - 1]
    est = run(method, results, thetas, noise)
    assert est.used == len(current) == 7
    assert est.discarded == 5
    assert est.delayed == 0 and est.delayed_fraction == 0.0
    assert est.timesteps_discarded == sum(r.length for r in results if r not in current)
    only_current = run(method, current, thetas, noise)
    np.testing.assert_array_equal(est.grad, only_current.grad)


def test_fd_and_dfd_agree_when_nothing_is_delayed(noise: NoiseTable) -> None:
    rng = np.random.default_rng(9)
    thetas = theta_history(rng, 14, updates=3, step=0.1)
    results = perturbed_results(rng, noise, thetas, [0] * 25, lambda a: rng.normal())
    np.testing.assert_array_equal(
        run("dfd", results, thetas, noise).grad, run("fd", results, thetas, noise).grad
    )


def test_es_is_antithetic(noise: NoiseTable) -> None:
    """A pair ±ε whose returns differ by Δ contributes Δ-ranked fitness on both sides: for one
    pair g = (F₊ − F₋) ε / (2σ) = ε / (2σ) when R₊ > R₋."""
    d = 8
    thetas = [np.zeros(d, dtype=np.float32)]
    results = [Result(2.0, seed_of(100, 1), 5, 0), Result(1.0, seed_of(100, -1), 5, 0)]
    est = run("es", results, thetas, noise)
    np.testing.assert_allclose(est.grad, noise.get(100, d) / (2 * SIGMA), rtol=1e-6)


@given(st.lists(st.integers(-5, 5), min_size=0, max_size=40))
def test_centered_ranks_match_counting_reference(values: list[int]) -> None:
    x = np.array(values, dtype=np.float64)
    ranks = centered_ranks(x)
    np.testing.assert_allclose(ranks, reference_ranks(x), atol=1e-12)
    if x.size >= 2:
        assert ranks.min() >= -0.5 and ranks.max() <= 0.5
        assert abs(ranks.sum()) < 1e-9


def test_centered_ranks_without_ties_span_the_interval() -> None:
    ranks = centered_ranks(np.array([3.0, -1.0, 10.0, 0.5, 2.0]))
    np.testing.assert_allclose(ranks, [0.25, -0.5, 0.5, -0.25, 0.0])


@pytest.mark.parametrize("method", METHODS)
def test_bad_inputs_raise(method: str, noise: NoiseTable) -> None:
    d = 6
    rng = np.random.default_rng(10)
    thetas = theta_history(rng, d, updates=3, step=0.1)
    good = perturbed_results(rng, noise, thetas, [0, 0, 0], np.sum)
    with pytest.raises(ValueError, match="evaluation"):
        run(method, [*good, Result(1.0, None, 5, 2)], thetas, noise)
    with pytest.raises(ValueError, match="after the current"):
        run(method, [*good, Result(1.0, 5, 5, 3)], thetas, noise)
    with pytest.raises(ValueError, match="outside"):
        run(method, [*good, Result(1.0, seed_of(noise.size - d + 1, 1), 5, 2)], thetas, noise)
    with pytest.raises(ValueError, match="empty"):
        run(method, [], thetas, noise)
    with pytest.raises(ValueError, match="sigma"):
        run(method, good, thetas, noise, sigma=0.0)
    with pytest.raises(ValueError, match="float32"):
        estimate(
            method,
            good,
            theta_u=thetas[2].astype(np.float64),
            update=2,
            window=window_of(thetas),
            noise=noise,
            sigma=SIGMA,
        )
    with pytest.raises(ValueError, match="unknown method"):
        run("ppo", good, thetas, noise)


def test_dfd_needs_the_theta_of_every_delayed_result(noise: NoiseTable) -> None:
    rng = np.random.default_rng(11)
    thetas = theta_history(rng, 6, updates=5, step=0.1)
    results = perturbed_results(rng, noise, thetas, [0, 0, 4], np.sum)
    short = ThetaWindow(max_staleness=2)
    for u, theta in enumerate(thetas):
        short.push(u, theta)
    with pytest.raises(ValueError, match="not in the window"):
        run("dfd", results, thetas, noise, window=short)
    # fd never looks the old θ up: the delayed result is discarded
    assert run("fd", results, thetas, noise, window=short).discarded == 1


def reference_cohort(results, thetas, u, noise, sigma) -> np.ndarray:
    """dfd with reference="cohort": each R̃_i minus the mean R̃ of its own θ_{u_i}, explicit λ_i."""
    d = thetas[u].size
    rewards = np.array([r.reward for r in results])
    standardized = (rewards - rewards.mean()) / rewards.std()
    g = np.zeros(d)
    for r, r_std in zip(results, standardized, strict=True):
        same = [s for q, s in zip(results, standardized, strict=True) if q.update == r.update]
        lam = explicit_lambda(r, thetas, u, noise, sigma)
        g += (r_std - np.mean(same)) * lam / (lam @ lam)
    return g / len(results)


def test_cohort_reference_matches_per_sample_reference(noise: NoiseTable) -> None:
    d = 29
    rng = np.random.default_rng(5)
    thetas = theta_history(rng, d, updates=7, step=0.1)
    results = perturbed_results(
        rng, noise, thetas, list(rng.integers(0, 5, size=50)), lambda a: rng.normal()
    )
    u = len(thetas) - 1
    est = estimate(
        "dfd",
        results,
        theta_u=thetas[u],
        update=u,
        window=window_of(thetas),
        noise=noise,
        sigma=SIGMA,
        reference="cohort",
    )
    want = reference_cohort(results, thetas, u, noise, SIGMA)
    assert_matches(est.grad, want)
    assert not est.r_ref_from_current and est.r_ref == 0.0


def test_cohort_reference_ignores_a_reward_offset_per_cohort(noise: NoiseTable) -> None:
    """Results of an older θ that score higher for a reason unrelated to their ε (they were long
    episodes, so they came back late) pull the paper's estimate toward that older θ; with the
    cohort reference, offsets per θ_{u_i} change nothing but the batch's reward scale."""
    d = 23
    rng = np.random.default_rng(9)
    thetas = theta_history(rng, d, updates=4, step=0.5)
    u = len(thetas) - 1
    w = rng.normal(size=d)
    staleness = [0] * 20 + [1] * 20 + [2] * 20
    base = perturbed_results(rng, noise, thetas, staleness, lambda a: float(w @ a))
    offset = {u: 0.0, u - 1: 3.0, u - 2: 6.0}
    shifted = [Result(r.reward + offset[r.update], r.seed, r.length, r.update) for r in base]

    def grad(results, reference):
        return estimate(
            "dfd",
            results,
            theta_u=thetas[u],
            update=u,
            window=window_of(thetas),
            noise=noise,
            sigma=SIGMA,
            reference=reference,
        )

    plain, moved = grad(base, "cohort"), grad(shifted, "cohort")
    scale = moved.reward_std / plain.reward_std  # standardization divides by the batch's std
    assert_matches(moved.grad * scale, plain.grad)
    # the paper's reference gives the offsets a pull along θ_{u−k} − θ_u
    p_plain, p_moved = grad(base, "paper"), grad(shifted, "paper")
    back = (thetas[u - 2] - thetas[u]).astype(np.float64)
    assert cosine(p_moved.grad, back) > cosine(p_plain.grad, back) + 0.2
    with pytest.raises(ValueError, match="reference"):
        grad(base, "nope")


def test_adaptive_reference_is_running_only_with_many_delayed_results_of_mixed_lengths(
    noise: NoiseTable,
) -> None:
    """adaptive: the running reference (and, under the auto direction, σε_i alone) for a batch
    mostly of delayed results of mixed lengths; the paper's reference and λ_i otherwise."""
    d = 19
    rng = np.random.default_rng(13)
    thetas = theta_history(rng, d, updates=3, step=0.2)
    u = len(thetas) - 1

    def grad(staleness, reference, length=None):
        results = perturbed_results(
            np.random.default_rng(3), noise, thetas, staleness, lambda a: float(a.sum())
        )
        if length is not None:
            results = [Result(r.reward, r.seed, length, r.update) for r in results]
        return estimate(
            "dfd",
            results,
            theta_u=thetas[u],
            update=u,
            window=window_of(thetas),
            noise=noise,
            sigma=SIGMA,
            reference=reference,
        )

    mostly_delayed = [0] * 8 + [1] * 16 + [2] * 16  # 80 % delayed
    few_delayed = [0] * 30 + [1] * 10  # 25 % delayed
    for staleness, length, want, direction in (
        (mostly_delayed, None, "running", "epsilon"),
        (few_delayed, None, "paper", "lambda"),
        (mostly_delayed, 1000, "paper", "lambda"),  # one episode length: no selection by length
    ):
        got = grad(staleness, "adaptive", length)
        assert got.reference == want and got.direction == direction
        np.testing.assert_array_equal(got.grad, grad(staleness, want, length).grad)


class OffsetNoise:
    """The table seen only through `get` (one slice per result): the per-result path."""

    def __init__(self, table: NoiseTable) -> None:
        self.size, self._table = table.size, table

    def get(self, offset: int, dim: int) -> np.ndarray:
        return self._table.get(offset, dim)


@pytest.mark.parametrize("chunk_elements", [None, 100])
@pytest.mark.parametrize("method", METHODS)
def test_columns_and_gathered_noise_are_bit_identical(
    method: str, chunk_elements: int | None, noise: NoiseTable, monkeypatch
) -> None:
    """A batch as columns with ε gathered from the table in one call gives exactly the estimate
    of the same batch as Result objects with ε read offset by offset."""
    if chunk_elements is not None:
        monkeypatch.setattr(estimators, "CHUNK_ELEMENTS", chunk_elements)
    rng = np.random.default_rng(4)
    thetas = theta_history(rng, 41, updates=7, step=0.1)
    results = perturbed_results(rng, noise, thetas, list(rng.integers(0, 5, 50)), np.sum)
    results[-1] = Result(2.5, -1, 7, len(thetas) - 1)
    fast = run(method, ResultColumns.from_results(results), thetas, noise)
    ref = run(method, results, thetas, OffsetNoise(noise))
    for name in ("grad", "weights_n", "lambda_sq_n", "lambda_dot_nu_n"):
        assert getattr(fast, name).tobytes() == getattr(ref, name).tobytes(), name
    for name in ("used", "discarded", "delayed", "mean_staleness", "r_ref", "timesteps_used"):
        assert getattr(fast, name) == getattr(ref, name), name
    bad = [*results[:3], Result(1.0, None, 5, 2)], [*results[:3], Result(1.0, 5, 5, 9)]
    for batch in (*bad, [*results[:3], Result(1.0, seed_of(noise.size - 40, 1), 5, 2)]):
        with pytest.raises(ValueError) as want:
            run(method, batch, thetas, noise)
        with pytest.raises(ValueError) as got:
            run(method, ResultColumns.from_results(batch), thetas, noise)
        assert str(got.value) == str(want.value)


@pytest.mark.parametrize("method", METHODS)
def test_reward_shift_is_the_estimate_of_rewards_minus_shift_per_step(
    method: str, noise: NoiseTable
) -> None:
    """--reward-shift s estimates from R − s × length: the same as handing it those rewards."""
    d = 19
    rng = np.random.default_rng(21)
    thetas = theta_history(rng, d, updates=3, step=0.3)
    w = rng.normal(size=d)
    base = perturbed_results(rng, noise, thetas, [0] * 30 + [1] * 10, lambda a: float(w @ a))
    rewritten = [Result(r.reward - 1.5 * r.length, r.seed, r.length, r.update) for r in base]

    def est(results, shift):
        return run(method, results, thetas, noise, reward_shift=shift)

    shifted, by_hand = est(base, 1.5), est(rewritten, 0.0)
    np.testing.assert_allclose(shifted.grad, by_hand.grad, rtol=1e-12, atol=1e-15)
    assert shifted.reward_mean == pytest.approx(by_hand.reward_mean)
    columns = ResultColumns.from_results(base)
    np.testing.assert_allclose(est(columns, 1.5).grad, by_hand.grad, rtol=1e-12, atol=1e-15)
    # lengths differ per result, so the shift changes the estimate (it is not a constant offset)
    assert not np.allclose(shifted.grad, est(base, 0.0).grad)
    with pytest.raises(ValueError, match="reward_shift"):
        est(base, float("nan"))


@pytest.mark.parametrize("reference_name", ["paper", "cohort", "running"])
def test_epsilon_direction_leaves_nu_out(reference_name: str, noise: NoiseTable) -> None:
    """direction="epsilon": each result points along σ s ε_i / ‖σε_i‖², whatever θ it came from;
    the reward centring (reference) is the same as with λ."""
    rng = np.random.default_rng(5)
    d = 37
    thetas = theta_history(rng, d, 6, step=0.5)
    results = perturbed_results(
        rng, noise, thetas, [0, 0, 1, 2, 1, 0, 3, 2, 0, 1], lambda a: float(a.sum())
    )
    got = run("dfd", results, thetas, noise, reference=reference_name, direction="epsilon")
    lam = run("dfd", results, thetas, noise, reference=reference_name, direction="lambda")
    auto = run("dfd", results, thetas, noise, reference=reference_name)
    # auto: epsilon under the running reference (one baseline for every θ), λ under the others
    np.testing.assert_array_equal(auto.grad, (got if reference_name == "running" else lam).grad)
    rewards = np.array([r.reward for r in results])
    z = (rewards - rewards.mean()) / rewards.std()
    ups = np.array([r.update for r in results])
    if reference_name == "cohort":
        z = z - np.array([z[ups == v].mean() for v in ups])
    elif reference_name == "running":  # no history: the batch's own mean
        pass
    else:
        cur = ups == len(thetas) - 1
        z = z - z[cur].mean()
    want = np.zeros(d)
    for r, c in zip(results, z, strict=True):
        offset, sign = offset_sign(r.seed)
        e = SIGMA * sign * noise.get(offset, d).astype(np.float64)
        want += c * e / (e @ e)
    assert_matches(got.grad, want / len(results))
    assert got.r_ref == lam.r_ref and got.delayed == lam.delayed
    assert cosine(got.grad, lam.grad) < 0.999  # ν mattered here, so the two differ


def test_epsilon_and_lambda_agree_when_every_result_is_current(noise: NoiseTable) -> None:
    rng = np.random.default_rng(6)
    thetas = theta_history(rng, 29, 3, step=0.5)
    results = perturbed_results(rng, noise, thetas, [0] * 8, lambda a: float(a[:5].sum()))
    a = run("dfd", results, thetas, noise, direction="epsilon")
    b = run("dfd", results, thetas, noise)
    np.testing.assert_array_equal(a.grad, b.grad)


def test_unknown_direction_is_an_error(noise: NoiseTable) -> None:
    rng = np.random.default_rng(7)
    thetas = theta_history(rng, 8, 2, step=0.1)
    results = perturbed_results(rng, noise, thetas, [0, 1], lambda a: float(a[0]))
    with pytest.raises(ValueError, match="direction"):
        run("dfd", results, thetas, noise, direction="nu")


def test_delayed_direction_option_is_checked() -> None:
    from dfd.learner.options import LearnerOptions, OptionError

    assert LearnerOptions(env="Hopper-v5", delayed_direction="epsilon").validate()
    assert LearnerOptions(env="Hopper-v5").delayed_direction == "auto"
    with pytest.raises(
        OptionError, match="--delayed-direction must be one of lambda, epsilon, auto"
    ):
        LearnerOptions(env="Hopper-v5", delayed_direction="nu").validate()


def test_cohort_scale_within_is_the_cohort_estimate_at_unit_rms(noise: NoiseTable) -> None:
    """cohort_scale="within": the cohort reference's centred rewards are divided by their root
    mean square over the batch, so with a large between-θ spread (which centring removes) the
    step keeps the paper reference's scale; cohort_scale="batch" is the explicit reference."""
    rng = np.random.default_rng(11)
    d = 31
    thetas = theta_history(rng, d, 5, step=0.3)
    u = len(thetas) - 1
    w = rng.normal(size=d)
    staleness = [0] * 6 + [1] * 7 + [2] * 5 + [3] * 1  # a cohort of one: centred to 0
    base = perturbed_results(rng, noise, thetas, staleness, lambda a: float(w @ a))
    offset = {u: 0.0, u - 1: 40.0, u - 2: 80.0, u - 3: 120.0}  # between-θ spread dominates
    results = [Result(r.reward + offset[r.update], r.seed, r.length, r.update) for r in base]
    batch = run("dfd", results, thetas, noise, reference="cohort")
    within = run("dfd", results, thetas, noise, reference="cohort", cohort_scale="within")
    assert_matches(batch.grad, reference_cohort(results, thetas, u, noise, SIGMA))
    # the explicit centred values and their RMS
    rewards = np.array([r.reward for r in results])
    z = (rewards - rewards.mean()) / rewards.std()
    ups = np.array([r.update for r in results])
    c = z - np.array([z[ups == v].mean() for v in ups])
    rms = float(np.sqrt(np.mean(c**2)))
    assert rms < 0.2  # most of the batch's variance was between θs
    assert batch.centered_rms == pytest.approx(rms, rel=1e-12)
    assert within.centered_rms == batch.centered_rms  # reported before the rescaling
    assert_matches(within.grad, batch.grad / rms)
    np.testing.assert_allclose(within.weights_n, batch.weights_n / rms, rtol=1e-12)
    assert within.weights_n[staleness.index(3)] == 0.0
    # the unshifted batch's within-θ spread is most of its spread: both scales close to the paper's
    plain = run("dfd", base, thetas, noise, reference="cohort", cohort_scale="within")
    assert 0.5 < run("dfd", base, thetas, noise, reference="cohort").centered_rms <= 1.0
    assert plain.grad_norm == pytest.approx(within.grad_norm, rel=0.5)


def test_cohort_scale_leaves_the_paper_reference_and_equal_rewards_alone(
    noise: NoiseTable,
) -> None:
    rng = np.random.default_rng(12)
    thetas = theta_history(rng, 19, 4, step=0.3)
    results = perturbed_results(rng, noise, thetas, [0, 0, 1, 2, 1, 0, 2, 1], lambda a: a[0])
    a = run("dfd", results, thetas, noise, reference="paper", cohort_scale="within")
    b = run("dfd", results, thetas, noise, reference="paper")
    np.testing.assert_array_equal(a.grad, b.grad)
    # adaptive never resolves to the cohort reference, so the scale leaves it alone too
    adaptive = run("dfd", results, thetas, noise, reference="adaptive", cohort_scale="within")
    running = run("dfd", results, thetas, noise, reference="running")
    assert adaptive.reference == "running"
    np.testing.assert_array_equal(adaptive.grad, running.grad)
    flat = [Result(5.0, r.seed, r.length, r.update) for r in results]
    est = run("dfd", flat, thetas, noise, reference="cohort", cohort_scale="within")
    assert est.centered_rms == 0.0 and not est.grad.any()
    with pytest.raises(ValueError, match="cohort scale"):
        run("dfd", results, thetas, noise, reference="cohort", cohort_scale="pooled")


def test_cohort_scale_option_is_checked() -> None:
    from dfd.learner.options import LearnerOptions, OptionError

    assert LearnerOptions(env="Hopper-v5", cohort_scale="within").validate()
    with pytest.raises(OptionError, match="--cohort-scale must be one of batch, within"):
        LearnerOptions(env="Hopper-v5", cohort_scale="rms").validate()


def reference_running(
    results: list[Result], thetas, u: int, noise: NoiseTable, sigma: float, history
) -> np.ndarray:
    """The running reference by hand: every result against one baseline, the mean reward of
    this batch and the history's results, on the batch's standardized scale."""
    d = thetas[u].size
    rewards = np.array([r.reward for r in results])
    mean, std = rewards.mean(), rewards.std()
    baseline = (history[0] + rewards.sum()) / (history[1] + rewards.size)
    g = np.zeros(d)
    for r, reward in zip(results, rewards, strict=True):
        lam = explicit_lambda(r, thetas, u, noise, sigma)
        g += ((reward - mean) / std - (baseline - mean) / std) * lam / (lam @ lam)
    return g / len(results)


def test_running_reference_matches_per_sample_reference(noise: NoiseTable) -> None:
    d = 29
    rng = np.random.default_rng(11)
    thetas = theta_history(rng, d, updates=6, step=0.1)
    results = perturbed_results(
        rng, noise, thetas, list(rng.integers(0, 4, size=40)), lambda a: rng.normal() + 3.0
    )
    u = len(thetas) - 1
    for history in ((0.0, 0), (123.0, 120), (-40.0, 80)):
        est = run(
            "dfd", results, thetas, noise, reference="running", history=history, direction="lambda"
        )
        assert_matches(est.grad, reference_running(results, thetas, u, noise, SIGMA, history))
        rewards = np.array([r.reward for r in results])
        baseline = (history[0] + rewards.sum()) / (history[1] + rewards.size)
        assert est.r_ref == pytest.approx((baseline - rewards.mean()) / rewards.std())
        assert not est.r_ref_from_current
    # no history: the baseline is the batch's own mean, i.e. the paper's all-delayed case
    est = run("dfd", results, thetas, noise, reference="running")
    assert est.r_ref == pytest.approx(0.0, abs=1e-12)


def test_running_scale_divides_by_the_spread_of_the_window(noise: NoiseTable) -> None:
    """--running-scale running: R_i − b over the standard deviation of the history's results
    with this batch's (from their sums of squares), not over the batch's own; the weights are
    the batch-scaled ones times running_scale_factor, and the direction is unchanged."""
    d = 23
    rng = np.random.default_rng(5)
    thetas = theta_history(rng, d, updates=5, step=0.05)
    results = perturbed_results(
        rng, noise, thetas, list(rng.integers(0, 3, size=30)), lambda a: 2.0 * rng.normal() + 7.0
    )
    rewards = np.array([r.reward for r in results])
    # 90 earlier results of mean 5 and standard deviation 6: a wider spread than the batch's
    hist_n, hist_mean, hist_std = 90, 5.0, 6.0
    history = (hist_mean * hist_n, hist_n, hist_n * (hist_std**2 + hist_mean**2))
    kw = {"reference": "running", "direction": "epsilon", "history": history}
    batch = run("dfd", results, thetas, noise, **kw)
    window = run("dfd", results, thetas, noise, running_scale="running", **kw)
    sq = history[2] + float(np.square(rewards).sum())
    baseline = (history[0] + rewards.sum()) / (hist_n + rewards.size)
    spread = np.sqrt(sq / (hist_n + rewards.size) - baseline**2)
    assert window.running_scale_factor == pytest.approx(rewards.std() / spread, rel=1e-12)
    assert batch.running_scale_factor == 1.0
    assert window.running_scale_factor < 1.0  # the window is wider: smaller weights
    np.testing.assert_allclose(window.weights_n, batch.weights_n * window.running_scale_factor)
    # the step accumulates in float32: equal to ~1e-6 of its largest component
    scaled = batch.grad * window.running_scale_factor
    np.testing.assert_allclose(window.grad, scaled, rtol=0, atol=1e-5 * np.abs(scaled).max())
    # each weight is (R_i − b) / spread over ‖σε_i‖²
    lam_sq = window.lambda_sq_n
    np.testing.assert_allclose(window.weights_n * lam_sq, (rewards - baseline) / spread)
    # without a history the window is this batch alone: the batch's scale
    alone = run("dfd", results, thetas, noise, reference="running", running_scale="running")
    assert alone.running_scale_factor == pytest.approx(1.0, rel=1e-12)
    # other references ignore it; a history without sums of squares is an error, as is a name
    paper = run("dfd", results, thetas, noise, reference="paper", running_scale="running")
    assert paper.running_scale_factor == 1.0
    with pytest.raises(ValueError, match="sum of squares"):
        run("dfd", results, thetas, noise, reference="running", running_scale="running",
            history=history[:2])  # fmt: skip
    with pytest.raises(ValueError, match="sum of squares"):
        run("dfd", results, thetas, noise, reference="running", history=(1.0, 2, -1.0))
    with pytest.raises(ValueError, match="running scale"):
        run("dfd", results, thetas, noise, reference="running", running_scale="pooled")


def test_running_scale_option_is_checked() -> None:
    from dfd.learner.options import LearnerOptions, OptionError

    assert LearnerOptions(env="Hopper-v5", running_scale="running").validate()
    with pytest.raises(OptionError, match="--running-scale must be one of batch, running"):
        LearnerOptions(env="Hopper-v5", running_scale="window").validate()


def test_running_reference_is_one_baseline_for_every_cohort(noise: NoiseTable) -> None:
    """The baseline comes from the history with this batch, not from this batch's mix of θs: a
    history far below the batch makes every weight positive, one far above every weight
    negative (the cohort reference would centre each θ on itself); a non-finite history is an
    error."""
    d = 17
    rng = np.random.default_rng(3)
    thetas = theta_history(rng, d, updates=4, step=0.05)
    stale = [0] * 10 + [2] * 30
    results = perturbed_results(rng, noise, thetas, stale, lambda a: 0.0)
    results = [
        Result(r.reward + (500.0 if r.update < 3 else 100.0) + rng.normal(), r.seed, r.length,
               r.update)
        for r in results
    ]  # fmt: skip
    low = run("dfd", results, thetas, noise, reference="running", history=(-1000.0 * 120, 120))
    high = run("dfd", results, thetas, noise, reference="running", history=(1000.0 * 120, 120))
    # a baseline far below the batch makes every weight positive, far above every weight negative
    assert np.all(low.weights_n > 0) and np.all(high.weights_n < 0)
    with pytest.raises(ValueError, match="history"):
        run("dfd", results, thetas, noise, reference="running", history=(float("nan"), 3))


@pytest.mark.parametrize(
    ("method", "kw"),
    [
        ("dfd", {}),
        ("dfd", {"reference": "cohort"}),
        ("dfd", {"direction": "epsilon"}),
        ("fd", {}),
        ("es", {}),
    ],
)
def test_the_linear_form_is_the_gradient(noise: NoiseTable, method: str, kw: dict) -> None:
    """Every estimate is (Σ_i c_i ε_i − Σ_k b_k ν_k) / divisor, the form a replay carries:
    recomputed from `linear_form` in float64 it is `grad` to float32 rounding of the passes."""
    d = 24
    rng = np.random.default_rng(11)
    window = ThetaWindow(8)
    thetas = {}
    for u in range(4):
        thetas[u] = rng.normal(size=d).astype(np.float32)
        window.push(u, thetas[u])
    results = []
    for _ in range(30):
        u_i = int(rng.integers(0, 4)) if method == "dfd" else 3
        off = noise.sample_offset(rng, d)
        seed = off if rng.random() < 0.5 else ~off
        results.append(Result(float(rng.normal()), seed, 10 + int(rng.integers(0, 5)), u_i))
    est = estimate(
        method, results, theta_u=thetas[3], update=3, window=window, noise=noise, sigma=0.05, **kw
    )
    offsets, coefs, groups, group_coefs, divisor = est.linear_form(0.05)
    assert offsets.shape == coefs.shape == (est.used,)
    assert list(groups) == sorted(set(groups)) and all(u < 3 for u in groups)
    if method != "dfd" or kw.get("direction") == "epsilon":
        assert groups.size == 0
    else:
        assert groups.size > 0
    g = np.zeros(d)
    for o, c in zip(offsets.tolist(), coefs.tolist(), strict=True):
        g += c * noise.get(o, d).astype(np.float64)
    for u_k, b in zip(groups.tolist(), group_coefs.tolist(), strict=True):
        g -= b * (thetas[3].astype(np.float64) - thetas[u_k].astype(np.float64))
    g /= divisor
    assert np.allclose(g, est.grad, rtol=1e-5, atol=1e-6 * np.abs(est.grad).max())
