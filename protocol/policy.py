"""Policy specs, the flat parameter layout θ, and the reference forward pass (paper appendix A.1).

The paper's policy is ``64 tanh → 64 tanh → tanh`` with 2A outputs: the first A are the means of an
independent Gaussian per action, the second A its variances, mapped linearly from tanh's [-1, 1]
onto [0, 1]. Training samples an action from that Gaussian with the worker's seeded generator;
evaluation uses the mean. Two more kinds are provided: ``"mlp"`` (deterministic, tanh output with A
outputs) and ``"linear"`` (ARS style, a = obs @ W, no bias, zero init). Actions are clipped to the
env's bounds.

Flat layout of θ (shared by learner and workers, so it is part of the protocol): for each layer in
order, W (fan_in × fan_out, row-major, y = x @ W + b) and then b; ``"linear"`` has one W and no b.
Init: weights normc (each column, i.e. the weights into one output unit, scaled to norm 1; the
output layer's to 0.01), biases 0; ``"linear"``: zeros.

Arithmetic is float32, the dtype workers evaluate θ in. Gaussian noise for actions is
``rng.standard_normal((n, A), dtype=np.float32)``, so a batched engine that draws one (n, A) block
per step reproduces :class:`Policy` exactly when n = 1.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from dfd.protocol.errors import ProtocolError, require_int

__all__ = [
    "INIT_SCHEMES",
    "KINDS",
    "MAX_LAYER_WIDTH",
    "MAX_OBS_DIM",
    "MAX_PARAMS",
    "Policy",
    "PolicySpec",
    "actions",
    "forward",
]

KINDS = ("gaussian-mlp", "mlp", "linear")
MAX_LAYER_WIDTH = 2**16
MAX_OBS_DIM = 2**16
"""Largest observation (and action) dimension the protocol carries."""
MAX_PARAMS = 2**21
"""Largest θ the protocol carries (8 MiB of float32, twice the ~10^6 parameters dfd targets), so the
largest θ message fits in the smallest Zenoh ``max_message_size`` dfd's transport accepts
(``zenoh_config.MIN_RX_MESSAGE_BYTES``); Zenoh drops larger messages silently."""
OUTPUT_INIT_SCALE = 0.01
INIT_SCHEMES = ("normc", "uniform")


@dataclass(frozen=True)
class PolicySpec:
    """The shape of a policy; ``theta_d`` of :attr:`num_params` float32 values fills it."""

    kind: str
    """"gaussian-mlp" (the paper's), "mlp" or "linear"."""
    obs_dim: int
    act_dim: int
    hidden: tuple[int, ...] = (64, 64)
    """Hidden layer widths (tanh); may be empty. Ignored for "linear" (normalized to ())."""

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ProtocolError(f"policy kind must be one of {', '.join(KINDS)}; got {self.kind!r}")
        object.__setattr__(self, "obs_dim", require_int(self.obs_dim, "obs_dim", 1, MAX_OBS_DIM))
        object.__setattr__(self, "act_dim", require_int(self.act_dim, "act_dim", 1, MAX_OBS_DIM))
        if isinstance(self.hidden, (str, bytes)) or not isinstance(self.hidden, Sequence):
            raise ProtocolError(f"hidden must be a tuple of ints, got {self.hidden!r}")
        hidden = tuple(require_int(h, "hidden width", 1, MAX_LAYER_WIDTH) for h in self.hidden)
        object.__setattr__(self, "hidden", () if self.kind == "linear" else hidden)
        if self.num_params > MAX_PARAMS:
            raise ProtocolError(
                f"policy has {self.num_params} parameters, over the limit of {MAX_PARAMS}"
            )

    @classmethod
    def from_spaces(
        cls,
        kind: str,
        observation_space: Any,
        action_space: Any,
        hidden: Sequence[int] = (64, 64),
    ) -> PolicySpec:
        """The spec for a gymnasium env's spaces; both must be 1-D ``Box`` spaces."""
        from gymnasium import spaces  # heavy import, only needed here

        for role, space in (("observation", observation_space), ("action", action_space)):
            if not isinstance(space, spaces.Box):
                raise ProtocolError(
                    f"{role} space must be a gymnasium Box of floats, got {type(space).__name__} "
                    f"({space}); dfd policies read and write flat real vectors"
                )
            if len(space.shape) != 1:
                raise ProtocolError(
                    f"{role} space must be 1-D, got shape {space.shape}; flatten it first "
                    "(gymnasium.wrappers.FlattenObservation for observations)"
                )
        return cls(kind, observation_space.shape[0], action_space.shape[0], tuple(hidden))

    @property
    def out_dim(self) -> int:
        """Network outputs: 2A for "gaussian-mlp" (means, then variances), A otherwise."""
        return 2 * self.act_dim if self.kind == "gaussian-mlp" else self.act_dim

    @property
    def has_bias(self) -> bool:
        return self.kind != "linear"

    def layer_shapes(self) -> list[tuple[int, int]]:
        """(fan_in, fan_out) of each layer, input to output."""
        sizes = [self.obs_dim, *self.hidden, self.out_dim]
        return list(zip(sizes[:-1], sizes[1:], strict=True))

    def param_slices(self) -> list[tuple[slice, slice | None]]:
        """Where each layer's W and b (None for "linear") sit in θ."""
        out: list[tuple[slice, slice | None]] = []
        at = 0
        for fan_in, fan_out in self.layer_shapes():
            w = slice(at, at + fan_in * fan_out)
            at = w.stop
            b = None
            if self.has_bias:
                b = slice(at, at + fan_out)
                at = b.stop
            out.append((w, b))
        return out

    @property
    def num_params(self) -> int:
        """d, the length of θ."""
        w, b = self.param_slices()[-1]
        return (b or w).stop

    def _check_theta(self, theta_d: Any) -> np.ndarray:
        theta = np.asarray(theta_d)
        if theta.shape != (self.num_params,):
            raise ProtocolError(
                f"θ must have shape ({self.num_params},) for {self}, got {theta.shape}"
            )
        return theta

    def unflatten(self, theta_d: np.ndarray) -> list[tuple[np.ndarray, np.ndarray | None]]:
        """Each layer's (W, b) as views into ``theta_d`` (no copy); b is None for "linear"."""
        theta = self._check_theta(theta_d)
        layers = []
        for (fan_in, fan_out), (w, b) in zip(self.layer_shapes(), self.param_slices(), strict=True):
            layers.append((theta[w].reshape(fan_in, fan_out), None if b is None else theta[b]))
        return layers

    def init(self, rng: np.random.Generator, scheme: str = "normc") -> np.ndarray:
        """θ_0 as float32 (d,), drawn layer by layer, input to output.

        ``"normc"``: each weight column scaled to norm 1 (the output layer's to 0.01), biases 0,
        from one ``rng.standard_normal((fan_in, fan_out))`` per layer. ``"uniform"``: weights and
        biases U(−1/√fan_in, 1/√fan_in), one ``rng.uniform`` per W then per b (the default of most
        deep-learning libraries' dense layers). "linear" starts at zero (ARS) whatever the scheme.
        """
        if scheme not in INIT_SCHEMES:
            raise ProtocolError(
                f"init scheme must be one of {', '.join(INIT_SCHEMES)}; got {scheme!r}"
            )
        theta = np.zeros(self.num_params, dtype=np.float32)
        if self.kind == "linear":
            return theta
        layers = self.unflatten(theta)
        for i, (W, b) in enumerate(layers):
            if scheme == "uniform":
                bound = 1.0 / np.sqrt(W.shape[0])
                W[...] = rng.uniform(-bound, bound, W.shape)
                if b is not None:
                    b[...] = rng.uniform(-bound, bound, b.shape)
                continue
            scale = OUTPUT_INIT_SCALE if i == len(layers) - 1 else 1.0
            w = rng.standard_normal(W.shape)
            w *= scale / np.sqrt(np.square(w).sum(axis=0, keepdims=True))
            W[...] = w
        return theta


def forward(spec: PolicySpec, theta_d: np.ndarray, obs_n_o: np.ndarray) -> np.ndarray:
    """Network outputs (n, out_dim) float32 for a batch of normalized observations under one θ."""
    x = np.asarray(obs_n_o, dtype=np.float32)
    if x.ndim != 2 or x.shape[1] != spec.obs_dim:
        raise ProtocolError(f"observations must have shape (n, {spec.obs_dim}), got {x.shape}")
    for W, b in spec.unflatten(np.asarray(theta_d, dtype=np.float32)):
        x = x @ W
        if b is not None:
            x += b
        if spec.kind != "linear":
            np.tanh(x, out=x)
    return x


def actions(
    spec: PolicySpec,
    out_n_k: np.ndarray,
    act_low: np.ndarray,
    act_high: np.ndarray,
    rng: np.random.Generator | None,
) -> np.ndarray:
    """Actions (n, A) float32 from network outputs, clipped to [act_low, act_high].

    "gaussian-mlp": mean = out[:, :A], var = (out[:, A:] + 1) / 2, a = mean + sqrt(var) z with
    z = rng.standard_normal((n, A), dtype=float32); ``rng=None`` gives the mean (evaluation).
    Other kinds act deterministically (rng is not used).
    """
    out = np.asarray(out_n_k, dtype=np.float32)
    A = spec.act_dim
    if out.ndim != 2 or out.shape[1] != spec.out_dim:
        raise ProtocolError(f"outputs must have shape (n, {spec.out_dim}), got {out.shape}")
    if spec.kind == "gaussian-mlp":
        a = out[:, :A].copy()
        if rng is not None:
            var = (out[:, A:] + np.float32(1.0)) * np.float32(0.5)
            a += np.sqrt(var) * rng.standard_normal((out.shape[0], A), dtype=np.float32)
    else:
        a = out.copy()
    return np.clip(a, act_low, act_high, out=a)


class Policy:
    """One θ acting on one observation at a time: the plain reference path.

    ``act_low``/``act_high`` are the env's action bounds (``env.action_space.low/high``).
    """

    def __init__(
        self,
        spec: PolicySpec,
        theta_d: np.ndarray,
        act_low: np.ndarray,
        act_high: np.ndarray,
    ) -> None:
        self.spec = spec
        self.theta = spec._check_theta(np.asarray(theta_d, dtype=np.float32))
        self.act_low = np.broadcast_to(np.asarray(act_low, np.float32), (spec.act_dim,))
        self.act_high = np.broadcast_to(np.asarray(act_high, np.float32), (spec.act_dim,))
        if np.any(np.isnan(self.act_low)) or np.any(np.isnan(self.act_high)):
            raise ProtocolError("action bounds must not be NaN")
        if np.any(self.act_low > self.act_high):
            raise ProtocolError("action bounds must satisfy low <= high")

    def act(self, obs_norm: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
        """The (A,) float32 action for one normalized observation; ``rng=None`` = mean action."""
        obs = np.asarray(obs_norm, dtype=np.float32).reshape(1, -1)
        out = forward(self.spec, self.theta, obs)
        return actions(self.spec, out, self.act_low, self.act_high, rng)[0]
