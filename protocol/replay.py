"""Replayed θ updates: a worker recomputes θ_{u+1} from θ_u and the update's scalars, bit for bit.

A keyframe (:mod:`.codec`) costs about 3.5 bytes a parameter and a sign delta (:mod:`.delta`)
one bit, at the price of a lossy θ the learner has to adopt (error feedback makes it late, never
lost). Both send the *result* of an update. But the update itself is small: every estimator of
``learner/estimators.py`` (dfd, fd, es, ars) has the form g = (1/N) Σ_i w_i λ_i with
λ_i = σ s_i ε_i − ν_i, and all results of one older θ share one ν_k = θ_u − θ_{u_k}, so

    g = (Σ_i a_i ε_i − Σ_k b_k (θ_u − θ_{u_k})) / divisor

with ε_i = noise.get(offset_i, d), a_i = σ s_i w_i, b_k = Σ_{i ∈ k} w_i over the results of
θ_{u_k} and divisor N (es: w_i = F_i / σ²; ars: a_k = (r+_k − r−_k) / (b σ_R) on the kept
directions, no ν terms, divisor 1). A worker holds the noise table, θ_u and, having rebuilt them
itself, the θs of the last few updates; given (offset_i, a_i), (u_k, b_k), the divisor and the
optimizer's scalars it replays the update and arrives at the learner's very θ_{u+1}: no
quantization, no error feedback, 16 bytes a result instead of bits or bytes a parameter.

Bit-exactness across machines is the point, so :func:`apply_replay`, the one definition both
sides run, uses only operations IEEE 754 rounds correctly and numpy does not reorder: float32 →
float64 conversion, +, −, ×, ÷, ``np.sqrt`` and float64 → float32 rounding, each a separate
elementwise ufunc call (no fused multiply-add can form across calls), and no BLAS, no reduction,
no pow/exp/log. The sum runs in a fixed order: the rows i = 0, 1, ... each scaled by a_i (one
broadcast multiply per chunk of rows) and added one row at a time into a float64 accumulator, then
b_k (θ_u − θ_{u_k}) subtracted for k = 0, 1, ..., then one division by the divisor. Adam is
m ← β1 m + (1 − β1) g, v ← β2 v + (1 − β2) g², step = lr (m / bc1) / (√(v / bc2) + eps), the
operations of ``learner/optim.py``'s ``Adam.step`` in its order; the bias corrections
bc1 = 1 − β1^t and bc2 = 1 − β2^t travel as float64 from the learner, because libm's pow is not
correctly rounded everywhere. SGD (no momentum) is step = lr g. Then θ_{u+1} = float32(float64(θ_u)
+ step). Each replay carries the digest of the θ ‖ observation statistics it produces
(:func:`.codec.theta_digest`), so a difference anyway (a library built with ``-ffast-math`` that
turns on flush-to-zero for the whole process, a flipped bit) is detected and ends in a state
fetch, never in an unverified θ. :class:`ReplayFollower` is that rule as a state machine. The
digest covers θ, not the float64 moments: a change the float32 rounding of θ_{u+1} absorbs (the
lowest bit of a coefficient) leaves m and v an ulp off, which a later θ's digest reports if it
ever reaches θ.

On the learner the same function makes θ_{u+1}: it builds the replay from its estimate (the
float64 a_i, b_k it computed), applies it with ``verify=False``, adopts the result and seals the
replay with its digest (:meth:`ReplayDelta.sealed`). Its θ must come from this arithmetic, not
from ``Estimate.grad``: the estimators' float32 BLAS passes differ from :func:`linear_gradient`
by ~1e-7 of the gradient, which is a different θ_{u+1} in float32.

A replay references older θs and the Adam moments, so a worker that joins late, missed a replay
or sees a new learner incarnation needs a :class:`ReplayState` first: θ_u, the moments and the
window of older θs, which a keyframe alone does not give.

Wire forms, msgpack arrays::

    [4, incarnation, base_update, eval_quota, obs_clip, d, obs_dim, optimizer,
     scalars, offsets, coefs, group_updates, group_coefs, obs, digest]

    [5, incarnation, update, eval_quota, obs_clip, d, obs_dim, optimizer, t,
     theta, obs, window_updates, window_thetas, moments, digest]

``optimizer`` is 0 for adam, 1 for sgd. ``scalars`` is 7 little-endian float64: lr, beta1, beta2,
eps, bc1, bc2, divisor (the five Adam ones 0 for sgd). ``offsets`` (int64) and ``coefs``
(float64) hold one entry per result, ``group_updates`` (int64, strictly increasing, each at most
base_update) and ``group_coefs`` (float64) one per ν term; ``obs`` is the float32
``obs_mean ‖ obs_std`` in force from θ_{u+1} on, ``digest`` (8 bytes) that of θ_{u+1}; the
replay takes ``base_update`` u to u + 1. All arrays are little-endian bin. A state holds θ_u
(float32 ``theta``), its observation statistics, Adam's step count ``t`` (informational), the
float32 θ of each update in ``window_updates`` (int64, strictly increasing, all < u), one after
the other in ``window_thetas``, and for adam ``moments`` = float64 m ‖ v (empty for sgd);
``digest`` is BLAKE2b-128 over the header fields and every array (:func:`_state_digest`), so a
corrupted state is rejected whole. States go raw, not zlib'd: their bytes are float mantissas
(zlib takes ~13% off float32 θ, :mod:`.codec`), raw keeps the decoder's memory bounded by the
bytes received (no inflation to guard), and a state is fetched once per join or gap.

Size of a replay with N results, K ν terms and obs_dim observations: 16 N + 16 K + 8 obs_dim plus
a header of about 111 bytes (at a 63-bit incarnation). For Hopper-v5 (d = 5,318, obs_dim 11,
N = 40, K = 3) that is 887 bytes, 4.2% of the 21,272 bytes of raw float32 θ, as small as a sign
delta (887 bytes too at chunk 256, but lossy) and 1/20 of a keyframe (~18 kB). At d = 11,984,
obs_dim 105, N = 400, K = 8 it is 7,480 bytes, 15.6% of raw θ (a sign delta: 2,577 bytes). A
replay grows with the batch (16 N), a sign delta with the policy (≈ 0.14 d): replays are the
smaller while N ≲ d / 115, and exact always (``tests/protocol/test_replay.py`` bounds both sizes).
A worker's replay costs ~0.6 ms of CPU at the Hopper size, ~5 ms at the larger one.
"""

