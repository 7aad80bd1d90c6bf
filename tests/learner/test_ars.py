"""ARS (--method ars): the estimator against a per-direction loop, pair matching, the batcher's
pairs, the options and one learner update."""

from __future__ import annotations

import numpy as np
import pytest

from dfd.learner.batcher import Batcher, ThetaWindow, Verdict
from dfd.learner.cli import build_options
from dfd.learner.estimators import antithetic_pairs, ars_gradient, ars_select, estimate
from dfd.learner.options import LearnerOptions, OptionError
from dfd.learner.service import Learner
from dfd.protocol.noise import NoiseTable
from dfd.protocol.records import Result, ResultColumns

SIGMA = 0.025


@pytest.fixture(scope="module")
def noise() -> NoiseTable:
    return NoiseTable.in_memory(5, 2**16)


def seed_of(offset: int, sign: int) -> int:
    # Written out here rather than imported: the reference must not share the code under test.
    return offset if sign > 0 else -offset - 1


def reference_step(r_plus: list[float], r_minus: list[float], eps: list[np.ndarray], b: int):
    """ARS's update direction, one direction at a time: rank by max(r+, r−) (ties: the earlier
    direction), keep b, divide by b and the std of the 2b rewards kept."""
    ranked = sorted(range(len(r_plus)), key=lambda k: (-max(r_plus[k], r_minus[k]), k))
    kept = sorted(ranked[:b])
    rewards = [r_plus[k] for k in kept] + [r_minus[k] for k in kept]
    mean = sum(rewards) / len(rewards)
    sigma_r = (sum((r - mean) ** 2 for r in rewards) / len(rewards)) ** 0.5
    g = np.zeros(eps[0].shape[0])
    if sigma_r == 0:
        return g, kept, sigma_r
    for k in kept:
        g += (r_plus[k] - r_minus[k]) * eps[k].astype(np.float64)
    return g / (len(kept) * sigma_r), kept, sigma_r


def pair_results(rng, noise, d, n, update, rewards=None):
    """n antithetic pairs of `update`: the + half of each, then the − halves, as workers send
    them (each slot runs + then −); returns the results and each direction's (offset, r+, r−)."""
    directions = []
    for k in range(n):
        offset = noise.sample_offset(rng, d)
        rp, rm = rewards[k] if rewards is not None else rng.normal(100, 30, 2)
        directions.append((offset, float(rp), float(rm)))
    plus = [Result(rp, seed_of(o, 1), 50, update) for o, rp, _ in directions]
    minus = [Result(rm, seed_of(o, -1), 60, update) for o, _, rm in directions]
    return plus + minus, directions


def run(results, noise, d, update=3, top_b=4, theta=None):
    theta = np.zeros(d, np.float32) if theta is None else theta
    window = ThetaWindow(10)
    window.push(update, theta)
    return estimate(
        "ars",
        results,
        theta_u=theta,
        update=update,
        window=window,
        noise=noise,
        sigma=SIGMA,
        top_b=top_b,
    )


# -- the pure functions ---------------------------------------------------------------------


@pytest.mark.parametrize(("n", "b"), [(8, 4), (8, 8), (8, 1), (3, 5), (30, 7)])
def test_step_matches_the_per_direction_loop(n: int, b: int, noise: NoiseTable) -> None:
    rng = np.random.default_rng(n * 31 + b)
    d = 13
    r_plus, r_minus = rng.normal(0, 50, n), rng.normal(0, 50, n)
    eps = [noise.get(noise.sample_offset(rng, d), d) for _ in range(n)]
    want, kept, sigma_r = reference_step(list(r_plus), list(r_minus), eps, b)
    top = ars_select(r_plus, r_minus, b)
    assert top.tolist() == kept and top.size == min(n, b)
    grad, got_sigma_r = ars_gradient(r_plus[top], r_minus[top], np.stack(eps)[top])
    assert got_sigma_r == pytest.approx(sigma_r, rel=1e-12)
    np.testing.assert_allclose(grad, want, rtol=1e-10, atol=1e-12)


