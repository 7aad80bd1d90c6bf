"""θ deltas: how a worker goes from θ_u to θ_{u+1} in about one bit per parameter.

Between keyframes (:mod:`.codec`) the learner sends, per update, a *sign delta*: θ is cut into
chunks of ``chunk`` consecutive parameters, and θ_{u+1} = θ_u + s_c · sign_j for parameter j of
chunk c, with one float32 scale s_c ≥ 0 per chunk and one bit per parameter. The learner chooses
the bits and scales (:func:`quantize_delta`: the sign of what it wants to move and the mean
magnitude per chunk, the L2-best scale for a sign vector) and then *adopts* the result as θ_{u+1},
the θ it pairs results with: the remainder between the optimizer's θ and the adopted θ is carried
into the next delta (error feedback), so it is never lost, only late. DFD's λ = σε + θ_{u_i} − θ_u
measures perturbations from the adopted θ, so the estimator stays exact.

:func:`apply_delta` is the reconstruction both sides run: a selection of ``±s_c`` and one float32
addition per parameter, which IEEE 754 rounds the same way on every machine (no fused or
reordered arithmetic, no BLAS). Each delta carries the digest of the θ ‖ observation statistics it
produces (:func:`.codec.theta_digest`), so a mismatch anyway (a library that flushes subnormals to
zero, a bit flipped in a buffer) is detected and ends in a keyframe fetch, never in an
unverified θ. :class:`ThetaFollower` is that rule as a state machine.

Wire form, a msgpack array::

    [3, incarnation, base_update, eval_quota, obs_clip, d, obs_dim, chunk,
     scales, signs, obs, digest]

``scales`` is ``ceil(d / chunk)`` little-endian float32; ``signs`` is ``ceil(d / 8)`` bytes, bit
``j % 8`` (least significant first) of byte ``j // 8`` set when parameter j moves up; ``obs`` is
the little-endian float32 ``obs_mean ‖ obs_std`` in force from θ_{u+1} on; ``digest`` (8 bytes) is
that of θ_{u+1}. The delta takes ``base_update`` u to u + 1. Signs are not compressed: they are
close to independent fair bits (zlib makes them 2% larger; ``bench/codec_sizes.py``).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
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
from dfd.protocol.errors import (
    ProtocolError,
    require_bytes,
    require_float,
    require_int,
    unpack_strict,
)

__all__ = [
    "DEFAULT_CHUNK",
    "DELTA_FORMAT",
    "MAX_CHUNK",
    "MAX_DELTA_BYTES",
    "Outcome",
    "ThetaDelta",
    "ThetaFollower",
    "apply_delta",
    "decode_delta",
    "decode_theta_stream",
    "encode_delta",
    "quantize_delta",
]

DELTA_FORMAT = 3
"""Version tag, the first element of every θ delta."""
DEFAULT_CHUNK = 256
"""Parameters per scale: 21 scales (84 B) for Hopper's d = 5,318, 0.4% of raw θ. On a synthetic
Adam sequence the adopted θ tracked the optimizer's within the same RMS (≈2 steps of lr) with
chunks of 256 to 8192, and 30% closer with 64 (at 4× the scale bytes)."""
MAX_CHUNK = 2**24
MAX_DELTA_BYTES = 4 * (MAX_PARAMS + 2 * MAX_OBS_DIM) + MAX_PARAMS // 8 + 1024
"""Largest accepted delta: one scale per parameter, every sign, the observation arrays, header."""

_LE_F32 = np.dtype("<f4")


def _num_chunks(d: int, chunk: int) -> int:
    return -(-d // chunk)


def quantize_delta(
    target: np.ndarray, base: np.ndarray, chunk: int = DEFAULT_CHUNK
) -> tuple[np.ndarray, np.ndarray]:
    """(scales, packed signs) that move ``base`` toward ``target``: the sign of each difference,
    and per chunk the mean absolute difference (float32, ≥ 0). Learner side only: any rounding
    here is fine, :func:`apply_delta` alone defines the result."""
    if target.shape != base.shape or target.ndim != 1:
        raise ValueError(f"target {target.shape} and base {base.shape} must be the same 1-D shape")
    d = base.shape[0]
    diff = target.astype(np.float64) - base.astype(np.float64)
    n = _num_chunks(d, chunk)
    mag = np.abs(diff)
    sums = np.add.reduceat(mag, np.arange(0, d, chunk))
    counts = np.diff(np.append(np.arange(0, d, chunk), d))
    scales = (sums / counts).astype(np.float32)
    assert scales.shape == (n,)
    signs = np.packbits(diff >= 0, bitorder="little")
    return scales, signs


def apply_delta(base: np.ndarray, scales: np.ndarray, signs: np.ndarray, chunk: int) -> np.ndarray:
    """θ_{u+1} = base + (±scale of the parameter's chunk), in float32: exact on every machine."""
    d = base.shape[0]
    step = np.repeat(scales.astype(np.float32, copy=False), chunk)[:d]
    up = np.unpackbits(signs, count=d, bitorder="little").astype(bool)
    out = base + np.where(up, step, -step)
    assert out.dtype == np.float32
    return out


@dataclass(frozen=True, eq=False)
class ThetaDelta:
    """What takes θ_{base_update} to θ_{base_update + 1}; invalid fields raise ProtocolError."""

    incarnation: int
    base_update: int
    """u: the delta applies to θ_u and produces θ_{u+1}."""
    num_params: int
    chunk: int
    scales: np.ndarray
    """float32 (ceil(d / chunk),), finite and ≥ 0."""
    signs: np.ndarray
    """uint8 (ceil(d / 8),), bit j set when parameter j moves by +scale."""
    obs_mean: np.ndarray
    obs_std: np.ndarray
    obs_clip: float
    digest: bytes
    """:func:`.codec.theta_digest` of θ_{u+1} and the observation statistics above."""
    eval_quota: int = 0

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "incarnation", require_int(self.incarnation, "incarnation", 0, INT64_MAX))
        set_(self, "base_update", require_int(self.base_update, "base_update", 0, INT64_MAX - 1))
        set_(self, "eval_quota", require_int(self.eval_quota, "eval_quota", 0, MAX_EVAL_QUOTA))
        set_(self, "obs_clip", require_float(self.obs_clip, "obs_clip", positive=True))
        d = require_int(self.num_params, "d", 1, MAX_PARAMS)
        chunk = require_int(self.chunk, "chunk", 1, MAX_CHUNK)
        set_(self, "num_params", d)
        set_(self, "chunk", chunk)
        n = _num_chunks(d, chunk)
        scales = self.scales
        if not isinstance(scales, np.ndarray) or scales.dtype != np.float32 or scales.shape != (n,):
            raise ProtocolError(f"scales must be float32 of shape ({n},) for d={d}, chunk={chunk}")
        if not (np.isfinite(scales).all() and (scales >= 0).all()):
            raise ProtocolError("scales must be finite and >= 0")
        signs = self.signs
        nb = -(-d // 8)
        if not isinstance(signs, np.ndarray) or signs.dtype != np.uint8 or signs.shape != (nb,):
            raise ProtocolError(f"signs must be uint8 of shape ({nb},) for d={d}")
        if d % 8 and signs[-1] >> (d % 8):
            raise ProtocolError("signs: padding bits after the last parameter must be 0")
        mean, std = validate_obs_stats(self.obs_mean, self.obs_std)
        set_(self, "obs_mean", mean)
        set_(self, "obs_std", std)
        if type(self.digest) is not bytes or len(self.digest) != THETA_DIGEST_BYTES:
            raise ProtocolError(f"digest must be {THETA_DIGEST_BYTES} bytes")

    @property
    def update(self) -> int:
        """The update number of the θ this delta produces."""
        return self.base_update + 1

    @property
    def obs_dim(self) -> int:
        return int(self.obs_mean.shape[0])

    def apply(self, base: ThetaMessage) -> ThetaMessage:
        """θ_{u+1} from θ_u; ProtocolError if the base does not fit or the digest differs."""
        if (base.incarnation, base.update) != (self.incarnation, self.base_update):
            raise ProtocolError(
                f"θ delta for ({self.incarnation}, {self.base_update}) applied to "
                f"({base.incarnation}, {base.update})"
            )
        if base.num_params != self.num_params or base.obs_dim != self.obs_dim:
            raise ProtocolError(
                f"θ delta for d={self.num_params}, obs_dim={self.obs_dim} applied to "
                f"d={base.num_params}, obs_dim={base.obs_dim}"
            )
        with np.errstate(over="ignore", invalid="ignore"):
            theta = apply_delta(base.theta, self.scales, self.signs, self.chunk)
        theta.flags.writeable = False
        if not np.isfinite(theta).all():
            raise ProtocolError("θ delta: the reconstructed θ has non-finite entries")
        out = ThetaMessage(
            incarnation=self.incarnation,
            update=self.update,
            theta=theta,
            obs_mean=self.obs_mean,
            obs_std=self.obs_std,
            obs_clip=self.obs_clip,
            eval_quota=self.eval_quota,
        )
        if out.digest != self.digest:
            raise ProtocolError(
                f"θ delta to update {self.update}: the reconstruction's digest "
                f"{out.digest.hex()} is not the learner's {self.digest.hex()}"
            )
        return out


def encode_delta(delta: ThetaDelta) -> bytes:
    """The wire form of ``delta``."""
    if not isinstance(delta, ThetaDelta):
        raise ProtocolError(f"expected a ThetaDelta, got {type(delta).__name__}")
    obs = np.concatenate([delta.obs_mean, delta.obs_std]).astype(_LE_F32, copy=False)
    fields = [
        DELTA_FORMAT,
        delta.incarnation,
        delta.base_update,
        delta.eval_quota,
        delta.obs_clip,
        delta.num_params,
        delta.obs_dim,
        delta.chunk,
        delta.scales.astype(_LE_F32, copy=False).tobytes(),
        delta.signs.tobytes(),
        obs.tobytes(),
        delta.digest,
    ]
    return msgpack.packb(fields, use_bin_type=True)


def _f32(raw: Any, n: int, what: str) -> np.ndarray:
    if type(raw) is not bytes or len(raw) != 4 * n:
        got = f"{len(raw)} bytes" if type(raw) is bytes else type(raw).__name__
        raise ProtocolError(f"θ delta: {what} must be {4 * n} bytes of bin, got {got}")
    out = np.frombuffer(raw, _LE_F32).astype(np.float32, copy=False)
    out.flags.writeable = False
    return out


def decode_delta(data: bytes, max_bytes: int = MAX_DELTA_BYTES) -> ThetaDelta:
    """Decode a θ delta of at most ``max_bytes``; anything invalid raises ProtocolError."""
    buf = require_bytes(data, "θ delta", max_bytes)
    obj = unpack_strict(
        buf, "θ delta", max_array_len=16, max_bin_len=len(buf), max_str_len=len(buf)
    )
    if type(obj) is not list or len(obj) != 12:
        got = f"an array of {len(obj)}" if type(obj) is list else type(obj).__name__
        raise ProtocolError(f"θ delta: expected an array of 12 fields, got {got}")
    version, inc, base, quota, clip, d, obs_dim, chunk, scales, signs, obs, digest = obj
    if type(version) is not int or version != DELTA_FORMAT:
        raise ProtocolError(
            f"θ delta: format {version!r} is not supported (this build reads {DELTA_FORMAT})"
        )
    for name, value in (("incarnation", inc), ("base_update", base), ("d", d), ("chunk", chunk)):
        if type(value) is not int:
            raise ProtocolError(f"θ delta: {name} must be an int, got {type(value).__name__}")
    d = require_int(d, "θ delta: d", 1, MAX_PARAMS)
    chunk = require_int(chunk, "θ delta: chunk", 1, MAX_CHUNK)
    obs_dim = require_int(obs_dim, "θ delta: obs_dim", 1, MAX_OBS_DIM)
    if type(signs) is not bytes or len(signs) != -(-d // 8):
        raise ProtocolError(f"θ delta: signs must be {-(-d // 8)} bytes of bin for d={d}")
    if type(digest) is not bytes:
        raise ProtocolError(f"θ delta: digest must be bin, got {type(digest).__name__}")
    obs_f = _f32(obs, 2 * obs_dim, "obs")
    signs_u8 = np.frombuffer(signs, np.uint8)
    signs_u8.flags.writeable = False
    try:
        return ThetaDelta(
            incarnation=inc,
            base_update=base,
            num_params=d,
            chunk=chunk,
            scales=_f32(scales, _num_chunks(d, chunk), "scales"),
            signs=signs_u8,
            obs_mean=obs_f[:obs_dim],
            obs_std=obs_f[obs_dim:],
            obs_clip=clip,
            digest=digest,
            eval_quota=quota,
        )
    except ProtocolError as e:
        raise ProtocolError(f"θ delta: {e}") from None


def decode_theta_stream(data: bytes) -> ThetaMessage | ThetaDelta:
    """Decode what arrives on the θ key: a keyframe or a delta (told apart by the version tag)."""
    buf = require_bytes(data, "θ message", max(MAX_DELTA_BYTES, MAX_THETA_BYTES))
    # msgpack fixarray header, then a positive fixint version: peek without unpacking
    if len(buf) >= 2 and 0x90 <= buf[0] <= 0x9F and buf[1] == DELTA_FORMAT:
        return decode_delta(buf)
    if len(buf) >= 2 and 0x90 <= buf[0] <= 0x9F and buf[1] == THETA_FORMAT:
        return decode_theta(buf)
    obj = unpack_strict(buf, "θ message", max_array_len=16, max_bin_len=len(buf))
    head = obj[0] if type(obj) is list and obj else obj
    raise ProtocolError(
        f"θ message: format {head!r} is neither a keyframe ({THETA_FORMAT}) nor a delta "
        f"({DELTA_FORMAT})"
    )


class Outcome(Enum):
    """What :meth:`ThetaFollower.feed` did with a message."""

    ADVANCED = "advanced"
    """A newer verified θ is current."""
    STALE = "stale"
    """Older than (or the same as) the current θ: nothing to do."""
    BUFFERED = "buffered"
    """A delta that does not follow the current θ, kept until a keyframe it follows arrives."""
    MISMATCH = "mismatch"
    """The reconstruction's digest was not the learner's: the current θ stays, a keyframe is due."""


class ThetaFollower:
    """A worker's θ: verified keyframes and the deltas that follow them, nothing else.

    ``current`` only ever holds a θ whose digest matched. A delta that does not follow it (a gap
    in update numbers, a new learner incarnation, no θ yet) or whose reconstruction does not match
    sets ``keyframe_wanted`` (counted in ``gaps`` and ``mismatches``); deltas received meanwhile
    are buffered (at most ``max_buffered``, the newest kept) and applied once a keyframe they
    follow arrives, so a keyframe fetch that takes longer than an update still ends in the newest
    θ instead of in another gap.
    """

    def __init__(self, max_buffered: int = 64) -> None:
        self.current: ThetaMessage | None = None
        self.keyframe_wanted = True
        self.max_buffered = max_buffered
        self._buffer: dict[tuple[int, int], ThetaDelta] = {}  # by (incarnation, base_update)
        self.keyframes = 0
        self.deltas_applied = 0
        self.gaps = 0
        self.mismatches = 0
        self.stale = 0

    def feed(self, msg: ThetaMessage | ThetaDelta) -> Outcome:
        cur = self.current
        if isinstance(msg, ThetaMessage):
            if cur is not None and msg.incarnation == cur.incarnation and msg.update <= cur.update:
                self.stale += 1
                return Outcome.STALE
            self.current, self.keyframe_wanted = msg, False
            self.keyframes += 1
            self._drain()
            return Outcome.ADVANCED
        if cur is not None and msg.incarnation == cur.incarnation:
            if msg.base_update < cur.update:
                self.stale += 1
                return Outcome.STALE
            if msg.base_update == cur.update:
                return self._apply(msg)
        if not self.keyframe_wanted:
            self.gaps += 1
            self.keyframe_wanted = True
        self._buffer[(msg.incarnation, msg.base_update)] = msg
        while len(self._buffer) > self.max_buffered:
            # other learners' deltas go first, then the oldest of this one's
            inc = msg.incarnation
            del self._buffer[min(self._buffer, key=lambda k: (k[0] == inc, k[1]))]
        return Outcome.BUFFERED

    def _apply(self, delta: ThetaDelta) -> Outcome:
        assert self.current is not None
        try:
            self.current = delta.apply(self.current)
        except ProtocolError:
            self.mismatches += 1
            self.keyframe_wanted = True
            return Outcome.MISMATCH
        self.deltas_applied += 1
        self._drain()
        return Outcome.ADVANCED

    def _drain(self) -> None:
        """Apply buffered deltas that now follow the current θ; forget those it has passed."""
        while self.current is not None:
            cur = self.current
            for key in [k for k in self._buffer if k[0] != cur.incarnation or k[1] < cur.update]:
                del self._buffer[key]
            nxt = self._buffer.pop((cur.incarnation, cur.update), None)
            if nxt is None:
                return
            try:
                self.current = nxt.apply(cur)
            except ProtocolError:
                self.mismatches += 1
                self.keyframe_wanted = True
                return
            self.deltas_applied += 1