from __future__ import annotations

import hashlib
import struct
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from types import MappingProxyType
from typing import Any

import msgpack
import numpy as np

from dfd.protocol.codec import (
    INT64_MAX,
    MAX_EVAL_QUOTA,
    MAX_OBS_DIM,
    MAX_PARAMS,
    MAX_THETA_BYTES,
    THETA_DIGEST_BYTES,
    THETA_FORMAT,
    ThetaMessage,
    decode_theta,
    validate_obs_stats,
)
from dfd.protocol.delta import Outcome
from dfd.protocol.errors import (
    ProtocolError,
    require_bytes,
    require_float,
    require_int,
    unpack_strict,
)
from dfd.protocol.noise import MAX_TABLE_SIZE, NoiseTable

__all__ = [
    "MAX_REPLAY_BYTES",
    "MAX_REPLAY_GROUPS",
    "MAX_REPLAY_RESULTS",
    "MAX_STATE_BYTES",
    "MAX_WINDOW",
    "OPTIMIZERS",
    "REPLAY_FORMAT",
    "STATE_DIGEST_BYTES",
    "STATE_FORMAT",
    "MissingStateError",
    "Moments",
    "ReplayDelta",
    "ReplayFollower",
    "ReplayState",
    "adam_step",
    "apply_replay",
    "decode_replay",
    "decode_replay_stream",
    "decode_state",
    "encode_replay",
    "encode_state",
    "linear_gradient",
    "sgd_step",
]

REPLAY_FORMAT = 4
"""Version tag, the first element of every replayed update."""
STATE_FORMAT = 5
"""Version tag, the first element of every replay state."""
OPTIMIZERS = ("adam", "sgd")
"""The optimizers a replay can carry; the wire code is the index."""
MAX_REPLAY_RESULTS = 2**20
"""Most noise rows in one replay (N): 16 MiB of offsets and coefficients."""
MAX_REPLAY_GROUPS = 4096
"""Most ν terms in one replay (K): older θs one update may reference."""
MAX_WINDOW = 256
"""Most older θs in one state."""
STATE_DIGEST_BYTES = 16
MAX_REPLAY_BYTES = 16 * (MAX_REPLAY_RESULTS + MAX_REPLAY_GROUPS) + 8 * MAX_OBS_DIM + 1024
"""Largest accepted replay: every result and ν term, the observation arrays, header."""
MAX_STATE_BYTES = (
    4 * (MAX_PARAMS * (MAX_WINDOW + 1) + 2 * MAX_OBS_DIM) + 16 * MAX_PARAMS + 8 * MAX_WINDOW + 1024
)
"""Largest accepted state: θ, a full window and both moments at the largest d, header."""

Moments = tuple[np.ndarray, np.ndarray] | None
"""Adam's (m, v), float64 (d,) each; None for sgd."""

_LE_F32 = np.dtype("<f4")
_LE_F64 = np.dtype("<f8")
_LE_I64 = np.dtype("<i8")
_NUM_SCALARS = 7  # lr, beta1, beta2, eps, bc1, bc2, divisor
_CHUNK_ELEMENTS = 1 << 17
"""float64 elements of scaled noise rows formed at once (1 MiB, stays in a core's L2)."""


class MissingStateError(ProtocolError):
    """A replay needs what this side does not hold (an older θ, the Adam moments): a
    :class:`ReplayState` supplies it. ``update`` names the missing θ (None for the moments)."""

    def __init__(self, message: str, update: int | None = None) -> None:
        super().__init__(message)
        self.update = update


# ---------------------------------------------------------------------------- validation


def _read_only(arr: np.ndarray) -> np.ndarray:
    if arr.flags.writeable:
        arr = arr.copy()
        arr.flags.writeable = False
    return arr


def _as_array(value: Any, what: str) -> np.ndarray:
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError) as e:
        raise ProtocolError(f"{what} must be an array of numbers: {e}") from None
    if arr.ndim != 1:
        raise ProtocolError(f"{what} must be 1-D, got shape {arr.shape}")
    return arr


def _int64_vector(value: Any, what: str, max_len: int) -> np.ndarray:
    """``value`` as a read-only int64 (n,) array, n <= max_len; integers only."""
    arr = _as_array(value, what)
    if arr.shape[0] > max_len:
        raise ProtocolError(f"{what}: {arr.shape[0]} entries is over the limit of {max_len}")
    if arr.size == 0:
        return _read_only(np.zeros(0, np.int64))
    if arr.dtype.kind not in "iu":
        raise ProtocolError(f"{what} must be integers, got {arr.dtype}")
    if arr.dtype.kind == "u" and int(arr.max()) > INT64_MAX:
        raise ProtocolError(f"{what} has entries above int64's range")
    return _read_only(arr.astype(np.int64, copy=False))


def _float64_vector(value: Any, what: str, max_len: int) -> np.ndarray:
    """``value`` as a read-only finite float64 (n,) array, n <= max_len; floats only (a float32
    or float16 array widens exactly)."""
    arr = _as_array(value, what)
    if arr.shape[0] > max_len:
        raise ProtocolError(f"{what}: {arr.shape[0]} entries is over the limit of {max_len}")
    if arr.size == 0:
        return _read_only(np.zeros(0, np.float64))
    if arr.dtype.kind != "f" or arr.dtype.itemsize > 8:
        raise ProtocolError(f"{what} must be float64 (or narrower floats), got {arr.dtype}")
    out = arr.astype(np.float64, copy=False)
    if not np.isfinite(out).all():
        raise ProtocolError(f"{what} has non-finite entries (NaN or inf)")
    return _read_only(out)


def _theta32(value: Any, what: str, d: int | None = None) -> np.ndarray:
    if not isinstance(value, np.ndarray) or value.dtype != np.float32 or value.ndim != 1:
        got = f"{value.dtype} {value.shape}" if isinstance(value, np.ndarray) else type(value)
        raise ProtocolError(f"{what} must be a float32 vector, got {got}")
    if d is not None and value.shape[0] != d:
        raise ProtocolError(f"{what} has {value.shape[0]} entries, expected {d}")
    return value


