"""The one error type of the ``dfd.protocol`` boundary, and the strict checks that raise it.

Every decoder in this package (result records, θ messages, observation deltas, run configs, key
expressions) raises :class:`ProtocolError` for input it rejects and nothing else, so a service loop
can drop and count a bad message with a single ``except`` clause. The helpers below are shared by
those decoders: they turn whatever msgpack raises into a ``ProtocolError`` and check the type and
range of each decoded field (a ``bool`` is never accepted where an int or a float is expected,
although Python treats ``True`` as ``1``).
"""

from __future__ import annotations

import math
import operator
from typing import Any

import msgpack
import numpy as np

__all__ = [
    "INT64_MAX",
    "INT64_MIN",
    "ProtocolError",
    "require_bytes",
    "require_float",
    "require_int",
    "unpack_strict",
]

INT64_MIN = -(2**63)
INT64_MAX = 2**63 - 1


class ProtocolError(ValueError):
    """A message, key or value that does not follow the dfd wire protocol.

    The message says what was wrong and what was expected, e.g.
    ``"result record: length must be an int >= 1, got 0"``.
    """


def require_bytes(data: Any, what: str, max_bytes: int) -> bytes:
    """Return ``data`` as ``bytes`` if it is a bytes-like object of at most ``max_bytes`` bytes."""
    if isinstance(data, bytes):
        buf = data
    elif isinstance(data, (bytearray, memoryview)):
        buf = bytes(data)
    else:
        raise ProtocolError(f"{what}: expected bytes, got {type(data).__name__}")
    if len(buf) > max_bytes:
        raise ProtocolError(f"{what}: {len(buf)} bytes is over the limit of {max_bytes} bytes")
    if not buf:
        raise ProtocolError(f"{what}: empty payload")
    return buf


def unpack_strict(
    data: bytes,
    what: str,
    *,
    max_array_len: int = 0,
    max_map_len: int = 0,
    max_str_len: int = 0,
    max_bin_len: int = 0,
) -> Any:
    """Unpack exactly one msgpack value from ``data``, with every container and string bounded.

    Extension types are refused, strings must be UTF-8, and trailing bytes are an error. msgpack's
    C unpacker raises several exception types (ValueError subclasses, TypeError, its own
    UnpackException family); all of them become a ``ProtocolError`` naming ``what``.
    """
    try:
        return msgpack.unpackb(
            data,
            use_list=True,
            raw=False,
            strict_map_key=True,
            max_array_len=max_array_len,
            max_map_len=max_map_len,
            max_str_len=max_str_len,
            max_bin_len=max_bin_len,
            max_ext_len=0,
        )
    except msgpack.ExtraData as e:
        raise ProtocolError(f"{what}: trailing bytes after the msgpack value") from e
    except Exception as e:  # msgpack raises many types for malformed input; all mean "reject"
        raise ProtocolError(f"{what}: not a valid msgpack value ({type(e).__name__}: {e})") from e


def _describe_range(lo: int, hi: int) -> str:
    if hi >= INT64_MAX:
        return f">= {lo}"
    return f"in [{lo}, {hi}]"


def require_int(value: Any, what: str, lo: int = INT64_MIN, hi: int = INT64_MAX) -> int:
    """Return ``value`` as a Python int if it is an integer (not a bool) in ``[lo, hi]``.

    numpy integer scalars are accepted (encoders are often handed them); bools are not.
    """
    if isinstance(value, (bool, np.bool_)):
        raise ProtocolError(f"{what} must be an int, got a bool")
    try:
        i = operator.index(value)
    except TypeError:
        raise ProtocolError(f"{what} must be an int, got {type(value).__name__}") from None
    if not lo <= i <= hi:
        raise ProtocolError(f"{what} must be an int {_describe_range(lo, hi)}, got {i}")
    return i


def require_float(value: Any, what: str, *, positive: bool = False) -> float:
    """Return ``value`` as a finite Python float; ints are accepted, bools are not.

    With ``positive``, the value must also be > 0.
    """
    if isinstance(value, (bool, np.bool_)) or not isinstance(
        value, (int, float, np.integer, np.floating)
    ):
        raise ProtocolError(f"{what} must be a number, got {type(value).__name__}")
    try:
        x = float(value)
    except OverflowError:
        raise ProtocolError(f"{what} must be a finite number, got {value}") from None
    if not math.isfinite(x):
        raise ProtocolError(f"{what} must be a finite number, got {x}")
    if positive and not x > 0.0:
        raise ProtocolError(f"{what} must be > 0, got {x}")
    return x
