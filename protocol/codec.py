"""The θ keyframe: θ_u in full, as the learner transmits it to workers (paper Algorithm 1).

"Transmit θ_u, u to workers": the message carries θ_u itself plus what a worker needs to act on it:
the observation normalization in force (mean, std, clip; paper appendix A.2 standardizes and clips
observations to [-5, 5]), and how many evaluation episodes of θ_u itself each worker process should
run (``eval_quota``, usually 0). ``incarnation`` identifies the learner process, so a result is
paired with a θ by ``(incarnation, update)`` and never with the θ of a resumed learner.

Between keyframes the learner sends deltas (:mod:`.delta`); a keyframe goes out every few hundred
updates, answers the ``latest_theta`` query, and is the first θ of every learner incarnation.

Wire form, a msgpack array::

    [2, incarnation, update, eval_quota, obs_clip, d, obs_dim, payload, digest]

where ``payload`` is zlib over the byte-shuffled little-endian float32 vector
``theta ‖ obs_mean ‖ obs_std``: the 4 byte planes (all first bytes, then all second bytes, ...)
one after the other, which groups the slowly varying sign/exponent bytes so zlib can squeeze them.
The encoding is lossless: a worker decodes bit for bit the float32 θ_u the learner pairs results
with. ``digest`` is :func:`theta_digest` of what the message carries (BLAKE2b-64 of the
little-endian float32 ``theta ‖ obs_mean ‖ obs_std``), the same digest a delta carries for the θ it
produces. Decoding is strict (only :class:`ProtocolError`): declared sizes are bounded,
decompression stops at the declared ``4 (d + 2 obs_dim)`` bytes, every array must be finite with
std > 0, and the digest must match.
"""

from __future__ import annotations

import hashlib
import zlib
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import msgpack
import numpy as np

from dfd.protocol.errors import (
    INT64_MAX,
    ProtocolError,
    require_bytes,
    require_float,
    require_int,
    unpack_strict,
)
from dfd.protocol.policy import MAX_OBS_DIM, MAX_PARAMS

__all__ = [
    "MAX_EVAL_QUOTA",
    "MAX_OBS_DIM",
    "MAX_PARAMS",
    "MAX_THETA_BYTES",
    "THETA_DIGEST_BYTES",
    "THETA_FORMAT",
    "ThetaMessage",
    "decode_theta",
    "encode_theta",
    "theta_digest",
    "validate_obs_stats",
]

THETA_FORMAT = 2
"""Version tag, the first element of every θ keyframe (1 was the same array without the digest)."""
THETA_DIGEST_BYTES = 8
MAX_EVAL_QUOTA = 2**16


def _zlib_bound(n: int) -> int:
    """zlib's compressBound: the most bytes ``zlib.compress`` can produce from ``n`` bytes."""
    return n + (n >> 12) + (n >> 14) + (n >> 25) + 13


MAX_THETA_BYTES = _zlib_bound(4 * (MAX_PARAMS + 2 * MAX_OBS_DIM)) + 1024
"""Largest accepted message: the biggest θ and observation arrays, incompressible, plus header."""

_LE_F32 = np.dtype("<f4")


def theta_digest(theta: np.ndarray, obs_mean: np.ndarray, obs_std: np.ndarray) -> bytes:
    """BLAKE2b-64 of the little-endian float32 bytes of ``theta ‖ obs_mean ‖ obs_std``."""
    h = hashlib.blake2b(digest_size=THETA_DIGEST_BYTES)
    for arr in (theta, obs_mean, obs_std):
        h.update(np.ascontiguousarray(arr, dtype=_LE_F32).data)
    return h.digest()