def _optimizer(value: Any) -> str:
    if type(value) is not str or value not in OPTIMIZERS:
        raise ProtocolError(f"optimizer must be one of {OPTIMIZERS}, got {value!r}")
    return value


def _moments(m: Any, v: Any, d: int, what: str) -> tuple[np.ndarray, np.ndarray]:
    out = []
    for name, value in (("m", m), ("v", v)):
        if not isinstance(value, np.ndarray) or value.dtype != np.float64 or value.shape != (d,):
            got = f"{value.dtype} {value.shape}" if isinstance(value, np.ndarray) else type(value)
            raise ProtocolError(f"{what}: Adam's {name} must be float64 of shape ({d},), got {got}")
        if not np.isfinite(value).all():
            raise ProtocolError(f"{what}: Adam's {name} has non-finite entries")
        out.append(_read_only(value))
    if (out[1] < 0).any():
        raise ProtocolError(f"{what}: Adam's v has negative entries")
    return out[0], out[1]


# ---------------------------------------------------------------------------- the arithmetic


def _window_theta(window: Any, update: int, d: int) -> np.ndarray:
    """θ of ``update`` from a mapping (``dict``: None when absent) or the learner's ThetaWindow
    (KeyError when absent)."""
    try:
        theta = window.get(update)
    except KeyError:
        theta = None
    if theta is None:
        raise MissingStateError(
            f"replay: θ of update {update} is not in the window (a replay state supplies it)",
            update=update,
        )
    return _theta32(theta, f"window θ of update {update}", d)


