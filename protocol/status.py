"""Status reports: what a worker process and the learner say about their own progress.

Worker status: a small msgpack map on `dfd/<run>/status/<worker-id>`, put every few seconds: the
fraction of wall time the process spent stepping envs or evaluating the policy (`busy`), its env
steps so far, its resident memory, and how many envs it steps in lockstep. The learner reports the
mean busy fraction as `worker_busy_fraction` in its metrics.

Learner status: the learner's answer on `dfd/<run>/learner_status` (a queryable, so whoever asks
gets the latest figures at once): its update and the timesteps at that update (the figures of
the newest metrics.jsonl line), the update rate over the last seconds, the last completed
evaluation and how many workers are alive. `dfd-learner status` reads both.

Decoding is strict: anything else raises `ProtocolError`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import msgpack

from dfd.protocol.errors import (
    INT64_MAX,
    ProtocolError,
    require_bytes,
    require_float,
    require_int,
    unpack_strict,
)
from dfd.protocol.runconfig import METHODS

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


# ---------------------------------------------------------------------- the learner's status

MAX_LEARNER_STATUS_BYTES = 1024
"""An encoded learner status is ~250 bytes with a 256-character env id."""
LEARNER_METHODS = METHODS
"""The run config's methods: a status names the method its run trains with."""
_MAX_ENV_ID = 256


@dataclass(frozen=True, slots=True)
class LearnerStatus:
    """The learner's own figures; constructing an invalid one raises :class:`ProtocolError`."""

    incarnation: int
    """The learner process's incarnation (as in the run config)."""
    env_id: str
    """gymnasium env id being trained."""
    method: str
    """dfd, fd or es."""
    update: int
    """Updates made so far (u of θ_u)."""
    timesteps: int
    """Training timesteps counted when update `update` was made (its metrics.jsonl line's)."""
    total_timesteps: int
    """The run's timestep budget."""
    updates_per_s: float
    """Updates per second over the last `rate_window_s` seconds."""
    rate_window_s: float
    """Seconds `updates_per_s` was measured over (0 until the learner has run that long)."""
    eval_return: float | None
    """Mean return of the last completed evaluation, or None before the first."""
    eval_update: int | None
    """The update whose θ that evaluation ran."""
    eval_timesteps: int | None
    """Training timesteps at that update."""
    workers: int
    """Worker processes alive (liveliness tokens the learner sees)."""
    wall_s: float
    """Wall time of the run so far, seconds (across resumes)."""

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "incarnation", require_int(self.incarnation, "incarnation", 0, INT64_MAX))
        if type(self.env_id) is not str or not 1 <= len(self.env_id) <= _MAX_ENV_ID:
            raise ProtocolError(f"env_id must be a str of 1 to {_MAX_ENV_ID} characters")
        if type(self.method) is not str or self.method not in LEARNER_METHODS:
            raise ProtocolError(f"method must be one of {', '.join(LEARNER_METHODS)}")
        for name in ("update", "timesteps", "workers"):
            set_(self, name, require_int(getattr(self, name), name, 0))
        set_(self, "total_timesteps", require_int(self.total_timesteps, "total_timesteps", 1))
        for name in ("updates_per_s", "rate_window_s", "wall_s"):
            value = require_float(getattr(self, name), name)
            if value < 0:
                raise ProtocolError(f"{name} must be >= 0, got {value}")
            set_(self, name, value)
        evals = (self.eval_return, self.eval_update, self.eval_timesteps)
        if any(v is None for v in evals):
            if any(v is not None for v in evals):
                raise ProtocolError(
                    "eval_return, eval_update and eval_timesteps are all set or all nil"
                )
        else:
            set_(self, "eval_return", require_float(self.eval_return, "eval_return"))
            set_(self, "eval_update", require_int(self.eval_update, "eval_update", 0))
            set_(self, "eval_timesteps", require_int(self.eval_timesteps, "eval_timesteps", 0))
            if self.eval_update > self.update:
                raise ProtocolError(
                    f"eval_update {self.eval_update} is after the current update {self.update}"
                )


LEARNER_FIELDS = tuple(LearnerStatus.__dataclass_fields__)
_LEARNER_TYPES: dict[str, tuple[type, ...]] = {
    "incarnation": (int,),
    "env_id": (str,),
    "method": (str,),
    "update": (int,),
    "timesteps": (int,),
    "total_timesteps": (int,),
    "updates_per_s": (int, float),
    "rate_window_s": (int, float),
    "eval_return": (int, float, type(None)),
    "eval_update": (int, type(None)),
    "eval_timesteps": (int, type(None)),
    "workers": (int,),
    "wall_s": (int, float),
}


def encode_learner_status(status: LearnerStatus) -> bytes:
    """msgpack map of every field (nil for the eval fields before the first evaluation)."""
    if not isinstance(status, LearnerStatus):
        raise ProtocolError(f"expected a LearnerStatus, got {type(status).__name__}")
    return msgpack.packb({k: getattr(status, k) for k in LEARNER_FIELDS}, use_bin_type=True)


def decode_learner_status(data: Any) -> LearnerStatus:
    """Decode a learner status; anything invalid raises :class:`ProtocolError`."""
    what = "learner status"
    buf = require_bytes(data, what, MAX_LEARNER_STATUS_BYTES)
    obj = unpack_strict(
        buf, what, max_map_len=2 * len(LEARNER_FIELDS), max_str_len=MAX_LEARNER_STATUS_BYTES
    )
    if not isinstance(obj, dict):
        raise ProtocolError(f"{what}: expected a map, got {type(obj).__name__}")
    if set(obj) != set(LEARNER_FIELDS):
        missing = sorted(set(LEARNER_FIELDS) - set(obj))
        unknown = sorted(str(k) for k in set(obj) - set(LEARNER_FIELDS))
        raise ProtocolError(
            f"{what}: missing {missing}, unknown {unknown} (a learner of another version?)"
        )
    for name, types in _LEARNER_TYPES.items():
        if type(obj[name]) not in types:
            raise ProtocolError(f"{what}: {name} has type {type(obj[name]).__name__}")
    try:
        return LearnerStatus(**obj)
    except ProtocolError as exc:
        raise ProtocolError(f"{what}: {exc}") from None
