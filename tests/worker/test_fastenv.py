"""The lockstep envs return exactly what the plain ``gym.make`` loop returns.

Reference: for each copy k, ``gym.make(env_id, max_episode_steps=T, **kwargs)`` reset with the same
seed, fed the same action sequence, reset (without a seed) after every episode. Observations and
rewards must be bit-identical, and terminations, truncations and lengths equal.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from dfd.worker.fastenv import make_vec_env

K = 3

CASES = [
    # (env_id, env_kwargs, max_episode_steps, steps, fast path expected)
    ("Hopper-v5", {}, 40, 120, True),
    ("Hopper-v5", {"exclude_current_positions_from_observation": False, "healthy_reward": 0.5,
                   "healthy_state_range": (-5.0, 5.0)}, 12, 90, True),
    ("Walker2d-v5", {}, 20, 120, True),
    ("HalfCheetah-v5", {}, 30, 70, True),
    ("Ant-v5", {}, 30, 100, True),
    ("Ant-v5", {"healthy_z_range": (0.45, 1.0), "include_cfrc_ext_in_observation": False,
                "ctrl_cost_weight": 0.1}, 60, 130, True),
    ("InvertedPendulum-v5", {}, 4, 80, False),
    ("Pendulum-v1", {}, 20, 50, False),
]  # fmt: skip


def plain_loop(env_id, kwargs, limit, seed, actions):
    """The plain gymnasium loop: observations seen, rewards, and (terminated, truncated, T)."""
    env = gym.make(env_id, max_episode_steps=limit, **kwargs)
    obs, _ = env.reset(seed=seed)
    seen, rewards, episodes, t = [obs], [], [], 0
    for a in actions:
        obs, r, terminated, truncated, _ = env.step(a)
        t += 1
        seen.append(obs)
        rewards.append(float(r))
        if terminated or truncated:
            episodes.append((bool(terminated), bool(truncated), t))
            obs, _ = env.reset()
            seen.append(obs)
            t = 0
    env.close()
    return np.array(seen), np.array(rewards), episodes


def vec_loop(vec, seeds, actions_tka):
    seen = [[vec.obs[k].copy()] for k in range(vec.num_envs)]
    for k, s in enumerate(seeds):
        vec.reset(k, s)
        seen[k] = [vec.obs[k].copy()]
    rewards = [[] for _ in seeds]
    episodes = [[] for _ in seeds]
    for a in actions_tka:
        vec.step(a)
        for k in range(vec.num_envs):
            seen[k].append(vec.obs[k].copy())
            rewards[k].append(vec.reward[k])
            if vec.terminated[k] or vec.truncated[k]:
                episodes[k].append(
                    (bool(vec.terminated[k]), bool(vec.truncated[k]), int(vec.elapsed[k]))
                )
                vec.reset(k)
                seen[k].append(vec.obs[k].copy())
    return [np.array(s) for s in seen], [np.array(r) for r in rewards], episodes


# every fast case with each way of stepping the rows it can take (Ant: only "swap")
BACKEND_CASES = [
    (*case, backend)
    for case in CASES
    for backend in ((None, "swap") if case[4] and case[0] != "Ant-v5" else (None,))
]


@pytest.mark.parametrize(("env_id", "kwargs", "limit", "steps", "fast", "backend"), BACKEND_CASES)
def test_lockstep_envs_match_the_plain_gymnasium_loop(env_id, kwargs, limit, steps, fast, backend):
    vec = make_vec_env(env_id, kwargs, K, limit, backend=backend)
    try:
        assert vec.fast is fast
        if fast:
            expected = backend or ("swap" if env_id == "Ant-v5" else "batch")
            assert vec.backend == expected
        rng = np.random.default_rng(7)
        actions = rng.uniform(vec.act_low, vec.act_high, size=(steps, K, vec.act_dim))
        actions = actions.astype(np.float32)  # what the policy emits
        seeds = [100 + k for k in range(K)]
        seen, rewards, episodes = vec_loop(vec, seeds, actions)
    finally:
        vec.close()
    ends = set()
    for k in range(K):
        ref_seen, ref_rewards, ref_episodes = plain_loop(env_id, kwargs, limit, seeds[k],
                                                         actions[:, k])  # fmt: skip
        assert seen[k].dtype == ref_seen.dtype
        np.testing.assert_array_equal(seen[k], ref_seen)
        np.testing.assert_array_equal(rewards[k], ref_rewards)
        assert episodes[k] == ref_episodes
        ends.update((te, tr) for te, tr, _ in ref_episodes)
    # the cases are chosen so that both kinds of episode end are exercised where the env has both
    assert (False, True) in ends
    if env_id not in ("HalfCheetah-v5", "Pendulum-v1"):
        assert (True, False) in ends


def test_generic_path_matches_fast_path():
    """The fallback (forced) and the MuJoCo fast path agree on a MuJoCo env too."""
    rng = np.random.default_rng(3)
    out = []
    for fast in (True, False):
        vec = make_vec_env("Walker2d-v5", {}, 2, 30, fast=fast)
        try:
            assert vec.fast is fast
            actions = rng.uniform(-1, 1, size=(60, 2, vec.act_dim)).astype(np.float32)
            out.append(vec_loop(vec, [5, 6], actions))
        finally:
            vec.close()
        rng = np.random.default_rng(3)
    for a, b in zip(out[0][0] + out[0][1], out[1][0] + out[1][1], strict=True):
        np.testing.assert_array_equal(a, b)
    assert out[0][2] == out[1][2]


def test_registered_time_limit_is_the_default():
    vec = make_vec_env("Pendulum-v1", {}, 1)
    try:
        assert vec.max_episode_steps == 200
    finally:
        vec.close()


def test_non_box_spaces_are_rejected():
    with pytest.raises(ValueError, match="Box"):
        make_vec_env("CartPole-v1", {}, 1)


def test_bad_sizes_are_rejected():
    with pytest.raises(ValueError, match="num_envs"):
        make_vec_env("Pendulum-v1", {}, 0)
    with pytest.raises(ValueError, match="max_episode_steps"):
        make_vec_env("Pendulum-v1", {}, 1, 0)


def test_backend_choice_is_checked():
    with pytest.raises(ValueError, match="backend"):
        make_vec_env("Hopper-v5", {}, 1, backend="threads")
    with pytest.raises(ValueError, match="swap"):
        make_vec_env("Ant-v5", {}, 1, backend="batch")


def test_clip_into_without_the_clip_ufunc_gives_the_same_bits(monkeypatch):
    from dfd.worker import fastenv

    rng = np.random.default_rng(0)
    x = rng.normal(0, 3, size=(5, 7))
    x[0, 0], x[1, 1], x[2, 2] = np.nan, np.inf, -np.inf
    lo = np.array([-np.inf, -1, -2, -1, -1, -0.5, -3])
    out_fast = np.zeros((5, 7), np.float32)
    fastenv.clip_into(x, lo, 1.5, out=out_fast)
    monkeypatch.setattr(fastenv, "_CLIP", None)
    out_slow = np.zeros((5, 7), np.float32)
    fastenv.clip_into(x, lo, 1.5, out=out_slow)
    ref = np.minimum(np.maximum(x, lo), 1.5).astype(np.float32)
    np.testing.assert_array_equal(out_fast, ref)
    np.testing.assert_array_equal(out_slow, ref)
