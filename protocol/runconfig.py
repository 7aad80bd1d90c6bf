"""The run config: what a worker fetches from the learner before it evaluates anything.

Everything a worker must agree on with the learner beyond θ itself (paper Algorithm 2's "Input:
σ", plus the env, the policy's shape, the method and the noise table): with it, a worker started
with nothing but the learner's address can join a run. The learner answers queries on
``dfd/<run>/config`` (:mod:`.keys`) with :func:`encode_run_config`.

Wire form: a msgpack map whose keys are exactly the field names below; ``hidden`` is an array of
ints and ``env_kwargs`` a map of str to int, float, bool or str. Decoding is strict: a missing or
unknown key, a value of the wrong type (a bool is never an int, an int is accepted for a float)
or out of range raises :class:`ProtocolError`.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, fields
from typing import Any

import msgpack

from dfd.protocol.errors import (
    INT64_MAX,
    INT64_MIN,
    ProtocolError,
    require_bytes,
    require_float,
    require_int,
    unpack_strict,
)
from dfd.protocol.keys import validate_run_id
from dfd.protocol.noise import MAX_TABLE_SIZE
from dfd.protocol.policy import KINDS, MAX_LAYER_WIDTH

__all__ = [
    "ANTITHETIC_METHODS",
    "MAX_RUN_CONFIG_BYTES",
    "METHODS",
    "RunConfig",
    "decode_run_config",
    "encode_run_config",
]

METHODS = ("dfd", "fd", "es", "ars")
ANTITHETIC_METHODS = ("es", "ars")
"""Methods whose workers evaluate antithetic pairs: θ_u + σε, then θ_u − σε with the same ε."""
MAX_RUN_CONFIG_BYTES = 64 * 1024
MAX_ENV_KWARGS = 64
MAX_STR_LEN = 1024
MAX_LAYERS = 16

EnvKwarg = int | float | bool | str


_DIGEST = re.compile(r"[0-9a-f]{32}")


def _require_str(value: Any, what: str, max_len: int = MAX_STR_LEN) -> str:
    if type(value) is not str:
        raise ProtocolError(f"{what} must be a str, got {type(value).__name__}")
    if not 1 <= len(value) <= max_len:
        raise ProtocolError(f"{what} must have 1 to {max_len} characters, got {len(value)}")
    return value


def _require_choice(value: Any, what: str, choices: tuple[str, ...]) -> str:
    if type(value) is not str or value not in choices:
        raise ProtocolError(f"{what} must be one of {', '.join(choices)}; got {value!r}")
    return value


def _env_kwargs(value: Any) -> dict[str, EnvKwarg]:
    if not isinstance(value, dict):
        raise ProtocolError(
            f"env_kwargs must be a map of str to values, got {type(value).__name__}"
        )
    if len(value) > MAX_ENV_KWARGS:
        raise ProtocolError(f"env_kwargs has {len(value)} entries, over {MAX_ENV_KWARGS}")
    out: dict[str, EnvKwarg] = {}
    for k, v in value.items():
        if type(k) is not str or not k.isidentifier() or len(k) > 64:
            raise ProtocolError(f"env_kwargs keys must be Python identifiers, got {k!r}")
        what = f"env_kwargs[{k!r}]"
        if type(v) is bool:
            out[k] = v
        elif type(v) is int:
            out[k] = require_int(v, what, INT64_MIN, INT64_MAX)
        elif type(v) is float:
            if not math.isfinite(v):
                raise ProtocolError(f"{what} must be finite, got {v}")
            out[k] = v
        elif type(v) is str:
            if len(v) > MAX_STR_LEN:
                raise ProtocolError(f"{what} is longer than {MAX_STR_LEN} characters")
            out[k] = v
        else:
            raise ProtocolError(
                f"{what} must be an int, float, bool or str, got {type(v).__name__}"
            )
    return out


def _hidden(value: Any) -> tuple[int, ...]:
    if not isinstance(value, (tuple, list)):
        raise ProtocolError(f"hidden must be a sequence of ints, got {type(value).__name__}")
    if len(value) > MAX_LAYERS:
        raise ProtocolError(f"hidden has {len(value)} layers, over {MAX_LAYERS}")
    return tuple(require_int(h, "hidden width", 1, MAX_LAYER_WIDTH) for h in value)


@dataclass(frozen=True)
class RunConfig:
    """One run's settings, as the learner serves them; constructing an invalid one raises."""

    run_id: str
    """The run's id, the ``<run>`` of every key."""
    incarnation: int
    """The serving learner process's incarnation; results go to ``results/<incarnation>``."""
    env_id: str
    """gymnasium env id, e.g. "Hopper-v5"."""
    env_kwargs: dict[str, EnvKwarg]
    """Extra ``gymnasium.make`` keyword arguments."""
    policy_kind: str
    """"gaussian-mlp", "mlp" or "linear" (:mod:`.policy`)."""
    hidden: tuple[int, ...]
    """Hidden layer widths."""
    sigma: float
    """Perturbation scale σ, > 0."""
    method: str
    """"dfd", "fd", "es" or "ars" (es and ars: workers evaluate antithetic pairs θ_u ± σε)."""
    noise_seed: int
    """Seed of the shared noise table."""
    noise_size: int
    """Entries of the shared noise table."""
    noise_digest: str
    """:meth:`NoiseTable.digest` of the learner's table (32 hex digits). A worker whose own table
    differs (a corrupt file, or a numpy that draws other streams) must not work for this run:
    its seeds would name other ε than the learner's."""
    eval_episodes: int
    """Evaluation episodes of θ_u per evaluation (0: none)."""
    eval_every: int
    """θ_u is evaluated every this many updates, >= 1."""
    obs_clip: float
    """Normalized observations are clipped to ±obs_clip, > 0."""
    obs_stat_every_s: float
    """Seconds between a worker's observation deltas, > 0."""
    max_staleness: int
    """Results more than this many updates behind θ_u are dropped by the learner, >= 0."""
    batch_size: int
    """Results per update, N >= 1."""

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        validate_run_id(self.run_id)
        set_(self, "incarnation", require_int(self.incarnation, "incarnation", 0, INT64_MAX))
        _require_str(self.env_id, "env_id", 256)
        set_(self, "env_kwargs", _env_kwargs(self.env_kwargs))
        _require_choice(self.policy_kind, "policy_kind", KINDS)
        set_(self, "hidden", _hidden(self.hidden))
        set_(self, "sigma", require_float(self.sigma, "sigma", positive=True))
        _require_choice(self.method, "method", METHODS)
        set_(self, "noise_seed", require_int(self.noise_seed, "noise_seed", 0, INT64_MAX))
        set_(self, "noise_size", require_int(self.noise_size, "noise_size", 1, MAX_TABLE_SIZE))
        _require_str(self.noise_digest, "noise_digest", 32)
        if not _DIGEST.fullmatch(self.noise_digest):
            raise ProtocolError(
                f"noise_digest must be 32 lowercase hex digits, got {self.noise_digest!r}"
            )
        set_(self, "eval_episodes", require_int(self.eval_episodes, "eval_episodes", 0, 2**20))
        set_(self, "eval_every", require_int(self.eval_every, "eval_every", 1, INT64_MAX))
        set_(self, "obs_clip", require_float(self.obs_clip, "obs_clip", positive=True))
        every = require_float(self.obs_stat_every_s, "obs_stat_every_s", positive=True)
        set_(self, "obs_stat_every_s", every)
        set_(self, "max_staleness", require_int(self.max_staleness, "max_staleness", 0, INT64_MAX))
        set_(self, "batch_size", require_int(self.batch_size, "batch_size", 1, INT64_MAX))

    @property
    def antithetic(self) -> bool:
        """Whether workers evaluate each ε as a pair, θ_u + σε and then θ_u − σε."""
        return self.method in ANTITHETIC_METHODS


