"""The rollout engine against the plain reference path.

References, written out here: ``dfd.protocol.policy.forward`` / ``actions`` row by row, and the
plain gymnasium loop with ``normalize`` + ``Policy.act`` on α = θ + sign·σ·ε rebuilt from each
Result's seed. Returns and lengths must be equal exactly.
"""

from __future__ import annotations

import dataclasses
import math

import gymnasium as gym
import numpy as np
import pytest

from dfd.protocol.codec import ThetaMessage
from dfd.protocol.noise import NoiseTable
from dfd.protocol.normalizer import normalize
from dfd.protocol.policy import Policy, PolicySpec, actions, forward
from dfd.protocol.records import split_seed
from dfd.worker.engine import (
    DEFAULT_ENVS_PER_PROC,
    MAX_PENDING_EVALS_PER_ENV,
    OBS_DELTA_MIN_COUNT,
    OBS_STATS_GROWTH,
    BatchedPolicy,
    Engine,
    default_envs_per_proc,
    reset_seed,
    rng_for,
)

SIGMA = 0.05
SEED = 11


@pytest.fixture(scope="module")
def noise() -> NoiseTable:
    return NoiseTable.in_memory(seed=5, size=2**18)


def make_spec(env_id: str, kind: str = "gaussian-mlp", hidden=(64, 64)) -> PolicySpec:
    env = gym.make(env_id)
    try:
        return PolicySpec.from_spaces(kind, env.observation_space, env.action_space, hidden)
    finally:
        env.close()


def make_msg(spec: PolicySpec, update: int = 0, quota: int = 0, seed: int = 0) -> ThetaMessage:
    """A θ with non-trivial weights and normalization (so clipping is exercised)."""
    rng = np.random.default_rng(seed)
    theta = spec.init(rng) + np.float32(0.3) * rng.standard_normal(spec.num_params, np.float32)
    return ThetaMessage(
        incarnation=7,
        update=update,
        theta=theta.astype(np.float32),
        obs_mean=(0.2 * rng.standard_normal(spec.obs_dim)).astype(np.float32),
        obs_std=rng.uniform(0.3, 2.0, spec.obs_dim).astype(np.float32),
        obs_clip=2.0,
        eval_quota=quota,
    )


def make_engine(env_id, spec, noise, *, num_envs=1, antithetic=False, limit=30) -> Engine:
    return Engine(
        env_id=env_id, env_kwargs={}, spec=spec, noise=noise, sigma=SIGMA, num_envs=num_envs,
        seed=SEED, antithetic=antithetic, max_episode_steps=limit,
    )  # fmt: skip


def run_until(engine: Engine, n: int, max_calls: int = 10_000) -> list:
    out: list = []
    for _ in range(max_calls):
        out += engine.step_many(50)
        if len(out) >= n:
            return out
    raise AssertionError(f"only {len(out)} results")


class PlainWorker:
    """One env, one policy per episode, one observation at a time: the reference."""

    def __init__(self, env_id, spec, noise, limit, reset_seed_, action_rng) -> None:
        self.env = gym.make(env_id, max_episode_steps=limit)
        self.spec, self.noise = spec, noise
        self.next_seed = reset_seed_
        self.rng = action_rng
        self.seen: list[np.ndarray] = []

    def alpha(self, msg: ThetaMessage, seed: int | None) -> np.ndarray:
        if seed is None:
            return msg.theta
        offset, sign = split_seed(seed)
        eps = self.noise.get(offset, self.spec.num_params)
        return msg.theta + np.float32(sign * SIGMA) * eps

    def episode(self, msg: ThetaMessage, seed: int | None) -> tuple[float, int]:
        low, high = self.env.action_space.low, self.env.action_space.high
        policy = Policy(self.spec, self.alpha(msg, seed), low, high)
        obs, _ = self.env.reset(seed=self.next_seed)
        self.next_seed = None
        ret, t = 0.0, 0
        while True:
            self.seen.append(obs)
            x = normalize(obs, msg.obs_mean, msg.obs_std, msg.obs_clip)
            a = policy.act(x, None if seed is None else self.rng)
            obs, r, terminated, truncated, _ = self.env.step(a)
            ret += float(r)
            t += 1
            if terminated or truncated:
                return ret, t


# ---------------------------------------------------------------------- the batched policy


