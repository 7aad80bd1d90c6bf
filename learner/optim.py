"""Update rules for θ (paper eq. sgd_update_rule, and Adam as in its Table 3).

Both optimizers do gradient *ascent*: `step(grad)` returns the float64 change to add to θ.
Adam follows Kingma & Ba (2015), Algorithm 1, with bias-corrected moments
m̂ = m / (1 − β1^t), v̂ = v / (1 − β2^t) and step η m̂ / (√v̂ + ε); the paper's values are
β1 0.9, β2 0.999, ε 1e-8, η 0.01. SGD is θ += η g, or with momentum μ the heavy-ball form
b ← μ b + g, θ += η b.

`state_dict()` holds numpy arrays and python scalars only (so it fits an `allow_pickle=False`
checkpoint) and `load_state_dict()` restores it exactly, hyper-parameters included, so a
resumed run continues bit for bit.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from typing import ClassVar

import numpy as np

OPTIMIZERS = ("adam", "sgd")

StateDict = dict[str, "np.ndarray | int | float"]


class Optimizer(ABC):
    name: ClassVar[str]

    def __init__(self, dim: int, lr: float) -> None:
        if dim < 1:
            raise ValueError(f"dim must be >= 1, got {dim}")
        _check_positive("lr", lr)
        self.dim = int(dim)
        self.lr = float(lr)

    @abstractmethod
    def step(self, grad: np.ndarray) -> np.ndarray:
        """Consume one ascent direction; return the float64 (d,) change to add to θ."""

    @abstractmethod
    def state_dict(self) -> StateDict: ...

    @abstractmethod
    def load_state_dict(self, state: Mapping[str, np.ndarray | int | float]) -> None: ...

    def _grad(self, grad: np.ndarray) -> np.ndarray:
        grad = np.asarray(grad, dtype=np.float64)
        if grad.shape != (self.dim,):
            raise ValueError(f"gradient has shape {grad.shape}, expected ({self.dim},)")
        if not np.all(np.isfinite(grad)):
            raise ValueError("gradient is not finite")
        return grad

    def _check_keys(self, state: Mapping[str, object], keys: set[str]) -> None:
        if set(state) != keys:
            raise ValueError(f"{self.name} state has keys {sorted(state)}, expected {sorted(keys)}")

    def _load_array(self, state: Mapping[str, object], key: str) -> np.ndarray:
        value = state[key]
        if not isinstance(value, np.ndarray) or value.dtype != np.float64:
            raise ValueError(f"{self.name} state {key!r} must be a float64 array")
        if value.shape != (self.dim,):
            raise ValueError(
                f"{self.name} state {key!r} has shape {value.shape}, not ({self.dim},)"
            )
        return value.copy()


class Adam(Optimizer):
    name = "adam"

    def __init__(
        self,
        dim: int,
        lr: float = 0.01,
        beta1: float = 0.9,
        beta2: float = 0.999,
        eps: float = 1e-8,
    ) -> None:
        super().__init__(dim, lr)
        for label, beta in (("beta1", beta1), ("beta2", beta2)):
            if not 0.0 <= beta < 1.0:
                raise ValueError(f"{label} must be in [0, 1), got {beta}")
        _check_positive("eps", eps)
        self.beta1 = float(beta1)
        self.beta2 = float(beta2)
        self.eps = float(eps)
        self.t = 0
        self.m = np.zeros(self.dim)
        self.v = np.zeros(self.dim)

    def step(self, grad: np.ndarray) -> np.ndarray:
        g = self._grad(grad)
        self.t += 1
        self.m = self.beta1 * self.m + (1.0 - self.beta1) * g
        self.v = self.beta2 * self.v + (1.0 - self.beta2) * (g * g)
        m_hat = self.m / (1.0 - self.beta1**self.t)
        v_hat = self.v / (1.0 - self.beta2**self.t)
        return self.lr * m_hat / (np.sqrt(v_hat) + self.eps)

    def state_dict(self) -> StateDict:
        return {
            "lr": self.lr,
            "beta1": self.beta1,
            "beta2": self.beta2,
            "eps": self.eps,
            "t": self.t,
            "m": self.m.copy(),
            "v": self.v.copy(),
        }

    def load_state_dict(self, state: Mapping[str, np.ndarray | int | float]) -> None:
        self._check_keys(state, {"lr", "beta1", "beta2", "eps", "t", "m", "v"})
        fresh = Adam(
            self.dim,
            lr=_float(state, "lr"),
            beta1=_float(state, "beta1"),
            beta2=_float(state, "beta2"),
            eps=_float(state, "eps"),
        )
        t = _int(state, "t")
        m, v = self._load_array(state, "m"), self._load_array(state, "v")
        if np.any(v < 0):
            raise ValueError("adam state 'v' has negative entries")
        self.lr, self.beta1, self.beta2, self.eps = fresh.lr, fresh.beta1, fresh.beta2, fresh.eps
        self.t, self.m, self.v = t, m, v


class SGD(Optimizer):
    name = "sgd"

    def __init__(self, dim: int, lr: float = 0.01, momentum: float = 0.0) -> None:
        super().__init__(dim, lr)
        if not 0.0 <= momentum < 1.0:
            raise ValueError(f"momentum must be in [0, 1), got {momentum}")
        self.momentum = float(momentum)
        self.t = 0
        self.buf = np.zeros(self.dim)

    def step(self, grad: np.ndarray) -> np.ndarray:
        g = self._grad(grad)
        self.t += 1
        if self.momentum == 0.0:
            return self.lr * g
        self.buf = self.momentum * self.buf + g
        return self.lr * self.buf

    def state_dict(self) -> StateDict:
        return {"lr": self.lr, "momentum": self.momentum, "t": self.t, "buf": self.buf.copy()}

    def load_state_dict(self, state: Mapping[str, np.ndarray | int | float]) -> None:
        self._check_keys(state, {"lr", "momentum", "t", "buf"})
        fresh = SGD(self.dim, lr=_float(state, "lr"), momentum=_float(state, "momentum"))
        t = _int(state, "t")
        buf = self._load_array(state, "buf")
        self.lr, self.momentum, self.t, self.buf = fresh.lr, fresh.momentum, t, buf


def make_optimizer(name: str, dim: int, lr: float, **options: float) -> Optimizer:
    """An optimizer by name (one of OPTIMIZERS); `options` are its other hyper-parameters."""
    if name == "adam":
        return Adam(dim, lr=lr, **options)
    if name == "sgd":
        return SGD(dim, lr=lr, **options)
    raise ValueError(f"unknown optimizer {name!r}; expected one of {OPTIMIZERS}")


def _check_positive(label: str, value: float) -> None:
    if not (np.isfinite(value) and value > 0):
        raise ValueError(f"{label} must be finite and > 0, got {value}")


def _float(state: Mapping[str, object], key: str) -> float:
    value = state[key]
    if not isinstance(value, float):
        raise ValueError(f"optimizer state {key!r} must be a float, got {value!r}")
    return value


def _int(state: Mapping[str, object], key: str) -> int:
    value = state[key]
    if not isinstance(value, int) or isinstance(value, bool) or value < 0:
        raise ValueError(f"optimizer state {key!r} must be a non-negative int, got {value!r}")
    return value