def linear_gradient(
    theta_u: np.ndarray,
    window: Any,
    noise: NoiseTable,
    offsets: Any,
    coefs: Any,
    group_updates: Any,
    group_coefs: Any,
    divisor: float,
) -> np.ndarray:
    """g = (Σ_i a_i ε_i − Σ_k b_k (θ_u − θ_{u_k})) / divisor, float64 (d,), in the fixed order
    the module docstring gives, with ε_i = noise.get(offsets[i], d), a = ``coefs``,
    u = ``group_updates``, b = ``group_coefs``.

    ``window`` maps each u_k to its float32 θ (a ``dict`` or the learner's ThetaWindow; the
    caller includes θ_u itself if some u_k is u). A θ it lacks raises :class:`MissingStateError`
    naming the update; offsets outside the table, mismatched lengths or a divisor ≤ 0 raise
    ProtocolError. The result equals the BLAS form ``coefs @ ε − b @ ν`` up to summation order,
    and is the same bits on every machine."""
    theta_u = _theta32(theta_u, "theta_u")
    d = theta_u.shape[0]
    offsets = _int64_vector(offsets, "offsets", MAX_REPLAY_RESULTS)
    coefs = _float64_vector(coefs, "coefs", MAX_REPLAY_RESULTS)
    group_updates = _int64_vector(group_updates, "group_updates", MAX_REPLAY_GROUPS)
    group_coefs = _float64_vector(group_coefs, "group_coefs", MAX_REPLAY_GROUPS)
    divisor = require_float(divisor, "divisor", positive=True)
    n, k = offsets.shape[0], group_updates.shape[0]
    if coefs.shape[0] != n:
        raise ProtocolError(f"{n} offsets but {coefs.shape[0]} coefs")
    if group_coefs.shape[0] != k:
        raise ProtocolError(f"{k} group_updates but {group_coefs.shape[0]} group_coefs")
    bad = np.flatnonzero((offsets < 0) | (offsets > noise.size - d))
    if bad.size:
        raise ProtocolError(
            f"noise offset {int(offsets[bad[0]])} with dim {d} is outside a table of "
            f"{noise.size} entries"
        )
    # Every θ looked up before any arithmetic: a missing one is reported, not half-used.
    thetas_k = [_window_theta(window, int(u), d) for u in group_updates.tolist()]

    data = getattr(noise, "data", None)
    table = data if isinstance(data, np.ndarray) and data.shape == (noise.size,) else None
    acc = np.zeros(d, np.float64)
    rows = max(1, min(n, _CHUNK_ELEMENTS // d))
    scaled = np.empty((rows, d), np.float64)
    for start in range(0, n, rows):
        stop = min(n, start + rows)
        chunk = scaled[: stop - start]
        for j, o in enumerate(offsets[start:stop].tolist()):
            chunk[j] = table[o : o + d] if table is not None else noise.get(o, d)  # exact widening
        np.multiply(chunk, coefs[start:stop, None], out=chunk)
        for j in range(stop - start):
            np.add(acc, chunk[j], out=acc)
    if k:
        theta_u64 = theta_u.astype(np.float64)
        nu = np.empty(d, np.float64)
        for theta_k, b_k in zip(thetas_k, group_coefs.tolist(), strict=True):
            np.subtract(theta_u64, theta_k.astype(np.float64), out=nu)
            np.multiply(nu, b_k, out=nu)
            np.subtract(acc, nu, out=acc)
    np.divide(acc, divisor, out=acc)
    return acc


def adam_step(
    grad: np.ndarray,
    m: np.ndarray,
    v: np.ndarray,
    *,
    lr: float,
    beta1: float,
    beta2: float,
    eps: float,
    bc1: float,
    bc2: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(step, m_new, v_new) of one Adam ascent step, float64: m = β1 m + (1 − β1) g,
    v = β2 v + (1 − β2) (g g), step = lr (m / bc1) / (√(v / bc2) + eps), one ufunc per operation
    in that order — the same bits as ``dfd.learner.optim.Adam.step`` when bc1 = 1.0 - beta1**t
    and bc2 = 1.0 - beta2**t. The inputs are not modified."""
    g = np.asarray(grad, np.float64)
    m_new = np.multiply(beta1, m)
    np.add(m_new, np.multiply(1.0 - beta1, g), out=m_new)
    gg = np.multiply(g, g)
    np.multiply(1.0 - beta2, gg, out=gg)
    v_new = np.multiply(beta2, v)
    np.add(v_new, gg, out=v_new)
    step = np.divide(m_new, bc1)
    np.multiply(lr, step, out=step)
    denom = np.divide(v_new, bc2)
    np.sqrt(denom, out=denom)
    np.add(denom, eps, out=denom)
    np.divide(step, denom, out=step)
    return step, m_new, v_new


def sgd_step(grad: np.ndarray, *, lr: float) -> np.ndarray:
    """lr g, float64: ``dfd.learner.optim.SGD.step`` without momentum."""
    return np.multiply(lr, np.asarray(grad, np.float64))


# ---------------------------------------------------------------------------- the replay


def _empty_i64() -> np.ndarray:
    return _read_only(np.zeros(0, np.int64))


def _empty_f64() -> np.ndarray:
    return _read_only(np.zeros(0, np.float64))


@dataclass(frozen=True, eq=False)
class ReplayDelta:
    """The scalars of the update that takes θ_{base_update} to θ_{base_update + 1}; invalid fields
    raise ProtocolError. ``digest`` is None only on the learner, between building the replay and
    sealing it with the digest of what :func:`apply_replay` produced (:meth:`sealed`); such a
    replay is not encodable and never verifies."""

    incarnation: int
    base_update: int
    """u: the replay applies to θ_u and produces θ_{u+1}."""
    num_params: int
    obs_mean: np.ndarray
    """float32 (obs_dim,): the statistics in force from θ_{u+1} on."""
    obs_std: np.ndarray
    obs_clip: float
    optimizer: str
    """"adam" or "sgd" (one of OPTIMIZERS)."""
    lr: float
    divisor: float
    """float64 > 0: N for dfd/fd/es, 1 for ars."""
    offsets: np.ndarray
    """int64 (n,): the noise offset of each ε_i, in summation order."""
    coefs: np.ndarray
    """float64 (n,): a_i, σ s_i w_i with the sign and weight folded in."""
    group_updates: np.ndarray = field(default_factory=_empty_i64)
    """int64 (k,), strictly increasing, each <= base_update: the u_k of the ν terms."""
    group_coefs: np.ndarray = field(default_factory=_empty_f64)
    """float64 (k,): b_k, Σ_{i ∈ k} w_i."""
    beta1: float = 0.0
    beta2: float = 0.0
    eps: float = 0.0
    bc1: float = 0.0
    """1 − β1^t, computed by the learner (adam; 0 for sgd)."""
    bc2: float = 0.0
    """1 − β2^t, computed by the learner (adam; 0 for sgd)."""
    eval_quota: int = 0
    digest: bytes | None = None
    """:func:`.codec.theta_digest` of θ_{u+1} and the observation statistics above."""

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "incarnation", require_int(self.incarnation, "incarnation", 0, INT64_MAX))
        set_(self, "base_update", require_int(self.base_update, "base_update", 0, INT64_MAX - 1))
        set_(self, "eval_quota", require_int(self.eval_quota, "eval_quota", 0, MAX_EVAL_QUOTA))
        set_(self, "obs_clip", require_float(self.obs_clip, "obs_clip", positive=True))
        d = require_int(self.num_params, "d", 1, MAX_PARAMS)
        set_(self, "num_params", d)
        mean, std = validate_obs_stats(self.obs_mean, self.obs_std)
        set_(self, "obs_mean", _read_only(mean))
        set_(self, "obs_std", _read_only(std))
        opt = _optimizer(self.optimizer)
        set_(self, "lr", require_float(self.lr, "lr", positive=True))
        set_(self, "divisor", require_float(self.divisor, "divisor", positive=True))
        adam = ("beta1", "beta2", "eps", "bc1", "bc2")
        for name in adam:
            set_(self, name, require_float(getattr(self, name), name))
        if opt == "adam":
            for name in ("beta1", "beta2"):
                if not 0.0 <= getattr(self, name) < 1.0:
                    raise ProtocolError(f"{name} must be in [0, 1), got {getattr(self, name)}")
            if not self.eps > 0.0:
                raise ProtocolError(f"eps must be > 0, got {self.eps}")
            for name in ("bc1", "bc2"):
                if not 0.0 < getattr(self, name) <= 1.0:
                    raise ProtocolError(f"{name} must be in (0, 1], got {getattr(self, name)}")
        elif any(getattr(self, name) != 0.0 for name in adam):
            raise ProtocolError(f"sgd: {', '.join(adam)} must all be 0")
        offsets = _int64_vector(self.offsets, "offsets", MAX_REPLAY_RESULTS)
        coefs = _float64_vector(self.coefs, "coefs", MAX_REPLAY_RESULTS)
        if coefs.shape != offsets.shape:
            raise ProtocolError(f"{offsets.shape[0]} offsets but {coefs.shape[0]} coefs")
        if ((offsets < 0) | (offsets > MAX_TABLE_SIZE - d)).any():
            raise ProtocolError(f"offsets must be in [0, {MAX_TABLE_SIZE} - d]")
        groups = _int64_vector(self.group_updates, "group_updates", MAX_REPLAY_GROUPS)
        group_coefs = _float64_vector(self.group_coefs, "group_coefs", MAX_REPLAY_GROUPS)
        if group_coefs.shape != groups.shape:
            raise ProtocolError(
                f"{groups.shape[0]} group_updates but {group_coefs.shape[0]} group_coefs"
            )
        if groups.size and not (
            groups[0] >= 0 and groups[-1] <= self.base_update and (np.diff(groups) > 0).all()
        ):
            raise ProtocolError(
                f"group_updates must be strictly increasing in [0, base_update={self.base_update}]"
            )
        set_(self, "offsets", offsets)
        set_(self, "coefs", coefs)
        set_(self, "group_updates", groups)
        set_(self, "group_coefs", group_coefs)
        if self.digest is not None and (
            type(self.digest) is not bytes or len(self.digest) != THETA_DIGEST_BYTES
        ):
            raise ProtocolError(f"digest must be {THETA_DIGEST_BYTES} bytes")

    @property
    def update(self) -> int:
        """The update number of the θ this replay produces."""
        return self.base_update + 1

    @property
    def obs_dim(self) -> int:
        return int(self.obs_mean.shape[0])

    @property
    def num_results(self) -> int:
        return int(self.offsets.shape[0])

    @property
    def num_groups(self) -> int:
        return int(self.group_updates.shape[0])

    def sealed(self, digest: bytes) -> ReplayDelta:
        """This replay with ``digest``, the digest of the θ_{u+1} it produces (learner side)."""
        return replace(self, digest=digest)


def apply_replay(
    theta_msg: ThetaMessage,
    delta: ReplayDelta,
    window: Any,
    moments: Moments,
    noise: NoiseTable,
    *,
    verify: bool = True,
) -> tuple[ThetaMessage, Moments]:
    """(θ_{u+1}, its moments) from θ_u: the one definition of the arithmetic, for the learner and
    the follower alike.

    ``window`` maps older updates to their float32 θ (a ``dict`` or the learner's ThetaWindow);
    a ν term of u_k = u uses θ_u itself. ``moments`` is Adam's (m, v) before the step (None for
    sgd; the result's is None for sgd). With ``verify`` the digest must be the learner's; the
    learner passes ``verify=False`` on the unsealed replay, then seals it with the result's
    digest. A missing θ or missing moments raise :class:`MissingStateError`; a replay that does
    not fit θ_u, an offset outside ``noise``, a non-finite result or a digest mismatch raise
    ProtocolError. Nothing passed in is modified."""
    if (theta_msg.incarnation, theta_msg.update) != (delta.incarnation, delta.base_update):
        raise ProtocolError(
            f"replay for ({delta.incarnation}, {delta.base_update}) applied to "
            f"({theta_msg.incarnation}, {theta_msg.update})"
        )
    d = delta.num_params
    if theta_msg.num_params != d or theta_msg.obs_dim != delta.obs_dim:
        raise ProtocolError(
            f"replay for d={d}, obs_dim={delta.obs_dim} applied to "
            f"d={theta_msg.num_params}, obs_dim={theta_msg.obs_dim}"
        )
    if verify and delta.digest is None:
        raise ProtocolError("replay: unsealed (no digest): nothing to verify the result against")
    if delta.optimizer == "adam":
        if moments is None:
            raise MissingStateError("replay: an Adam step needs the moments (m, v)")
        m, v = _moments(moments[0], moments[1], d, "replay")
    theta_u = theta_msg.theta
    u = theta_msg.update
    lookup = {
        uk: theta_u if uk == u else _window_theta(window, uk, d)
        for uk in delta.group_updates.tolist()
    }
    with np.errstate(over="ignore", invalid="ignore"):
        grad = linear_gradient(
            theta_u,
            lookup,
            noise,
            delta.offsets,
            delta.coefs,
            delta.group_updates,
            delta.group_coefs,
            delta.divisor,
        )
        if not np.isfinite(grad).all():
            raise ProtocolError("replay: the gradient has non-finite entries")
        new_moments: Moments = None
        if delta.optimizer == "adam":
            step, m_new, v_new = adam_step(
                grad,
                m,
                v,
                lr=delta.lr,
                beta1=delta.beta1,
                beta2=delta.beta2,
                eps=delta.eps,
                bc1=delta.bc1,
                bc2=delta.bc2,
            )
            if not (np.isfinite(m_new).all() and np.isfinite(v_new).all()):
                raise ProtocolError("replay: Adam's moments have non-finite entries")
            m_new.flags.writeable = v_new.flags.writeable = False
            new_moments = (m_new, v_new)
        else:
            step = sgd_step(grad, lr=delta.lr)
        theta64 = theta_u.astype(np.float64)
        np.add(theta64, step, out=theta64)
        theta = theta64.astype(np.float32)
    if not np.isfinite(theta).all():
        raise ProtocolError("replay: the reconstructed θ has non-finite entries")
    theta.flags.writeable = False
    out = ThetaMessage(
        incarnation=delta.incarnation,
        update=delta.update,
        theta=theta,
        obs_mean=delta.obs_mean,
        obs_std=delta.obs_std,
        obs_clip=delta.obs_clip,
        eval_quota=delta.eval_quota,
    )
    if verify and out.digest != delta.digest:
        assert delta.digest is not None
        raise ProtocolError(
            f"replay to update {delta.update}: the reconstruction's digest "
            f"{out.digest.hex()} is not the learner's {delta.digest.hex()}"
        )
    return out, new_moments


def _le_bytes(arr: np.ndarray, dtype: np.dtype) -> bytes:
    return np.ascontiguousarray(arr, dtype=dtype).tobytes()


def encode_replay(delta: ReplayDelta) -> bytes:
    """The wire form of a sealed ``delta``."""
    if not isinstance(delta, ReplayDelta):
        raise ProtocolError(f"expected a ReplayDelta, got {type(delta).__name__}")
    if delta.digest is None:
        raise ProtocolError("replay: unsealed (no digest); seal it with the θ it produces")
    scalars = [delta.lr, delta.beta1, delta.beta2, delta.eps, delta.bc1, delta.bc2, delta.divisor]
    fields = [
        REPLAY_FORMAT,
        delta.incarnation,
        delta.base_update,
        delta.eval_quota,
        delta.obs_clip,
        delta.num_params,
        delta.obs_dim,
        OPTIMIZERS.index(delta.optimizer),
        _le_bytes(np.array(scalars), _LE_F64),
        _le_bytes(delta.offsets, _LE_I64),
        _le_bytes(delta.coefs, _LE_F64),
        _le_bytes(delta.group_updates, _LE_I64),
        _le_bytes(delta.group_coefs, _LE_F64),
        _le_bytes(np.concatenate([delta.obs_mean, delta.obs_std]), _LE_F32),
        delta.digest,
    ]
    return msgpack.packb(fields, use_bin_type=True)


def _array(raw: Any, dtype: np.dtype, what: str, *, n: int | None = None, max_n: int = 0) -> Any:
    """A read-only native array from a bin of exactly ``n`` (or at most ``max_n``) items."""
    size = dtype.itemsize
    if type(raw) is not bytes:
        raise ProtocolError(f"{what} must be bin, got {type(raw).__name__}")
    if n is not None and len(raw) != size * n:
        raise ProtocolError(f"{what} must be {size * n} bytes, got {len(raw)}")
    if n is None and (len(raw) % size or len(raw) > size * max_n):
        raise ProtocolError(
            f"{what} must be a multiple of {size} bytes, at most {size * max_n}, got {len(raw)}"
        )
    out = np.frombuffer(raw, dtype).astype(dtype.newbyteorder("="), copy=False)
    out.flags.writeable = False
    return out


def _decode_header(obj: Any, what: str, fmt: int, nfields: int) -> list:
    if type(obj) is list and obj and type(obj[0]) is int and obj[0] != fmt:
        raise ProtocolError(f"{what}: format {obj[0]!r} is not supported (this build reads {fmt})")
    if type(obj) is not list or len(obj) != nfields:
        got = f"an array of {len(obj)}" if type(obj) is list else type(obj).__name__
        raise ProtocolError(f"{what}: expected an array of {nfields} fields, got {got}")
    if type(obj[0]) is not int:
        raise ProtocolError(f"{what}: format {obj[0]!r} is not supported (this build reads {fmt})")
    return obj


def _decode_optimizer(code: Any, what: str) -> str:
    return OPTIMIZERS[require_int(code, f"{what}: optimizer", 0, len(OPTIMIZERS) - 1)]


def decode_replay(data: bytes, max_bytes: int = MAX_REPLAY_BYTES) -> ReplayDelta:
    """Decode a replay of at most ``max_bytes``; anything invalid raises ProtocolError."""
    what = "replay"
    buf = require_bytes(data, what, max_bytes)
    obj = unpack_strict(buf, what, max_array_len=16, max_bin_len=len(buf), max_str_len=len(buf))
    fields = _decode_header(obj, what, REPLAY_FORMAT, 15)
    _, inc, base, quota, clip, d, obs_dim, opt, scalars = fields[:9]
    offsets, coefs, groups, gcoefs, obs, dig = fields[9:]
    d = require_int(d, f"{what}: d", 1, MAX_PARAMS)
    obs_dim = require_int(obs_dim, f"{what}: obs_dim", 1, MAX_OBS_DIM)
    optimizer = _decode_optimizer(opt, what)
    if type(dig) is not bytes or len(dig) != THETA_DIGEST_BYTES:
        raise ProtocolError(f"{what}: digest must be {THETA_DIGEST_BYTES} bytes of bin")
    s = _array(scalars, _LE_F64, f"{what}: scalars", n=_NUM_SCALARS).tolist()
    off = _array(offsets, _LE_I64, f"{what}: offsets", max_n=MAX_REPLAY_RESULTS)
    obs_f = _array(obs, _LE_F32, f"{what}: obs", n=2 * obs_dim)
    try:
        return ReplayDelta(
            incarnation=inc,
            base_update=base,
            num_params=d,
            obs_mean=obs_f[:obs_dim],
            obs_std=obs_f[obs_dim:],
            obs_clip=clip,
            optimizer=optimizer,
            lr=s[0],
            beta1=s[1],
            beta2=s[2],
            eps=s[3],
            bc1=s[4],
            bc2=s[5],
            divisor=s[6],
            offsets=off,
            coefs=_array(coefs, _LE_F64, "coefs", n=off.shape[0]),
            group_updates=_array(groups, _LE_I64, "group_updates", max_n=MAX_REPLAY_GROUPS),
            group_coefs=_array(gcoefs, _LE_F64, "group_coefs", max_n=MAX_REPLAY_GROUPS),
            digest=dig,
            eval_quota=quota,
        )
    except ProtocolError as e:
        raise ProtocolError(f"{what}: {e}") from None


# ---------------------------------------------------------------------------- the state


@dataclass(frozen=True, eq=False)
class ReplayState:
    """What a worker needs to follow replays from θ_u: θ_u itself, the optimizer's moments and
    the older θs later replays may reference; invalid fields raise ProtocolError."""

    message: ThetaMessage
    """θ_u with its observation statistics, clip and evaluation quota, as a keyframe holds it."""
    optimizer: str
    m: np.ndarray | None = None
    """Adam's first moment after update u, float64 (d,); None for sgd."""
    v: np.ndarray | None = None
    """Adam's second moment after update u, float64 (d,), >= 0; None for sgd."""
    t: int = 0
    """Adam's step count (informational: replays carry their bias corrections)."""
    window: Mapping[int, np.ndarray] = field(default_factory=dict)
    """update → float32 θ of older updates (each < u), at most MAX_WINDOW; a mapping or an
    iterable of (update, θ) pairs (the learner's ThetaWindow) is accepted, stored read-only in
    increasing update order."""

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        msg = self.message
        if not isinstance(msg, ThetaMessage):
            raise ProtocolError(f"message must be a ThetaMessage, got {type(msg).__name__}")
        d = msg.num_params
        opt = _optimizer(self.optimizer)
        if opt == "adam":
            m, v = _moments(self.m, self.v, d, "state")
            set_(self, "m", m)
            set_(self, "v", v)
        elif self.m is not None or self.v is not None:
            raise ProtocolError("state: sgd has no moments (m and v must be None)")
        set_(self, "t", require_int(self.t, "t", 0, INT64_MAX))
        try:
            pairs = list(
                self.window.items() if isinstance(self.window, Mapping) else iter(self.window)
            )
        except (TypeError, ValueError) as e:
            raise ProtocolError(f"window must map updates to θs: {e}") from None
        if len(pairs) > MAX_WINDOW:
            raise ProtocolError(f"window: {len(pairs)} θs is over the limit of {MAX_WINDOW}")
        window: dict[int, np.ndarray] = {}
        for pair in pairs:
            if type(pair) is not tuple or len(pair) != 2:
                raise ProtocolError("window must map updates to θs")
            u = require_int(pair[0], "window update", 0, msg.update - 1)
            if u in window:
                raise ProtocolError(f"window: update {u} appears twice")
            theta = _theta32(pair[1], f"window θ of update {u}", d)
            if not np.isfinite(theta).all():
                raise ProtocolError(f"window θ of update {u} has non-finite entries")
            window[u] = _read_only(theta)
        set_(self, "window", MappingProxyType(dict(sorted(window.items()))))

    @property
    def incarnation(self) -> int:
        return self.message.incarnation

    @property
    def update(self) -> int:
        return self.message.update

    @property
    def num_params(self) -> int:
        return self.message.num_params

    @property
    def moments(self) -> Moments:
        return None if self.m is None or self.v is None else (self.m, self.v)


_STATE_HEADER = struct.Struct("<qqqqdqqqq")


def _state_digest(header: tuple, blobs: Iterable[bytes]) -> bytes:
    """BLAKE2b-128 of the packed header (format, incarnation, update, eval_quota, obs_clip, d,
    obs_dim, optimizer, t) and each array's bytes, each preceded by its length."""
    h = hashlib.blake2b(_STATE_HEADER.pack(*header), digest_size=STATE_DIGEST_BYTES)
    for blob in blobs:
        h.update(struct.pack("<q", len(blob)))
        h.update(blob)
    return h.digest()


def encode_state(state: ReplayState) -> bytes:
    """The wire form of ``state`` (raw arrays, see the module docstring)."""
    if not isinstance(state, ReplayState):
        raise ProtocolError(f"expected a ReplayState, got {type(state).__name__}")
    msg = state.message
    ups = list(state.window)
    header = (
        STATE_FORMAT,
        msg.incarnation,
        msg.update,
        msg.eval_quota,
        msg.obs_clip,
        msg.num_params,
        msg.obs_dim,
        OPTIMIZERS.index(state.optimizer),
        state.t,
    )
    thetas = np.stack([state.window[u] for u in ups]) if ups else np.zeros(0, np.float32)
    moments = np.concatenate([state.m, state.v]) if state.m is not None else np.zeros(0)
    assert state.m is None or state.v is not None
    blobs = [
        _le_bytes(msg.theta, _LE_F32),
        _le_bytes(np.concatenate([msg.obs_mean, msg.obs_std]), _LE_F32),
        _le_bytes(np.array(ups, np.int64), _LE_I64),
        _le_bytes(thetas, _LE_F32),
        _le_bytes(moments, _LE_F64),
    ]
    return msgpack.packb([*header, *blobs, _state_digest(header, blobs)], use_bin_type=True)


def decode_state(data: bytes, max_bytes: int = MAX_STATE_BYTES) -> ReplayState:
    """Decode a state of at most ``max_bytes``; anything invalid raises ProtocolError."""
    what = "replay state"
    buf = require_bytes(data, what, max_bytes)
    obj = unpack_strict(buf, what, max_array_len=16, max_bin_len=len(buf), max_str_len=len(buf))
    fields = _decode_header(obj, what, STATE_FORMAT, 15)
    header, blobs, digest = tuple(fields[:9]), fields[9:14], fields[14]
    _, inc, update, quota, clip, d, obs_dim, opt, t = header
    for name, value in (
        ("incarnation", inc),
        ("update", update),
        ("eval_quota", quota),
        ("t", t),
    ):
        require_int(value, f"{what}: {name}", 0, INT64_MAX)
    d = require_int(d, f"{what}: d", 1, MAX_PARAMS)
    obs_dim = require_int(obs_dim, f"{what}: obs_dim", 1, MAX_OBS_DIM)
    optimizer = _decode_optimizer(opt, what)
    clip = require_float(clip, f"{what}: obs_clip", positive=True)
    if any(type(b) is not bytes for b in blobs):
        raise ProtocolError(f"{what}: theta, obs, window and moments must be bin")
    if type(digest) is not bytes or len(digest) != STATE_DIGEST_BYTES:
        raise ProtocolError(f"{what}: digest must be {STATE_DIGEST_BYTES} bytes of bin")
    if _state_digest((*header[:4], clip, *header[5:]), blobs) != digest:
        raise ProtocolError(f"{what}: digest does not match the contents (corrupted)")
    theta_b, obs_b, ups_b, thetas_b, moments_b = blobs
    theta = _array(theta_b, _LE_F32, f"{what}: theta", n=d)
    obs_f = _array(obs_b, _LE_F32, f"{what}: obs", n=2 * obs_dim)
    ups = _array(ups_b, _LE_I64, f"{what}: window_updates", max_n=MAX_WINDOW)
    thetas = _array(thetas_b, _LE_F32, f"{what}: window_thetas", n=d * ups.shape[0])
    moments = _array(moments_b, _LE_F64, f"{what}: moments", n=2 * d if optimizer == "adam" else 0)
    if ups.size > 1 and not (np.diff(ups) > 0).all():
        raise ProtocolError(f"{what}: window_updates must be strictly increasing")
    thetas = thetas.reshape(ups.shape[0], d)
    try:
        msg = ThetaMessage(
            incarnation=inc,
            update=update,
            theta=theta,
            obs_mean=obs_f[:obs_dim],
            obs_std=obs_f[obs_dim:],
            obs_clip=clip,
            eval_quota=quota,
        )
        return ReplayState(
            message=msg,
            optimizer=optimizer,
            m=moments[:d] if optimizer == "adam" else None,
            v=moments[d:] if optimizer == "adam" else None,
            t=t,
            window={u: thetas[j] for j, u in enumerate(ups.tolist())},
        )
    except ProtocolError as e:
        raise ProtocolError(f"{what}: {e}") from None


def _peek_format(buf: bytes) -> int | None:
    """The version tag of a msgpack fixarray whose first element is a positive fixint."""
    if len(buf) >= 2 and 0x90 <= buf[0] <= 0x9F and buf[1] <= 0x7F:
        return buf[1]
    return None


def decode_replay_stream(data: bytes) -> ThetaMessage | ReplayDelta | ReplayState:
    """Decode what arrives on a replayed θ key: a keyframe, a replay or a state (told apart by
    the version tag)."""
    buf = require_bytes(data, "θ message", max(MAX_REPLAY_BYTES, MAX_STATE_BYTES, MAX_THETA_BYTES))
    fmt = _peek_format(buf)
    if fmt == REPLAY_FORMAT:
        return decode_replay(buf)
    if fmt == STATE_FORMAT:
        return decode_state(buf)
    if fmt == THETA_FORMAT:
        return decode_theta(buf)
    obj = unpack_strict(buf, "θ message", max_array_len=16, max_bin_len=len(buf))
    head = obj[0] if type(obj) is list and obj else obj
    raise ProtocolError(
        f"θ message: format {head!r} is neither a keyframe ({THETA_FORMAT}), a replay "
        f"({REPLAY_FORMAT}) nor a replay state ({STATE_FORMAT})"
    )


# ---------------------------------------------------------------------------- the follower


class ReplayFollower:
    """A worker's θ under replay: verified states, keyframes and the replays that follow them.

    ``current`` only ever holds a θ whose digest matched (or that a state or keyframe brought).
    Replaying needs the Adam moments and the θs of the last ``window`` updates (the current one
    included: the learner's max_staleness + 1 covers every result it accepts), which only a
    :class:`ReplayState` or a replay applied here provides. A keyframe makes its θ current at once
    but cannot be replayed from, so it sets ``state_wanted``. So do a replay that does not follow
    the current θ (a gap in update numbers, a new learner incarnation; counted in ``gaps``), one
    that needs an older θ or moments this follower lacks (``missing``) and one whose
    reconstruction does not match (``mismatches``); ``current`` is then unchanged. Replays received
    while a state is due are buffered (at most ``max_buffered``, the newest kept) and applied once
    a state they follow is adopted, as :class:`.delta.ThetaFollower` drains deltas.

    :meth:`feed` returns :class:`.delta.Outcome`: ADVANCED (a state adopted — also one of the
    current update, which makes it replayable —, a newer keyframe, a replay applied), STALE
    (not newer than what is held), BUFFERED (kept for later, including a replay that lacks an
    older θ: a state of its base update would let it apply), MISMATCH (the digest differed, or the
    replay does not fit: dropped).
    """

    def __init__(self, noise: NoiseTable, window: int, max_buffered: int = 64) -> None:
        self.noise = noise
        self.window_size = require_int(window, "window", 1, MAX_WINDOW + 1)
        self.max_buffered = require_int(max_buffered, "max_buffered", 0, 2**20)
        self.current: ThetaMessage | None = None
        self.state_wanted = True
        self._replayable = False  # moments and window belong to current
        self._moments: Moments = None
        self._window: dict[int, np.ndarray] = {}
        self._buffer: dict[tuple[int, int], ReplayDelta] = {}  # by (incarnation, base_update)
        self.states = 0
        self.keyframes = 0
        self.replays_applied = 0
        self.gaps = 0
        self.mismatches = 0
        self.missing = 0
        self.stale = 0

    @property
    def replayable(self) -> bool:
        """Whether a replay of the current update could be applied (moments and window held)."""
        return self._replayable

    @property
    def window(self) -> Mapping[int, np.ndarray]:
        """The older θs held, update → float32 θ (read-only view)."""
        return MappingProxyType(self._window)

    @property
    def moments(self) -> Moments:
        return self._moments

    def feed(self, msg: ReplayState | ReplayDelta | ThetaMessage) -> Outcome:
        if isinstance(msg, ReplayState):
            return self._adopt(msg)
        if isinstance(msg, ThetaMessage):
            return self._keyframe(msg)
        if isinstance(msg, ReplayDelta):
            return self._delta(msg)
        raise TypeError(f"expected a ReplayState, ReplayDelta or ThetaMessage, got {type(msg)}")

    def _older(self, incarnation: int, update: int) -> bool:
        cur = self.current
        return cur is not None and incarnation == cur.incarnation and update < cur.update

    def _adopt(self, state: ReplayState) -> Outcome:
        if self._older(state.incarnation, state.update):
            self.stale += 1
            return Outcome.STALE
        self.current = state.message
        self._moments = state.moments
        self._window = {
            u: th for u, th in state.window.items() if state.update - u < self.window_size
        }
        self._replayable, self.state_wanted = True, False
        self.states += 1
        self._forget_other_incarnations()
        self._drain()
        return Outcome.ADVANCED

    def _keyframe(self, msg: ThetaMessage) -> Outcome:
        cur = self.current
        if cur is not None and msg.incarnation == cur.incarnation and msg.update <= cur.update:
            self.stale += 1
            return Outcome.STALE
        self.current = msg
        self._replayable, self._moments, self._window = False, None, {}
        self.state_wanted = True
        self.keyframes += 1
        self._forget_other_incarnations()
        return Outcome.ADVANCED

    def _delta(self, delta: ReplayDelta) -> Outcome:
        cur = self.current
        if cur is not None and delta.incarnation == cur.incarnation:
            if delta.base_update < cur.update:
                self.stale += 1
                return Outcome.STALE
            if delta.base_update == cur.update and self._replayable:
                outcome = self._replay(delta)
                if outcome is Outcome.ADVANCED:
                    self._drain()
                return outcome
        if not self.state_wanted:
            self.gaps += 1
            self.state_wanted = True
        self._put(delta)
        return Outcome.BUFFERED

    def _put(self, delta: ReplayDelta) -> None:
        key = (delta.incarnation, delta.base_update)
        self._buffer.pop(key, None)
        self._buffer[key] = delta
        while len(self._buffer) > self.max_buffered:
            # other learners' replays go first, then the oldest of this one's
            inc = delta.incarnation
            del self._buffer[min(self._buffer, key=lambda k: (k[0] == inc, k[1]))]

    def _forget_other_incarnations(self) -> None:
        assert self.current is not None
        inc = self.current.incarnation
        for key in [k for k in self._buffer if k[0] != inc]:
            del self._buffer[key]

    def _replay(self, delta: ReplayDelta) -> Outcome:
        cur = self.current
        assert cur is not None and self._replayable
        try:
            nxt, moments = apply_replay(cur, delta, self._window, self._moments, self.noise)
        except MissingStateError:
            self.missing += 1
            self.state_wanted = True
            self._put(delta)
            return Outcome.BUFFERED
        except ProtocolError:
            self.mismatches += 1
            self.state_wanted = True
            return Outcome.MISMATCH
        self._window[cur.update] = cur.theta
        for u in [u for u in self._window if nxt.update - u >= self.window_size]:
            del self._window[u]
        self.current, self._moments = nxt, moments
        self.replays_applied += 1
        return Outcome.ADVANCED

    def _drain(self) -> None:
        """Apply buffered replays that now follow the current θ; forget those it has passed."""
        while self.current is not None and self._replayable:
            cur = self.current
            for key in [k for k in self._buffer if k[0] == cur.incarnation and k[1] < cur.update]:
                del self._buffer[key]
            nxt = self._buffer.pop((cur.incarnation, cur.update), None)
            if nxt is None or self._replay(nxt) is not Outcome.ADVANCED:
                return