FIELDS = tuple(f.name for f in fields(RunConfig))
_INT_FIELDS = {
    "incarnation",
    "noise_seed",
    "noise_size",
    "eval_episodes",
    "eval_every",
    "max_staleness",
    "batch_size",
}
_FLOAT_FIELDS = {"sigma", "obs_clip", "obs_stat_every_s"}


def encode_run_config(cfg: RunConfig) -> bytes:
    """msgpack map of every field."""
    if not isinstance(cfg, RunConfig):
        raise ProtocolError(f"expected a RunConfig, got {type(cfg).__name__}")
    m = {name: getattr(cfg, name) for name in FIELDS}
    m["hidden"] = list(cfg.hidden)
    return msgpack.packb(m, use_bin_type=True)


def decode_run_config(data: bytes) -> RunConfig:
    """Decode a run config; anything invalid raises :class:`ProtocolError`."""
    buf = require_bytes(data, "run config", MAX_RUN_CONFIG_BYTES)
    obj = unpack_strict(
        buf,
        "run config",
        max_map_len=MAX_ENV_KWARGS + len(FIELDS),
        max_array_len=MAX_LAYERS + 1,
        max_str_len=MAX_STR_LEN,
        max_bin_len=MAX_STR_LEN,  # never valid, but then rejected with a message naming the field
    )
    if not isinstance(obj, dict):
        raise ProtocolError(f"run config: expected a map, got {type(obj).__name__}")
    missing = [k for k in FIELDS if k not in obj]
    unknown = sorted(str(k) for k in obj if k not in FIELDS)
    if missing or unknown:
        parts = []
        if missing:
            parts.append(f"missing {', '.join(missing)}")
        if unknown:
            parts.append(f"unknown {', '.join(unknown)}")
        raise ProtocolError(f"run config: {'; '.join(parts)} (a learner of another version?)")
    for name in _INT_FIELDS:
        if type(obj[name]) is not int:
            raise ProtocolError(
                f"run config: {name} must be an int, got {type(obj[name]).__name__}"
            )
    for name in _FLOAT_FIELDS:
        if type(obj[name]) not in (int, float):
            raise ProtocolError(
                f"run config: {name} must be a number, got {type(obj[name]).__name__}"
            )
    if type(obj["hidden"]) is not list:
        raise ProtocolError(
            f"run config: hidden must be an array, got {type(obj['hidden']).__name__}"
        )
    try:
        return RunConfig(**obj)
    except ProtocolError as e:
        raise ProtocolError(f"run config: {e}") from None
