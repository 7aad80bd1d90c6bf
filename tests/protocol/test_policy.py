"""Policy layout, init and forward pass against a per-unit reference (paper appendix A.1)."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dfd.protocol.errors import ProtocolError
from dfd.protocol.policy import KINDS, Policy, PolicySpec, actions, forward

specs = st.builds(
    PolicySpec,
    kind=st.sampled_from(KINDS),
    obs_dim=st.integers(1, 7),
    act_dim=st.integers(1, 4),
    hidden=st.lists(st.integers(1, 6), max_size=3).map(tuple),
)


def _reference_forward(spec: PolicySpec, theta: np.ndarray, obs: np.ndarray) -> np.ndarray:
    """Unit by unit in float64, walking θ with its own offset counter."""
    out_dim = 2 * spec.act_dim if spec.kind == "gaussian-mlp" else spec.act_dim
    widths = [spec.obs_dim] if spec.kind == "linear" else [spec.obs_dim, *spec.hidden]
    widths.append(out_dim)
    h = [float(v) for v in obs]
    at = 0
    for fan_in, fan_out in zip(widths[:-1], widths[1:], strict=True):
        y = []
        for j in range(fan_out):
            y.append(sum(h[i] * float(theta[at + i * fan_out + j]) for i in range(fan_in)))
        at += fan_in * fan_out
        if spec.kind != "linear":
            y = [math.tanh(y[j] + float(theta[at + j])) for j in range(fan_out)]
            at += fan_out
        h = y
    assert at == len(theta)
    return np.array(h)


def test_paper_hopper_policy_size() -> None:
    spec = PolicySpec("gaussian-mlp", 11, 3)
    assert spec.hidden == (64, 64) and spec.out_dim == 6
    assert spec.layer_shapes() == [(11, 64), (64, 64), (64, 6)]
    assert spec.num_params == 11 * 64 + 64 + 64 * 64 + 64 + 64 * 6 + 6 == 5318


@settings(max_examples=300, deadline=None)
@given(specs)
def test_layout_covers_theta_exactly_once(spec: PolicySpec) -> None:
    covered = np.zeros(spec.num_params, dtype=int)
    for (fan_in, fan_out), (w, b) in zip(spec.layer_shapes(), spec.param_slices(), strict=True):
        assert w.stop - w.start == fan_in * fan_out
        covered[w] += 1
        if spec.kind == "linear":
            assert b is None
        else:
            assert b is not None and b.start == w.stop and b.stop - b.start == fan_out
            covered[b] += 1
    assert np.all(covered == 1)
    expected = sum(i * o + (0 if spec.kind == "linear" else o) for i, o in spec.layer_shapes())
    assert spec.num_params == expected


@settings(max_examples=200, deadline=None)
@given(specs, st.integers(0, 2**32 - 1))
def test_unflatten_is_row_major_views(spec: PolicySpec, seed: int) -> None:
    theta = np.random.default_rng(seed).standard_normal(spec.num_params).astype(np.float32)
    at = 0
    for W, b in spec.unflatten(theta):
        assert np.shares_memory(W, theta)
        fan_in, fan_out = W.shape
        for i in range(fan_in):
            assert np.array_equal(W[i], theta[at + i * fan_out : at + (i + 1) * fan_out])
        at += W.size
        if b is not None:
            assert np.shares_memory(b, theta) and np.array_equal(b, theta[at : at + fan_out])
            at += fan_out
    assert at == spec.num_params


@settings(max_examples=300, deadline=None)
@given(specs, st.integers(0, 2**32 - 1), st.integers(1, 5))
def test_forward_matches_per_unit_reference(spec: PolicySpec, seed: int, n: int) -> None:
    rng = np.random.default_rng(seed)
    theta = rng.standard_normal(spec.num_params).astype(np.float32)
    obs = rng.uniform(-5, 5, (n, spec.obs_dim)).astype(np.float32)
    out = forward(spec, theta, obs)
    assert out.shape == (n, spec.out_dim) and out.dtype == np.float32
    for k in range(n):
        ref = _reference_forward(spec, theta, obs[k])
        scale = 1.0 + np.abs(ref).max()
        assert np.allclose(out[k], ref, rtol=0, atol=1e-4 * scale)


def test_mlp_without_hidden_layers_is_one_tanh_layer() -> None:
    spec = PolicySpec("mlp", 4, 2, ())
    assert spec.layer_shapes() == [(4, 2)] and spec.num_params == 10
    theta = np.arange(10, dtype=np.float32) / 10
    obs = np.array([[1.0, -1.0, 0.5, 2.0]], np.float32)
    W, b = theta[:8].reshape(4, 2), theta[8:]
    assert np.allclose(forward(spec, theta, obs), np.tanh(obs @ W + b))


def test_linear_is_obs_times_w_and_ignores_hidden() -> None:
    spec = PolicySpec("linear", 3, 2, (64, 64))
    assert spec.hidden == () and spec == PolicySpec("linear", 3, 2, ())
    theta = np.array([1, 2, 3, 4, 5, 6], np.float32)
    obs = np.array([[1, 0, 0], [0, 1, 0], [1, 1, 1]], np.float32)
    assert np.array_equal(forward(spec, theta, obs), [[1, 2], [3, 4], [9, 12]])
    assert np.array_equal(spec.init(np.random.default_rng(0)), np.zeros(6, np.float32))


@pytest.mark.parametrize("kind", ["gaussian-mlp", "mlp"])
def test_init_is_normc_with_small_output_layer(kind: str) -> None:
    spec = PolicySpec(kind, 11, 3)
    theta = spec.init(np.random.default_rng(124))
    assert theta.dtype == np.float32 and theta.shape == (spec.num_params,)
    layers = spec.unflatten(theta)
    for i, (W, b) in enumerate(layers):
        want = 0.01 if i == len(layers) - 1 else 1.0
        assert np.allclose(np.linalg.norm(W.astype(np.float64), axis=0), want, rtol=1e-5)
        assert b is not None and not b.any()
    # Deterministic in the generator, different across seeds.
    assert np.array_equal(theta, spec.init(np.random.default_rng(124)))
    assert not np.array_equal(theta, spec.init(np.random.default_rng(125)))


def _constant_output_theta(spec: PolicySpec, out: np.ndarray) -> np.ndarray:
    """θ whose output layer ignores its input and emits ``out`` (tanh of the bias)."""
    theta = np.zeros(spec.num_params, np.float32)
    _w, b = spec.unflatten(theta)[-1]
    assert b is not None
    b[...] = np.arctanh(out)
    return theta


def test_gaussian_mean_and_variance_mapping() -> None:
    spec = PolicySpec("gaussian-mlp", 5, 2, (8,))
    mean = np.array([0.3, -0.6])
    tanh_var = np.array([-0.5, 0.8])  # var = (x + 1) / 2 = [0.25, 0.9]
    theta = _constant_output_theta(spec, np.concatenate([mean, tanh_var]))
    policy = Policy(spec, theta, np.full(2, -100.0), np.full(2, 100.0))
    obs = np.random.default_rng(0).standard_normal(5)
    # Evaluation (no generator) takes the mean.
    assert np.allclose(policy.act(obs, None), mean, atol=1e-6)
    rng = np.random.default_rng(1)
    a = np.array([policy.act(obs, rng) for _ in range(20000)])
    assert np.allclose(a.mean(axis=0), mean, atol=0.03)
    assert np.allclose(a.var(axis=0), [0.25, 0.9], rtol=0.05)


def test_sampled_action_is_mean_plus_std_times_seeded_normal() -> None:
    spec = PolicySpec("gaussian-mlp", 4, 3)
    theta = spec.init(np.random.default_rng(3))
    obs = np.array([0.5, -1.0, 2.0, 0.0], np.float32)
    out = forward(spec, theta, obs[None])[0]
    z = np.random.default_rng(9).standard_normal(3, dtype=np.float32)
    want = np.clip(out[:3] + np.sqrt((out[3:] + 1) / 2) * z, -1, 1)
    policy = Policy(spec, theta, -np.ones(3), np.ones(3))
    assert np.allclose(policy.act(obs, np.random.default_rng(9)), want, atol=1e-6)


def test_seeded_sampling_is_reproducible() -> None:
    spec = PolicySpec("gaussian-mlp", 4, 3)
    theta = spec.init(np.random.default_rng(3))
    policy = Policy(spec, theta, -np.ones(3), np.ones(3))
    obs = np.random.default_rng(0).standard_normal((50, 4))

    def run(seed: int) -> np.ndarray:
        rng = np.random.default_rng(seed)
        return np.array([policy.act(o, rng) for o in obs])

    assert np.array_equal(run(5), run(5))
    assert not np.array_equal(run(5), run(6))
    # The batched path with one (1, A) draw per step reproduces the single-observation path.
    rng = np.random.default_rng(5)
    batched = [actions(spec, forward(spec, theta, o[None]), -1, 1, rng)[0] for o in obs]
    assert np.array_equal(np.array(batched), run(5))


@pytest.mark.parametrize("kind", KINDS)
def test_actions_clipped_to_bounds(kind: str) -> None:
    spec = PolicySpec(kind, 3, 2, (4,))
    rng = np.random.default_rng(0)
    theta = rng.standard_normal(spec.num_params).astype(np.float32) * 5
    low, high = np.array([-0.4, 0.0]), np.array([0.4, 0.1])
    policy = Policy(spec, theta, low, high)
    for obs in rng.uniform(-5, 5, (200, 3)):
        for r in (None, rng):
            a = policy.act(obs, r)
            assert a.shape == (2,) and a.dtype == np.float32
            assert np.all(a >= low.astype(np.float32)) and np.all(a <= high.astype(np.float32))
    # Unclipped actions equal the deterministic output when the bounds are wide.
    wide = Policy(spec, theta, -1e9, 1e9)
    obs = np.ones(3, np.float32)
    assert np.allclose(wide.act(obs, None), forward(spec, theta, obs[None])[0, :2])


def test_from_spaces_on_a_real_mujoco_env() -> None:
    env = gym.make("Hopper-v5")
    try:
        spec = PolicySpec.from_spaces("gaussian-mlp", env.observation_space, env.action_space)
    finally:
        env.close()
    assert spec == PolicySpec("gaussian-mlp", 11, 3, (64, 64))


@pytest.mark.parametrize(
    ("obs_space", "act_space", "message"),
    [
        (
            gym.spaces.Box(-1, 1, (4,)),
            gym.spaces.Discrete(3),
            "action space must be a gymnasium Box",
        ),
        (gym.spaces.Discrete(5), gym.spaces.Box(-1, 1, (2,)), "observation space must be"),
        (gym.spaces.Box(-1, 1, (4, 4)), gym.spaces.Box(-1, 1, (2,)), "must be 1-D"),
        (gym.spaces.Box(-1, 1, (4,)), gym.spaces.Box(-1, 1, (2, 1)), "must be 1-D"),
        (gym.spaces.Dict({"a": gym.spaces.Box(-1, 1, (2,))}), gym.spaces.Box(-1, 1, (2,)), "Box"),
    ],
)
def test_from_spaces_rejects_non_box_spaces(obs_space, act_space, message: str) -> None:
    with pytest.raises(ProtocolError, match=message):
        PolicySpec.from_spaces("mlp", obs_space, act_space)


@pytest.mark.parametrize(
    "args",
    [
        ("tanh-mlp", 3, 2, (64,)),
        ("mlp", 0, 2, (64,)),
        ("mlp", 3, 0, (64,)),
        ("mlp", 3, True, (64,)),
        ("mlp", 3, 2, (0,)),
        ("mlp", 3, 2, (64.0,)),
        ("mlp", 3, 2, "64"),
        ("mlp", 3, 2, 64),
    ],
)
def test_invalid_specs_rejected(args: tuple) -> None:
    with pytest.raises(ProtocolError):
        PolicySpec(*args)


def test_wrong_theta_or_obs_shape_rejected() -> None:
    spec = PolicySpec("mlp", 3, 2, (4,))
    with pytest.raises(ProtocolError, match="θ must have shape"):
        spec.unflatten(np.zeros(spec.num_params + 1, np.float32))
    with pytest.raises(ProtocolError, match="θ must have shape"):
        Policy(spec, np.zeros((1, spec.num_params)), -1, 1)
    with pytest.raises(ProtocolError, match="observations"):
        forward(spec, np.zeros(spec.num_params), np.zeros((2, 4)))
    with pytest.raises(ProtocolError, match="low <= high"):
        Policy(spec, np.zeros(spec.num_params), 1, -1)