def test_ties_keep_exactly_b_directions_the_earlier_first() -> None:
    # max(r+, r−) per direction: 5, 7, 7, 7, 1, 7 → the best four are 1, 2, 3, 5 (all 7), and
    # with b = 2 the two earliest of the tied ones
    r_plus = np.array([5.0, 7.0, 0.0, 7.0, 1.0, 3.0])
    r_minus = np.array([4.0, 2.0, 7.0, 7.0, -1.0, 7.0])
    assert ars_select(r_plus, r_minus, 4).tolist() == [1, 2, 3, 5]
    assert ars_select(r_plus, r_minus, 2).tolist() == [1, 2]
    assert ars_select(r_plus, r_minus, 5).tolist() == [0, 1, 2, 3, 5]
    everything_tied = np.full(6, 2.5)
    assert ars_select(everything_tied, everything_tied, 3).tolist() == [0, 1, 2]
    with pytest.raises(ValueError, match="top_b"):
        ars_select(r_plus, r_minus, 0)


@pytest.mark.parametrize("reward", [0.0, 917.25, -1e6 / 3])
def test_equal_rewards_give_a_zero_step(reward: float, noise: NoiseTable) -> None:
    """σ_R = 0: ARS's formula would divide by zero; the step is zero and says so."""
    rng = np.random.default_rng(2)
    d = 9
    eps = np.stack([noise.get(noise.sample_offset(rng, d), d) for _ in range(4)])
    grad, sigma_r = ars_gradient(np.full(4, reward), np.full(4, reward), eps)
    assert sigma_r == 0.0 and not grad.any()
    # through the estimator: the 2b kept rewards equal, the others not
    rewards = [(reward, reward)] * 4 + [(reward - 5.0, reward - 9.0)] * 4
    results, _ = pair_results(rng, noise, d, 8, 3, rewards)
    est = run(results, noise, d)
    assert est.zero_variance and not est.grad.any() and est.reward_std == 0.0
    assert est.used == 8 and est.directions == 8 and not est.weights_n.any()


def test_antithetic_pairs_match_offsets_in_completion_order() -> None:
    seeds = np.array(
        [
            seed_of(10, 1),  # 0: pairs with 3
            seed_of(20, 1),  # 1: pairs with 2
            seed_of(20, -1),  # 2
            seed_of(10, -1),  # 3
            seed_of(30, -1),  # 4: pairs with 6
            seed_of(20, 1),  # 5: a repeat of 1, no partner left
            seed_of(30, 1),  # 6
            seed_of(40, 1),  # 7: lone half
        ]
    )
    plus_k, minus_k = antithetic_pairs(seeds)
    assert plus_k.tolist() == [1, 0, 6] and minus_k.tolist() == [2, 3, 4]
    empty = antithetic_pairs(np.array([seed_of(1, 1), seed_of(2, -1)]))
    assert empty[0].size == empty[1].size == 0


# -- the estimator --------------------------------------------------------------------------