def _float32_vector(value: Any, what: str, max_len: int, *, strict_dtype: bool) -> np.ndarray:
    if strict_dtype:
        if not isinstance(value, np.ndarray) or value.dtype != np.float32:
            got = value.dtype if isinstance(value, np.ndarray) else type(value).__name__
            raise ProtocolError(
                f"{what} must be a float32 numpy array (workers evaluate exactly the float32 θ_u "
                f"the learner keeps), got {got}"
            )
        arr = value
    else:
        try:
            with np.errstate(over="ignore"):
                arr = np.asarray(value, dtype=np.float32)
        except (TypeError, ValueError) as e:
            raise ProtocolError(f"{what} must be an array of numbers: {e}") from None
    if arr.ndim != 1 or not 1 <= arr.shape[0] <= max_len:
        raise ProtocolError(
            f"{what} must be 1-D with 1 to {max_len} entries, got shape {arr.shape}"
        )
    if not np.isfinite(arr).all():
        raise ProtocolError(f"{what} has non-finite entries (NaN or inf)")
    return arr


def validate_obs_stats(obs_mean: Any, obs_std: Any) -> tuple[np.ndarray, np.ndarray]:
    """float32 (mean, std) of one length, finite, std > 0; anything else raises ProtocolError."""
    mean = _float32_vector(obs_mean, "obs_mean", MAX_OBS_DIM, strict_dtype=False)
    std = _float32_vector(obs_std, "obs_std", MAX_OBS_DIM, strict_dtype=False)
    if mean.shape != std.shape:
        raise ProtocolError(
            f"obs_mean and obs_std must have the same length, got {mean.shape[0]} and "
            f"{std.shape[0]}"
        )
    if not (std > 0).all():
        raise ProtocolError("obs_std must be > 0 everywhere")
    return mean, std


@dataclass(frozen=True, eq=False)
class ThetaMessage:
    """θ_u and its context; constructing an invalid one raises :class:`ProtocolError`."""

    incarnation: int
    """Random 63-bit id of the learner process that produced θ (new on every start/resume)."""
    update: int
    """u, the number of updates applied to θ."""
    theta: np.ndarray
    """float32 (d,), exactly what the worker evaluates."""
    obs_mean: np.ndarray
    """float32 (obs_dim,), running observation mean."""
    obs_std: np.ndarray
    """float32 (obs_dim,), running observation std, > 0."""
    obs_clip: float
    """Normalized observations are clipped to [-obs_clip, obs_clip] (5.0 in the paper)."""
    eval_quota: int = 0
    """Evaluation episodes of θ_u itself each worker process should run (0 on most updates)."""

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "incarnation", require_int(self.incarnation, "incarnation", 0, INT64_MAX))
        set_(self, "update", require_int(self.update, "update", 0, INT64_MAX))
        set_(self, "eval_quota", require_int(self.eval_quota, "eval_quota", 0, MAX_EVAL_QUOTA))
        set_(self, "obs_clip", require_float(self.obs_clip, "obs_clip", positive=True))
        set_(self, "theta", _float32_vector(self.theta, "theta", MAX_PARAMS, strict_dtype=True))
        mean, std = validate_obs_stats(self.obs_mean, self.obs_std)
        set_(self, "obs_mean", mean)
        set_(self, "obs_std", std)

    @property
    def num_params(self) -> int:
        return int(self.theta.shape[0])

    @cached_property
    def digest(self) -> bytes:
        """:func:`theta_digest` of this θ and observation statistics."""
        return theta_digest(self.theta, self.obs_mean, self.obs_std)

    @property
    def obs_dim(self) -> int:
        return int(self.obs_mean.shape[0])


def encode_theta(msg: ThetaMessage, level: int = 1, strategy: int = zlib.Z_HUFFMAN_ONLY) -> bytes:
    """The wire form of ``msg``; ``level`` is zlib's (0 = stored, 1 = fastest, 9 = smallest) and
    ``strategy`` its deflate strategy.

    The default, Huffman coding only, skips deflate's search for repeated strings: the byte
    planes of float32 hold almost none (the mantissa planes are close to random), and what
    shrinks is the skewed distribution of the sign/exponent plane, which Huffman coding alone
    captures. Any zlib stream decodes the same way; ``bench/codec_sizes.py`` compares sizes and
    times."""
    if not isinstance(msg, ThetaMessage):
        raise ProtocolError(f"expected a ThetaMessage, got {type(msg).__name__}")
    level = require_int(level, "zlib level", 0, 9)
    flat = np.concatenate([msg.theta, msg.obs_mean, msg.obs_std]).astype(_LE_F32, copy=False)
    planes = flat.view(np.uint8).reshape(-1, 4).T.copy()  # (4, n): byte j of every float
    z = zlib.compressobj(level, zlib.DEFLATED, zlib.MAX_WBITS, 8, strategy)
    payload = z.compress(planes) + z.flush()
    header = [THETA_FORMAT, msg.incarnation, msg.update, msg.eval_quota, msg.obs_clip]
    fields = [*header, msg.num_params, msg.obs_dim, payload, msg.digest]
    return msgpack.packb(fields, use_bin_type=True)


