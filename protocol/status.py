"""Worker status: what a worker process reports about itself every few seconds.

A small msgpack map on `dfd/<run>/status/<worker-id>`: the fraction of wall time the process spent
stepping envs or evaluating the policy (`busy`), its env steps so far, its resident memory, and how
many envs it steps in lockstep. The learner reports the mean busy fraction as
`worker_busy_fraction` in its metrics. Decoding is strict: anything else raises `ProtocolError`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import msgpack

from dfd.protocol.errors import ProtocolError

MAX_STATUS_BYTES = 512
_FIELDS = {"busy": float, "env_steps": int, "rss": int, "envs": int, "episodes": int}


@dataclass(frozen=True, slots=True)
class WorkerStatus:
    busy: float
    """Busy fraction in [0, 1] since the previous status."""
    env_steps: int
    """Env steps run by the process so far (training and evaluation)."""
    rss: int
    """Peak resident set size of the process, bytes."""
    envs: int
    """Envs stepped in lockstep."""
    episodes: int
    """Episodes finished so far."""


def encode_status(status: WorkerStatus) -> bytes:
    return msgpack.packb({k: getattr(status, k) for k in _FIELDS}, use_bin_type=True)


def decode_status(data: bytes) -> WorkerStatus:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError("status: payload must be bytes")
    if len(data) > MAX_STATUS_BYTES:
        raise ProtocolError(f"status: {len(data)} bytes exceeds the {MAX_STATUS_BYTES}-byte limit")
    try:
        obj = msgpack.unpackb(
            bytes(data),
            raw=False,
            strict_map_key=True,
            max_str_len=64,
            max_bin_len=0,
            max_array_len=0,
            max_map_len=len(_FIELDS),
        )
    except Exception as exc:  # msgpack raises several types on malformed input
        raise ProtocolError(f"status: not a valid msgpack map ({type(exc).__name__})") from None
    if not isinstance(obj, dict) or set(obj) != set(_FIELDS):
        raise ProtocolError(f"status: expected a map with keys {sorted(_FIELDS)}")
    values = {}
    for key, typ in _FIELDS.items():
        v = obj[key]
        if isinstance(v, bool):
            raise ProtocolError(f"status: {key} must be a number, not a bool")
        if typ is float:
            if not isinstance(v, (int, float)) or not math.isfinite(v) or not 0.0 <= v <= 1.0:
                raise ProtocolError(f"status: busy must be a number in [0, 1], got {v!r}")
            values[key] = float(v)
        else:
            if not isinstance(v, int) or v < 0:
                raise ProtocolError(f"status: {key} must be a non-negative integer, got {v!r}")
            values[key] = v
    return WorkerStatus(**values)