def test_estimate_matches_the_loop_and_drops_stale_and_lone_results(noise: NoiseTable) -> None:
    rng = np.random.default_rng(7)
    d, update = 11, 3
    results, directions = pair_results(rng, noise, d, 8, update)
    stale = [Result(1e6, seed_of(noise.sample_offset(rng, d), 1), 40, update - 1)]
    stale.append(Result(-1e6, seed_of(directions[0][0], 1), 40, update - 2))  # other θ, same ε
    lone = [Result(1e6, seed_of(noise.sample_offset(rng, d), -1), 30, update)]
    batch = stale[:1] + results[:5] + lone + results[5:] + stale[1:]
    theta = rng.normal(size=d).astype(np.float32)  # the step does not depend on θ_u
    est = run(batch, noise, d, update, top_b=4, theta=theta)
    eps = [noise.get(o, d) for o, _, _ in directions]
    want, kept, sigma_r = reference_step(
        [rp for _, rp, _ in directions], [rm for _, _, rm in directions], eps, 4
    )
    np.testing.assert_allclose(est.grad, want, rtol=1e-10, atol=1e-12)
    assert est.method == "ars" and est.directions == 8 and est.unpaired == 1
    assert est.used == 8 and est.discarded == 3
    assert est.reward_std == pytest.approx(sigma_r, rel=1e-12)
    assert est.timesteps_used == 8 * (50 + 60) and est.timesteps_discarded == 40 + 40 + 30
    # grad = (1/used) Σ w_i λ_i over the used results, λ_i = σ s_i ε_i
    kept_offsets = {directions[k][0] for k in kept}
    used = [
        r
        for r in batch
        if r.update == update and (r.seed if r.seed >= 0 else -r.seed - 1) in kept_offsets
    ]
    assert len(used) == est.used == est.weights_n.size
    lam = np.stack(
        [
            SIGMA
            * (1 if r.seed >= 0 else -1)
            * noise.get(r.seed if r.seed >= 0 else -r.seed - 1, d).astype(np.float64)
            for r in used
        ]
    )
    np.testing.assert_allclose(est.weights_n @ lam / est.used, want, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(est.lambda_sq_n, np.einsum("ij,ij->i", lam, lam), rtol=1e-6)
    # columns give the same estimate
    cols = run(ResultColumns.from_results(batch), noise, d, update, top_b=4, theta=theta)
    assert cols.grad.tobytes() == est.grad.tobytes()


def test_estimate_with_no_complete_pair_is_zero(noise: NoiseTable) -> None:
    est = run([Result(5.0, seed_of(17, 1), 10, 3), Result(4.0, seed_of(18, -1), 10, 3)], noise, 6)
    assert est.used == 0 and est.directions == 0 and est.unpaired == 2 and est.zero_variance
    assert not est.grad.any()


def test_estimate_needs_top_b(noise: NoiseTable) -> None:
    results, _ = pair_results(np.random.default_rng(1), noise, 6, 4, 3)
    for bad in (None, 0, True, 2.0):
        with pytest.raises(ValueError, match="top_b"):
            run(results, noise, 6, top_b=bad)


# -- the batcher ----------------------------------------------------------------------------


def test_batcher_takes_complete_pairs_and_discards_lone_halves_when_theta_moves() -> None:
    b = Batcher(batch_size=4, max_staleness=5, method="ars")
    arrivals = [
        Result(1.0, seed_of(1, 1), 10, 0),
        Result(2.0, seed_of(2, 1), 10, 0),
        Result(3.0, seed_of(3, 1), 10, 0),
        Result(4.0, seed_of(2, -1), 10, 0),  # completes direction 2
    ]
    for r in arrivals:
        assert b.add(r, 0) is Verdict.ACCEPTED
    assert not b.ready(0)  # one pair of the two an update needs
    assert b.add(Result(5.0, seed_of(1, -1), 10, 0), 0) is Verdict.ACCEPTED
    assert b.ready(0)
    batch = list(b.take(0))
    assert batch == [arrivals[0], arrivals[1], arrivals[3], Result(5.0, seed_of(1, -1), 10, 0)]
    assert b.pending_results() == [arrivals[2]]  # still waiting for its − half
    assert b.add(Result(6.0, seed_of(4, -1), 10, 0), 1) is Verdict.DISCARDED  # θ moved on
    assert b.pending_results() == [] and b.counts[Verdict.DISCARDED] == 2
    assert b.counts[Verdict.ACCEPTED] == b.taken == 4
    with pytest.raises(RuntimeError, match="pairs"):
        b.take(1)


@pytest.mark.parametrize("batch_size", [0, 1, 5])
def test_batcher_needs_pairs(batch_size: int) -> None:
    with pytest.raises(ValueError):
        Batcher(batch_size=batch_size, method="ars")
    b = Batcher(batch_size=4, method="ars")
    with pytest.raises(ValueError, match="even"):
        b.resize(5)


# -- options --------------------------------------------------------------------------------


def test_ars_defaults_are_the_papers_hopper_settings() -> None:
    o = build_options({"method": "ars", "env": "Hopper-v5"}).validate()
    assert o.sigma == 0.025 and o.lr == 0.01 and o.ars_top_b == 4
    assert o.initial_batch_size == 16 and not o.batch_follows_fleet
    assert (o.resolved_policy, o.resolved_optimizer, o.resolved_reward_shift) == (
        "linear",
        "sgd",
        1.0,
    )
    # given values win
    given = build_options(
        {
            "method": "ars",
            "sigma": 0.05,
            "policy": "mlp",
            "optimizer": "adam",
            "batch_size": "40",
            "reward_shift": "0",
            "ars_top_b": 20,
        }
    ).validate()
    assert (given.sigma, given.resolved_policy, given.resolved_optimizer) == (0.05, "mlp", "adam")
    assert (given.initial_batch_size, given.resolved_reward_shift, given.ars_top_b) == (40, 0.0, 20)
    # the other methods keep theirs
    dfd = build_options({}).validate()
    assert (dfd.sigma, dfd.resolved_optimizer, dfd.batch_follows_fleet) == (0.02, "adam", True)


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        (
            {"ars_top_b": 9},
            "--ars-top-b must be between 1 and the directions per update "
            "(--batch-size / 2 = 8), got 9",
        ),
        ({"ars_top_b": 0}, "--ars-top-b"),
        ({"batch_size": 6, "ars_top_b": 4}, "(--batch-size / 2 = 3), got 4"),
        ({"batch_size": 15}, "--batch-size must be even for ars"),
        ({"optimizer": "rmsprop"}, "--optimizer"),
    ],
)
def test_bad_ars_options_name_the_option(kw: dict, message: str) -> None:
    with pytest.raises(OptionError) as err:
        LearnerOptions(method="ars", **kw).validate()
    assert message in str(err.value) and "\n" not in str(err.value)


