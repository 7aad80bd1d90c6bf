"""The learner's checkpoint: everything needed to resume a run bit for bit.

One portable `.npz` file (numpy's zip of `.npy` arrays, no pickled objects): arrays for θ, the θ
window, observation statistics, optimizer moments and pending results, plus one `meta` entry of
JSON text holding the scalars, the counters, the run config and the numpy bit-generator state.
Loading uses `allow_pickle=False`, so a file cannot execute code; anything malformed or foreign
raises `StateError`. Saving is atomic (temp file in the same directory, fsync, rename, fsync of
the directory): a crash leaves either the old checkpoint or the new one.

The pending results and the window are saved together because a pending result was paired with a
θ of the window by the learner that wrote the checkpoint; the resumed learner (a new incarnation)
keeps both, so the pairing stays exact (paper appendix: results beyond N wait for the next update).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import zipfile
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dfd.protocol.records import Result, ResultColumns

FORMAT = "dfd-learner-state"
VERSION = 1

_RNG_BIT_GENERATORS = ("PCG64", "PCG64DXSM", "Philox", "SFC64", "MT19937")
_OPT_PREFIX = "optimizer."
_FIXED_ARRAYS = {
    "meta": None,
    "theta": (np.float32, 1),
    "window_updates": (np.int64, 1),
    "window_thetas": (np.float32, 2),
    "obs_mean": (np.float64, 1),
    "obs_m2": (np.float64, 1),
    "pending_reward": (np.float64, 1),
    "pending_seed": (np.int64, 1),
    "pending_seed_none": (np.bool_, 1),
    "pending_length": (np.int64, 1),
    "pending_update": (np.int64, 1),
}
_OPTIONAL_ARRAYS = {"theta_target": (np.float32, 1), "last_grad": (np.float64, 1)}
_META_KEYS = {
    "format",
    "version",
    "run_id",
    "incarnation",
    "update",
    "timesteps",
    "optimizer",
    "optimizer_scalars",
    "obs_count",
    "rng_state",
    "counters",
    "config",
    "wall_s",
}
_INT64_MAX = 2**63 - 1


class StateError(ValueError):
    """A checkpoint that is corrupt, foreign, or inconsistent."""


@dataclass(eq=False)
class LearnerState:
    run_id: str
    incarnation: int
    """The incarnation that wrote the checkpoint (a resumed learner draws a new one)."""
    update: int
    timesteps: int
    theta: np.ndarray
    """float32 (d,): θ_update."""
    optimizer_name: str
    optimizer_state: dict[str, Any]
    """Optimizer.state_dict(): numpy arrays and python int/float scalars."""
    window_updates: np.ndarray
    """int64 (K,), strictly increasing."""
    window_thetas: np.ndarray
    """float32 (K, d)."""
    obs_count: float
    obs_mean: np.ndarray
    """float64 (obs_dim,)."""
    obs_m2: np.ndarray
    """float64 (obs_dim,)."""
    rng_state: str
    """JSON text of np.random.Generator.bit_generator.state (see `restore_rng`)."""
    counters: dict[str, int] = field(default_factory=dict)
    pending: Sequence[Result] = field(default_factory=list)
    """Pending results in arrival order (a list, or `ResultColumns` from the batcher)."""
    config: str = "{}"
    """JSON text: the run configuration and whatever else the service keeps."""
    wall_s: float = 0.0
    """Wall-clock seconds the run has trained so far."""
    theta_target: np.ndarray | None = None
    """float32 (d,): the optimizer's θ, which ``theta`` (the θ adopted from sign deltas, the one
    workers evaluate) follows; None when they are the same."""
    last_grad: np.ndarray | None = None
    """float64 (d,): the estimate of the last update (update − 1), for the next row's
    grad_cos_prev; None before the first update."""


def restore_rng(state: str | dict[str, Any]) -> np.random.Generator:
    """A Generator continuing the stream whose bit_generator.state is `state` (or its JSON)."""
    if isinstance(state, str):
        try:
            state = json.loads(state)
        except ValueError as e:
            raise StateError(f"rng_state is not valid JSON: {e}") from None
    name = state.get("bit_generator") if isinstance(state, dict) else None
    if name not in _RNG_BIT_GENERATORS:
        raise StateError(f"unsupported bit generator {name!r}")
    bit_generator = getattr(np.random, name)()
    try:
        bit_generator.state = state
    except (TypeError, ValueError, KeyError) as e:
        raise StateError(f"invalid {name} state: {e}") from None
    return np.random.Generator(bit_generator)


def save_state(path: str | os.PathLike[str], state: LearnerState) -> None:
    """Write `state` to `path` atomically."""
    arrays = _to_arrays(state)
    path = Path(path)
    directory = path.parent
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, allow_pickle=False, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    dir_fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def load_state(path: str | os.PathLike[str]) -> LearnerState:
    """Read a checkpoint written by `save_state`; StateError if it is not one."""
    try:
        loaded = np.load(path, allow_pickle=False)
        if not isinstance(loaded, np.lib.npyio.NpzFile):
            raise StateError(f"{path} holds a single array, not a learner checkpoint")
        with loaded as archive:
            arrays = {name: archive[name] for name in archive.files}
    except (FileNotFoundError, StateError):
        raise
    except (ValueError, EOFError, SyntaxError, zipfile.BadZipFile, zlib.error, OSError) as e:
        raise StateError(f"{path} is not a readable learner checkpoint: {e}") from None
    try:
        return _from_arrays(arrays)
    except StateError as e:
        raise StateError(f"{path}: {e}") from None


def _to_arrays(state: LearnerState) -> dict[str, np.ndarray]:
    _check_state(state)
    optimizer_scalars: dict[str, int | float] = {}
    arrays: dict[str, np.ndarray] = {}
    for key, value in state.optimizer_state.items():
        if isinstance(value, np.ndarray):
            arrays[_OPT_PREFIX + key] = value
        else:
            optimizer_scalars[key] = value
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "run_id": state.run_id,
        "incarnation": state.incarnation,
        "update": state.update,
        "timesteps": state.timesteps,
        "optimizer": state.optimizer_name,
        "optimizer_scalars": optimizer_scalars,
        "obs_count": state.obs_count,
        "rng_state": state.rng_state,
        "counters": state.counters,
        "config": state.config,
        "wall_s": state.wall_s,
    }
    try:
        meta_text = json.dumps(meta, sort_keys=True, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise StateError(f"state is not JSON-serializable: {e}") from None
    p = ResultColumns.from_results(state.pending)
    arrays.update(
        meta=np.array(meta_text),
        theta=state.theta,
        window_updates=state.window_updates,
        window_thetas=state.window_thetas,
        obs_mean=state.obs_mean,
        obs_m2=state.obs_m2,
        pending_reward=p.reward_n,
        pending_seed=p.seed_n,
        pending_seed_none=p.eval_n,
        pending_length=p.length_n,
        pending_update=p.update_n,
    )
    if state.theta_target is not None:
        arrays["theta_target"] = state.theta_target
    if state.last_grad is not None:
        arrays["last_grad"] = state.last_grad
    return arrays


def _from_arrays(arrays: dict[str, np.ndarray]) -> LearnerState:
    if "meta" not in arrays:
        raise StateError("no 'meta' entry: not a learner checkpoint")
    meta_arr = arrays["meta"]
    if meta_arr.shape != () or meta_arr.dtype.kind != "U":
        raise StateError("'meta' entry is not JSON text")
    try:
        meta = json.loads(str(meta_arr))
    except ValueError as e:
        raise StateError(f"'meta' entry is not valid JSON: {e}") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise StateError("not a learner checkpoint (wrong format tag)")
    if meta.get("version") != VERSION:
        raise StateError(f"unsupported checkpoint version {meta.get('version')!r}")
    if set(meta) != _META_KEYS:
        raise StateError(f"meta has keys {sorted(meta)}, expected {sorted(_META_KEYS)}")
    for name in set(arrays) - set(_FIXED_ARRAYS) - set(_OPTIONAL_ARRAYS):
        if not name.startswith(_OPT_PREFIX):
            raise StateError(f"unexpected entry {name!r}")
    for name, spec in (*_FIXED_ARRAYS.items(), *_OPTIONAL_ARRAYS.items()):
        if name not in arrays:
            if name in _OPTIONAL_ARRAYS:
                continue
            raise StateError(f"missing entry {name!r}")
        if spec is not None:
            dtype, ndim = spec
            a = arrays[name]
            if a.dtype != dtype or a.ndim != ndim:
                raise StateError(
                    f"entry {name!r} is {a.dtype} with {a.ndim} dims, expected {np.dtype(dtype)} "
                    f"with {ndim}"
                )
    n_pending = arrays["pending_reward"].shape[0]
    for name in ("pending_seed", "pending_seed_none", "pending_length", "pending_update"):
        if arrays[name].shape != (n_pending,):
            raise StateError(f"entry {name!r} does not match {n_pending} pending results")
    scalars = meta["optimizer_scalars"]
    if not isinstance(scalars, dict):
        raise StateError("'optimizer_scalars' is not a mapping")
    optimizer_state: dict[str, Any] = dict(scalars)
    for name, a in arrays.items():
        if name.startswith(_OPT_PREFIX):
            key = name[len(_OPT_PREFIX) :]
            if key in optimizer_state:
                raise StateError(f"optimizer key {key!r} is both a scalar and an array")
            optimizer_state[key] = a
    try:
        pending = [
            Result(
                reward=float(reward),
                seed=None if none else int(seed),
                length=int(length),
                update=int(update),
            )
            for reward, seed, none, length, update in zip(
                arrays["pending_reward"].tolist(),
                arrays["pending_seed"].tolist(),
                arrays["pending_seed_none"].tolist(),
                arrays["pending_length"].tolist(),
                arrays["pending_update"].tolist(),
                strict=True,
            )
        ]
    except (TypeError, ValueError) as e:
        raise StateError(f"invalid pending result: {e}") from None
    state = LearnerState(
        run_id=meta["run_id"],
        incarnation=meta["incarnation"],
        update=meta["update"],
        timesteps=meta["timesteps"],
        theta=arrays["theta"],
        optimizer_name=meta["optimizer"],
        optimizer_state=optimizer_state,
        window_updates=arrays["window_updates"],
        window_thetas=arrays["window_thetas"],
        obs_count=meta["obs_count"],
        obs_mean=arrays["obs_mean"],
        obs_m2=arrays["obs_m2"],
        rng_state=meta["rng_state"],
        counters=meta["counters"],
        pending=pending,
        config=meta["config"],
        wall_s=meta["wall_s"],
        theta_target=arrays.get("theta_target"),
        last_grad=arrays.get("last_grad"),
    )
    _check_state(state)
    return state


def _optional_vector(x: object, dtype: type, d: int) -> bool:
    """None, or a numpy vector of `dtype` and length `d`."""
    return x is None or (isinstance(x, np.ndarray) and x.dtype == dtype and x.shape == (d,))


def _check_state(s: LearnerState) -> None:
    def need(ok: bool, message: str) -> None:
        if not ok:
            raise StateError(message)

    def is_int(x: object) -> bool:
        return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))

    def is_real(x: object) -> bool:
        return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(
            x, (bool, np.bool_)
        )

    need(isinstance(s.run_id, str), "run_id must be a str")
    need(is_int(s.incarnation) and 0 <= s.incarnation <= _INT64_MAX, "bad incarnation")
    need(is_int(s.update) and s.update >= 0, "update must be an int >= 0")
    need(is_int(s.timesteps) and s.timesteps >= 0, "timesteps must be an int >= 0")
    need(
        isinstance(s.theta, np.ndarray) and s.theta.dtype == np.float32 and s.theta.ndim == 1,
        "theta must be a float32 vector",
    )
    d = s.theta.shape[0]
    need(
        _optional_vector(s.theta_target, np.float32, d),
        "theta_target must be a float32 vector of θ's dimension",
    )
    need(
        _optional_vector(s.last_grad, np.float64, d)
        and (s.last_grad is None or bool(np.all(np.isfinite(s.last_grad)))),
        "last_grad must be a finite float64 vector of θ's dimension",
    )
    need(isinstance(s.optimizer_name, str), "optimizer_name must be a str")
    need(isinstance(s.optimizer_state, dict), "optimizer_state must be a dict")
    for key, value in s.optimizer_state.items():
        need(isinstance(key, str) and key != "", "optimizer state keys must be non-empty str")
        if isinstance(value, np.ndarray):
            need(value.dtype.kind in "biuf", f"optimizer state {key!r} must be numeric")
        else:
            need(is_real(value), f"optimizer state {key!r} must be an array, int or float")
    u, w = s.window_updates, s.window_thetas
    need(
        isinstance(u, np.ndarray) and u.dtype == np.int64 and u.ndim == 1,
        "window_updates must be an int64 vector",
    )
    need(
        isinstance(w, np.ndarray) and w.dtype == np.float32 and w.ndim == 2,
        "window_thetas must be a float32 matrix",
    )
    need(w.shape[0] == u.shape[0], "window_updates and window_thetas disagree in length")
    need(u.size == 0 or w.shape[1] == d, "window θ rows do not match θ's dimension")
    need(bool(np.all(np.diff(u) > 0)), "window updates must be strictly increasing")
    need(u.size == 0 or (u[0] >= 0 and u[-1] <= s.update), "window updates out of range")
    need(is_real(s.obs_count) and s.obs_count >= 0, "obs_count must be a number >= 0")
    for name in ("obs_mean", "obs_m2"):
        a = getattr(s, name)
        need(
            isinstance(a, np.ndarray) and a.dtype == np.float64 and a.ndim == 1,
            f"{name} must be a float64 vector",
        )
    need(s.obs_mean.shape == s.obs_m2.shape, "obs_mean and obs_m2 disagree in shape")
    need(isinstance(s.rng_state, str), "rng_state must be JSON text")
    restore_rng(s.rng_state)
    need(isinstance(s.counters, dict), "counters must be a dict")
    for key, value in s.counters.items():
        need(isinstance(key, str) and is_int(value), f"counter {key!r} must be str -> int")
    need(isinstance(s.config, str), "config must be JSON text")
    try:
        json.loads(s.config)
    except ValueError as e:
        raise StateError(f"config is not valid JSON: {e}") from None
    need(is_real(s.wall_s) and math.isfinite(s.wall_s), "wall_s must be a finite number")
    # ResultColumns hold int64 arrays of valid records by construction.
    for r in () if isinstance(s.pending, ResultColumns) else s.pending:
        need(isinstance(r, Result), "pending entries must be Result records")
        need(r.seed is None or -_INT64_MAX - 1 <= r.seed <= _INT64_MAX, "seed exceeds int64")
        need(-_INT64_MAX - 1 <= r.length <= _INT64_MAX, "length exceeds int64")
        need(-_INT64_MAX - 1 <= r.update <= _INT64_MAX, "update exceeds int64")
