"""Running observation statistics, their deltas, and observation normalization (paper appendix A.2).

"Following the practice of ES, we maintained running statistics about the observations encountered
by any policy during training and used them to standardize each observation ... After
standardization, each element of the observation vector was clipped to be on the interval [-5, 5]."

Workers accumulate the observations they see in a :class:`RunningStat` (count, mean and M2, the sum
of squared deviations from the mean), send it every few seconds as a *delta* and start a new one;
the learner merges deltas into its running total with the pairwise formula of Chan, Golub & LeVeque
(1979), which is exact (up to rounding) in any order and grouping, and broadcasts mean and std with
θ. The std is floored at :data:`STD_FLOOR` so a feature that barely varies is not blown up (ES
floors the variance at 1e-2 instead, i.e. the std at 0.1).
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

from dfd.protocol.errors import (
    INT64_MAX,
    ProtocolError,
    require_bytes,
    require_int,
    unpack_strict,
)
from dfd.protocol.policy import MAX_OBS_DIM

__all__ = [
    "STD_FLOOR",
    "RunningStat",
    "decode_obs_delta",
    "encode_obs_delta",
    "max_obs_delta_bytes",
    "normalize",
]

STD_FLOOR = 1e-2
_LE_F8 = np.dtype("<f8")


class RunningStat:
    """count, mean and M2 of the observations pushed so far, per dimension, in float64.

    Rows with a NaN or infinite entry are skipped and counted in :attr:`nonfinite_rows` (a local
    counter, not part of a delta): one diverged simulation must not poison the run's statistics.
    """

    __slots__ = ("_count", "_m2", "_mean", "nonfinite_rows")

    def __init__(self, dim: int) -> None:
        dim = require_int(dim, "observation dim", 1, MAX_OBS_DIM)
        self._count = 0
        self._mean = np.zeros(dim)
        self._m2 = np.zeros(dim)
        self.nonfinite_rows = 0

    @classmethod
    def from_moments(cls, count: Any, mean: Any, m2: Any) -> RunningStat:
        """A stat holding the given moments (e.g. restored from a checkpoint); validated.

        ``count`` may be a float holding an integer (as some checkpoint formats store it).
        """
        if isinstance(count, (float, np.floating)) and float(count).is_integer():
            count = int(count)
        count = require_int(count, "count", 0, INT64_MAX)
        mean_d = np.array(mean, dtype=np.float64)
        m2_d = np.array(m2, dtype=np.float64)
        if mean_d.ndim != 1 or mean_d.shape != m2_d.shape:
            raise ProtocolError(
                f"mean and M2 must be 1-D of the same length, got {mean_d.shape} and {m2_d.shape}"
            )
        if not (np.isfinite(mean_d).all() and np.isfinite(m2_d).all()):
            raise ProtocolError("mean and M2 must be finite")
        if (m2_d < 0).any():
            raise ProtocolError("M2 must be >= 0")
        if count == 0 and (mean_d.any() or m2_d.any()):
            raise ProtocolError("an empty stat (count 0) must have zero mean and M2")
        stat = cls(mean_d.shape[0])
        stat._count, stat._mean, stat._m2 = count, mean_d, m2_d
        return stat

    @property
    def dim(self) -> int:
        return int(self._mean.shape[0])

    @property
    def count(self) -> int:
        return self._count

    @property
    def mean(self) -> np.ndarray:
        """(dim,) float64 mean (zeros while empty)."""
        return self._mean.copy()

    @property
    def m2(self) -> np.ndarray:
        """(dim,) float64 sum of squared deviations from the mean."""
        return self._m2.copy()

    @property
    def var(self) -> np.ndarray:
        """Population variance M2 / count, like ``np.var``; ones while empty."""
        if self._count == 0:
            return np.ones(self.dim)
        return self._m2 / self._count

    @property
    def std(self) -> np.ndarray:
        """sqrt(var), floored at :data:`STD_FLOOR`."""
        return np.maximum(np.sqrt(self.var), STD_FLOOR)

    def copy(self) -> RunningStat:
        return RunningStat.from_moments(self._count, self._mean, self._m2)

    def push(self, x_d: np.ndarray) -> None:
        """Add one observation."""
        self.push_batch(np.asarray(x_d, dtype=np.float64).reshape(1, -1))

    def push_batch(self, x_nd: np.ndarray) -> None:
        """Add n observations (an (n, dim) array; n may be 0)."""
        x = np.asarray(x_nd, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.dim:
            raise ProtocolError(f"observations must have shape (n, {self.dim}), got {x.shape}")
        finite = np.isfinite(x).all(axis=1)
        if not finite.all():
            self.nonfinite_rows += int((~finite).sum())
            x = x[finite]
        n = x.shape[0]
        if n == 0:
            return
        mean = x.mean(axis=0)
        self._merge(n, mean, np.square(x - mean).sum(axis=0))

    def merge(self, other: RunningStat) -> None:
        """Add everything ``other`` has seen (Chan et al.'s pairwise update), in place."""
        if not isinstance(other, RunningStat) or other.dim != self.dim:
            raise ProtocolError(f"can only merge a RunningStat of dim {self.dim}")
        if other._count:
            self._merge(other._count, other._mean, other._m2)

    def _merge(self, n_b: int, mean_b: np.ndarray, m2_b: np.ndarray) -> None:
        n_a = self._count
        if n_a + n_b > INT64_MAX:
            raise ProtocolError("observation count overflows int64")
        if n_a == 0:
            self._count, self._mean, self._m2 = n_b, mean_b.copy(), m2_b.copy()
            return
        n = n_a + n_b
        delta = mean_b - self._mean
        self._mean = self._mean + delta * (n_b / n)
        self._m2 = self._m2 + m2_b + np.square(delta) * (n_a * n_b / n)
        self._count = n

    def delta_and_reset(self) -> RunningStat:
        """Everything pushed since the last call, as a new stat; this one starts over empty."""
        delta = RunningStat.from_moments(self._count, self._mean, self._m2)
        self._count, self._mean, self._m2 = 0, np.zeros(self.dim), np.zeros(self.dim)
        return delta

    def __repr__(self) -> str:
        return f"RunningStat(dim={self.dim}, count={self._count})"


def normalize(obs: np.ndarray, mean: np.ndarray, std: np.ndarray, clip: float = 5.0) -> np.ndarray:
    """clip((obs − mean) / std, −clip, clip) as float32 policy input, computed in float64."""
    x = np.asarray(obs, dtype=np.float64) - np.asarray(mean, dtype=np.float64)
    x /= np.asarray(std, dtype=np.float64)
    np.clip(x, -clip, clip, out=x)
    return x.astype(np.float32)


def max_obs_delta_bytes(obs_dim: int) -> int:
    """The largest valid encoded delta for ``obs_dim``."""
    return 2 * (8 * obs_dim + 5) + 16


def encode_obs_delta(stat: RunningStat) -> bytes:
    """msgpack ``[count, mean, M2]``, arrays as little-endian float64 bin; needs count >= 1."""
    if not isinstance(stat, RunningStat):
        raise ProtocolError(f"expected a RunningStat, got {type(stat).__name__}")
    if stat.count < 1:
        raise ProtocolError("an observation delta must hold at least one observation")
    mean = stat._mean.astype(_LE_F8).tobytes()
    m2 = stat._m2.astype(_LE_F8).tobytes()
    return msgpack.packb([stat.count, mean, m2], use_bin_type=True)


def decode_obs_delta(data: bytes, obs_dim: int) -> RunningStat:
    """Decode a delta for observations of ``obs_dim``; anything invalid raises ProtocolError."""
    obs_dim = require_int(obs_dim, "obs_dim", 1, MAX_OBS_DIM)
    buf = require_bytes(data, "observation delta", max_obs_delta_bytes(obs_dim))
    # Bins and strs up to the buffer size unpack, so a wrong length gets its own message.
    n = len(buf)
    obj = unpack_strict(buf, "observation delta", max_array_len=8, max_bin_len=n, max_str_len=n)
    if type(obj) is not list or len(obj) != 3:
        got = f"an array of {len(obj)}" if type(obj) is list else type(obj).__name__
        raise ProtocolError(f"observation delta: expected [count, mean, M2], got {got}")
    count, mean, m2 = obj
    if type(count) is not int:
        raise ProtocolError(f"observation delta: count must be an int, got {type(count).__name__}")
    count = require_int(count, "observation delta: count", 1, INT64_MAX)
    arrays = []
    for name, raw in (("mean", mean), ("M2", m2)):
        if type(raw) is not bytes or len(raw) != 8 * obs_dim:
            got = f"{len(raw)} bytes" if type(raw) is bytes else type(raw).__name__
            raise ProtocolError(
                f"observation delta: {name} must be {8 * obs_dim} bytes of float64 "
                f"(obs_dim {obs_dim}), got {got}"
            )
        arrays.append(np.frombuffer(raw, _LE_F8).astype(np.float64))
    try:
        return RunningStat.from_moments(count, arrays[0], arrays[1])
    except ProtocolError as e:
        raise ProtocolError(f"observation delta: {e}") from None