def _inflate(payload: bytes, expected: int) -> bytes:
    """Decompress exactly ``expected`` bytes; never produces more than ``expected + 1``."""
    z = zlib.decompressobj()
    try:
        out = z.decompress(payload, expected)
        if len(out) == expected and not z.eof:
            # The output is full; whatever input remains may only be the stream's trailer.
            if z.decompress(z.unconsumed_tail, 1):
                raise ProtocolError(
                    f"θ message: payload inflates to more than the declared {expected} bytes"
                )
    except zlib.error as e:
        raise ProtocolError(f"θ message: corrupt zlib payload ({e})") from None
    if not z.eof:
        raise ProtocolError("θ message: truncated zlib payload")
    if z.unused_data:
        raise ProtocolError("θ message: trailing bytes after the zlib payload")
    if len(out) != expected:
        raise ProtocolError(
            f"θ message: payload inflates to {len(out)} bytes, the header declares {expected}"
        )
    return out


def decode_theta(data: bytes, max_bytes: int = MAX_THETA_BYTES) -> ThetaMessage:
    """Decode a θ message of at most ``max_bytes``; anything invalid raises ProtocolError."""
    buf = require_bytes(data, "θ message", max_bytes)
    obj = unpack_strict(
        buf, "θ message", max_array_len=16, max_bin_len=len(buf), max_str_len=len(buf)
    )
    if type(obj) is list and obj and obj[0] != THETA_FORMAT and type(obj[0]) is int:
        raise ProtocolError(
            f"θ message: format {obj[0]!r} is not supported (this build reads {THETA_FORMAT})"
        )
    if type(obj) is not list or len(obj) != 9:
        got = f"an array of {len(obj)}" if type(obj) is list else type(obj).__name__
        raise ProtocolError(f"θ message: expected an array of 9 fields, got {got}")
    version, incarnation, update, eval_quota, obs_clip, d, obs_dim, payload, digest = obj
    if type(version) is not int or version != THETA_FORMAT:
        raise ProtocolError(
            f"θ message: format {version!r} is not supported (this build reads {THETA_FORMAT})"
        )
    if type(digest) is not bytes or len(digest) != THETA_DIGEST_BYTES:
        raise ProtocolError(f"θ message: digest must be {THETA_DIGEST_BYTES} bytes of bin")
    for name, value in (("incarnation", incarnation), ("update", update), ("d", d)):
        if type(value) is not int:
            raise ProtocolError(f"θ message: {name} must be an int, got {type(value).__name__}")
    d = require_int(d, "θ message: d", 1, MAX_PARAMS)
    obs_dim = require_int(obs_dim, "θ message: obs_dim", 1, MAX_OBS_DIM)
    if type(payload) is not bytes:
        raise ProtocolError(f"θ message: payload must be bin, got {type(payload).__name__}")
    n = d + 2 * obs_dim
    raw = _inflate(payload, 4 * n)
    flat = np.frombuffer(raw, np.uint8).reshape(4, n).T.copy().view(_LE_F32).reshape(n)
    flat = flat.astype(np.float32, copy=False)
    flat.flags.writeable = False
    try:
        msg = ThetaMessage(
            incarnation=incarnation,
            update=update,
            theta=flat[:d],
            obs_mean=flat[d : d + obs_dim],
            obs_std=flat[d + obs_dim :],
            obs_clip=obs_clip,
            eval_quota=eval_quota,
        )
    except ProtocolError as e:
        raise ProtocolError(f"θ message: {e}") from None
    if msg.digest != digest:
        raise ProtocolError(
            f"θ message: digest {digest.hex()} does not match the θ it carries ({msg.digest.hex()})"
        )
    return msg