@pytest.mark.parametrize("kind", ["gaussian-mlp", "mlp", "linear"])
@pytest.mark.parametrize("K", [1, 5])
@pytest.mark.parametrize("uniform_bounds", [True, False])
def test_batched_forward_and_actions_equal_the_protocol_per_theta(kind, K, uniform_bounds):
    spec = PolicySpec(kind, obs_dim=11, act_dim=3, hidden=(64, 64))
    rng = np.random.default_rng(1)
    low, high = np.full(3, -0.8, np.float32), np.full(3, 0.9, np.float32)
    if not uniform_bounds:
        low, high = np.array([-0.8, -0.2, -1.0], np.float32), np.array([0.9, 0.3, 0.5], np.float32)
    pol = BatchedPolicy(spec, K, low, high)
    thetas = [spec.init(rng) + rng.standard_normal(spec.num_params, np.float32) for _ in range(K)]
    for k, th in enumerate(thetas):
        pol.set(k, th)
    x = rng.standard_normal((K, spec.obs_dim)).astype(np.float32) * 3
    out = pol.forward(x).copy()
    for k in range(K):
        np.testing.assert_array_equal(out[k], forward(spec, thetas[k], x[k : k + 1])[0])
    explore = np.array([[k % 2 == 0] for k in range(K)])
    got = pol.act(np.random.default_rng(4), explore).copy()
    ref_rng = np.random.default_rng(4)
    for k in range(K):
        if explore[k, 0] or spec.kind != "gaussian-mlp":
            want = actions(spec, out[k : k + 1], low, high, ref_rng)[0]
        else:
            want = actions(spec, out[k : k + 1], low, high, None)[0]
            ref_rng.standard_normal((1, 3), dtype=np.float32)  # the row's draw, unused
        np.testing.assert_array_equal(got[k], want)


# ---------------------------------------------------------------------- training episodes