def test_top_b_is_not_checked_for_other_methods() -> None:
    LearnerOptions(method="dfd", batch_size=4, ars_top_b=9).validate()


# -- one learner update ---------------------------------------------------------------------


def test_learner_update_is_the_sgd_step_of_the_estimate() -> None:
    opts = LearnerOptions(
        env="InvertedPendulum-v5", run_id="ars", method="ars", noise_size=2**20, sigma=SIGMA
    ).validate()
    learner = Learner.create(opts, 4, 1, 1000)
    assert learner.spec.kind == "linear" and learner.batcher.batch_size == 16
    assert learner.run_config.antithetic and learner.run_config.method == "ars"
    rng = np.random.default_rng(4)
    d = learner.spec.num_params
    for u in range(3):
        results, _ = pair_results(rng, learner.noise, d, 8, u)
        theta = learner.theta.copy()
        lone = Result(1e4, seed_of(learner.noise.sample_offset(rng, d), 1), 7, u)
        learner.ingest_result(lone)
        for r in results[:-1]:
            learner.ingest_result(r)
        assert not learner.ready()
        learner.ingest_result(results[-1])
        assert learner.ready()
        learner.step()
        window = ThetaWindow(5)
        window.push(u, theta)
        est = estimate(
            "ars",
            results,
            theta_u=theta,
            update=u,
            window=window,
            noise=learner.noise,
            sigma=SIGMA,
            reward_shift=learner.reward_shift,
            top_b=4,
        )
        assert not est.zero_variance
        want = (theta.astype(np.float64) + opts.lr * est.grad).astype(np.float32)
        assert learner.theta.tobytes() == want.tobytes()
    # each update's lone + half was discarded when θ moved on; the last one still waits
    assert learner.batcher.counts[Verdict.DISCARDED] == 2
    assert len(learner.batcher.pending_results()) == 1