@pytest.mark.parametrize("antithetic", [False, True])
def test_training_results_replay_exactly_in_the_plain_loop(noise, antithetic):
    """Seeds rebuild ε exactly: the plain loop on θ + sign σ ε gives the same return and length.

    With one slot the engine's action noise is the plain loop's stream, and the observation
    delta must be the statistics of exactly the observations the plain loop's policy saw.
    """
    env_id, limit = "Hopper-v5", 8
    spec = make_spec(env_id)
    msg = make_msg(spec)
    eng = make_engine(env_id, spec, noise, antithetic=antithetic, limit=limit)
    try:
        eng.set_theta(msg)
        results = run_until(eng, 12)
        delta = eng.take_obs_delta()
        steps = eng.env_steps
        assert eng.take_obs_delta().count == 0
    finally:
        eng.close()
    plain = PlainWorker(env_id, spec, noise, limit, reset_seed(SEED, 0), rng_for(SEED, "actions"))
    offsets = rng_for(SEED, "offsets")
    lengths = set()
    for i, r in enumerate(results):
        assert r.update == msg.update and r.seed is not None
        offset, sign = split_seed(r.seed)
        if antithetic:
            assert sign == (1 if i % 2 == 0 else -1)
            if sign == -1:
                assert offset == split_seed(results[i - 1].seed)[0]
        if sign == 1:
            assert offset == noise.sample_offset(offsets, spec.num_params)
        assert (r.reward, r.length) == plain.episode(msg, r.seed)
        lengths.add(r.length)
    assert limit in lengths and min(lengths) < limit  # both truncated and terminated episodes
    seen = np.array(plain.seen)
    assert delta.count == steps == len(seen) == sum(r.length for r in results)
    np.testing.assert_allclose(delta.mean, seen.mean(axis=0), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(delta.var, seen.var(axis=0), rtol=1e-9, atol=1e-12)


def test_episodes_use_the_theta_they_started_on(noise):
    env_id = "Hopper-v5"
    spec = make_spec(env_id)
    eng = make_engine(env_id, spec, noise, antithetic=True, limit=1000)
    msg0, msg1 = make_msg(spec, 0), make_msg(spec, 1, seed=1)
    try:
        eng.set_theta(msg0)
        assert eng.step_many(2) == []
        eng.set_theta(msg1)  # the running episode stays on θ_0; the next ones use θ_1
        first = run_until(eng, 1)
        rest = run_until(eng, 3)
        assert eng.counters.broken_pairs == 1  # the −ε half of θ_0's pair is not run on θ_1
    finally:
        eng.close()
    assert [r.update for r in first] == [0]
    assert [r.update for r in rest] == [1, 1, 1]
    assert split_seed(rest[0].seed)[1] == 1 and rest[1].seed == -(rest[0].seed + 1)
    plain = PlainWorker(env_id, spec, noise, 1000, reset_seed(SEED, 0), rng_for(SEED, "actions"))
    assert (first[0].reward, first[0].length) == plain.episode(msg0, first[0].seed)
    for r in rest:
        assert (r.reward, r.length) == plain.episode(msg1, r.seed)


def test_observation_statistics_are_due_by_age_or_by_their_count(noise):
    """A delta is due every `every_s` seconds, and sooner once it holds OBS_STATS_GROWTH of all
    observations sent (at least OBS_DELTA_MIN_COUNT); never when empty. Every observation is
    either pending or sent."""
    spec = make_spec("Hopper-v5")
    eng = make_engine("Hopper-v5", spec, noise, num_envs=2)
    try:
        assert eng.obs_pending == 0 and not eng.obs_stats_due(1e9, 1.0)  # nothing to send
        eng.set_theta(make_msg(spec))
        eng.step_many(OBS_DELTA_MIN_COUNT // 2 - 1, lambda: False)  # 2 envs: just below the min
        assert eng.obs_pending == OBS_DELTA_MIN_COUNT - 2
        assert not eng.obs_stats_due(0.5, 1.0)
        assert eng.obs_stats_due(1.0, 1.0)  # old enough
        eng.step_many(1, lambda: False)
        assert eng.obs_stats_due(0.0, 1.0)  # many enough
        first = eng.take_obs_delta()
        assert first.count == OBS_DELTA_MIN_COUNT == eng.obs_sent and eng.obs_pending == 0
        while eng.obs_sent < 20 * OBS_DELTA_MIN_COUNT:  # deltas of the minimum, sent by age
            eng.step_many(OBS_DELTA_MIN_COUNT // 2, lambda: False)
            by_count = OBS_DELTA_MIN_COUNT >= OBS_STATS_GROWTH * eng.obs_sent
            assert eng.obs_stats_due(0.0, 1.0) is by_count
            assert eng.obs_stats_due(1.0, 1.0)
            eng.take_obs_delta()
        need = math.ceil(OBS_STATS_GROWTH * eng.obs_sent)  # now above the minimum
        assert need > OBS_DELTA_MIN_COUNT
        eng.step_many((need - 1) // 2, lambda: False)
        assert eng.obs_pending < need and not eng.obs_stats_due(0.0, 1.0)
        eng.step_many(1, lambda: False)
        assert eng.obs_pending >= need and eng.obs_stats_due(0.0, 1.0)
        assert eng.obs_pending + eng.obs_sent == eng.env_steps
    finally:
        eng.close()


# ---------------------------------------------------------------------- evaluation episodes


@pytest.mark.parametrize(
    ("env_id", "kind", "limit"),
    [
        ("Hopper-v5", "gaussian-mlp", 40),
        ("HalfCheetah-v5", "gaussian-mlp", 25),
        ("Ant-v5", "gaussian-mlp", 20),
        ("Pendulum-v1", "mlp", 30),
        ("InvertedPendulum-v5", "linear", 30),
    ],
)
def test_evaluation_returns_equal_the_plain_mean_policy_loop(noise, env_id, kind, limit):
    spec = make_spec(env_id, kind)
    msg = make_msg(spec, update=3, quota=2)
    eng = make_engine(env_id, spec, noise, num_envs=3, limit=limit)
    try:
        eng.set_theta(msg)
        eng.set_theta(msg)  # the same message again: no second quota
        out = run_until(eng, 12)
        evals = [r for r in out if r.seed is None]
        assert eng.counters.eval_episodes == 2
        # a new update with a quota of one: one more evaluation, on that update's θ
        msg2 = make_msg(spec, update=4, quota=1, seed=2)
        eng.set_theta(msg2)
        more = [r for r in run_until(eng, 12) if r.seed is None]
    finally:
        eng.close()
    assert len(evals) == 2 and all(r.update == 3 for r in evals)
    assert len(more) == 1 and more[0].update == 4
    # evaluations start in the first free slots: slots 0 and 1 at the start
    want = sorted(
        PlainWorker(env_id, spec, noise, limit, reset_seed(SEED, k), None).episode(msg, None)
        for k in (0, 1)
    )
    assert sorted((r.reward, r.length) for r in evals) == want


# ---------------------------------------------------------------------- interface and errors


def test_step_many_needs_a_theta(noise):
    spec = make_spec("Pendulum-v1")
    with make_engine("Pendulum-v1", spec, noise) as eng:
        with pytest.raises(RuntimeError, match="set_theta"):
            eng.step_many(1)


def test_bad_theta_and_spec_are_rejected(noise):
    spec = make_spec("Pendulum-v1")
    with make_engine("Pendulum-v1", spec, noise) as eng:
        other = PolicySpec("gaussian-mlp", spec.obs_dim, spec.act_dim, (8,))
        with pytest.raises(ValueError, match="theta"):
            eng.set_theta(make_msg(other))
    with pytest.raises(ValueError, match="obs_dim"):
        make_engine("Hopper-v5", spec, noise)
    with pytest.raises(ValueError, match="num_envs"):
        make_engine("Pendulum-v1", spec, noise, num_envs=0)


def test_counters_and_timing(noise):
    spec = make_spec("Pendulum-v1")
    with make_engine("Pendulum-v1", spec, noise, num_envs=4, limit=10) as eng:
        eng.set_theta(make_msg(spec))
        out = eng.step_many(100)
        assert len(out) == 4 and {r.length for r in out} == {10}  # all slots in lockstep
        assert eng.env_steps == 40 and eng.busy_s > 0 and eng.num_envs == 4
        assert eng.counters.episodes == 4
        eng.step_many(3)
        assert eng.env_steps == 52  # no slot idles: the next episodes started at once


def test_default_envs_per_proc_is_the_same_for_fixed_length_episodes():
    """One rule: HalfCheetah's episodes all run to the time limit, and 4 envs per process still
    learn better per step than 32 (docs/scaling.md)."""
    assert DEFAULT_ENVS_PER_PROC == 4
    no_end = {"terminate_when_unhealthy": False}
    for env, kwargs in [
        ("Hopper-v5", None),
        ("Ant-v5", None),
        ("Pendulum-v1", None),
        ("HalfCheetah-v5", None),
        ("Walker2d-v5", no_end),
    ]:
        assert default_envs_per_proc(env, kwargs) == DEFAULT_ENVS_PER_PROC


def test_message_arrays_must_match_the_policy(noise):
    spec = make_spec("Pendulum-v1")
    msg = make_msg(spec)
    bad = dataclasses.replace(msg, obs_mean=np.zeros(spec.obs_dim + 1, np.float32),
                              obs_std=np.ones(spec.obs_dim + 1, np.float32))  # fmt: skip
    with make_engine("Pendulum-v1", spec, noise) as eng:
        with pytest.raises(ValueError, match="obs_mean"):
            eng.set_theta(bad)


def test_evaluation_queue_is_bounded_and_drops_the_oldest(noise):
    spec = make_spec("Pendulum-v1")
    with make_engine("Pendulum-v1", spec, noise, limit=5) as eng:
        limit = MAX_PENDING_EVALS_PER_ENV * eng.num_envs
        for u in range(limit + 3):  # quotas faster than the one slot can run them
            eng.set_theta(make_msg(spec, update=u, quota=1, seed=u))
        assert eng.counters.evals_dropped == 3
        evals = [r for r in run_until(eng, limit + 2) if r.seed is None]
    assert [r.update for r in evals] == list(range(3, limit + 3))


def test_the_hot_loop_allocates_no_arrays(noise):
    """40 lockstep steps of 16 Ant copies (no episode ends, no statistics flush): numpy's own
    iterator buffers come and go, but nothing the size of an observation block is allocated, and
    nothing is kept."""
    import tracemalloc

    from dfd.worker.engine import STAT_BLOCK_STEPS

    kwargs = {"terminate_when_unhealthy": False}
    probe = gym.make("Ant-v5", **kwargs)
    spec = PolicySpec.from_spaces("gaussian-mlp", probe.observation_space, probe.action_space)
    probe.close()
    eng = Engine(
        env_id="Ant-v5", env_kwargs=kwargs, spec=spec, noise=noise, sigma=SIGMA, num_envs=16,
        seed=SEED, max_episode_steps=1000,
    )  # fmt: skip
    with eng:
        eng.set_theta(make_msg(spec))
        assert eng.step_many(STAT_BLOCK_STEPS + 2) == []  # warm: every buffer exists now
        tracemalloc.start()
        try:
            start, _ = tracemalloc.get_traced_memory()
            tracemalloc.reset_peak()
            assert eng.step_many(40) == []
            end, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
        block = eng._vec.obs.nbytes  # 16 × 105 float64
        assert peak - start < block, (peak - start, block)
        assert end - start < 2048, end - start
