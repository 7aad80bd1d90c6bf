"""The result record a worker sends after each episode (paper §3.2, Algorithm 2).

A worker transmits R(α), ε, T and u: the return of the perturbed policy α = θ_u + σε, the
perturbation, the episode length and the update whose θ was perturbed. ε is sent as the offset of
its slice in the shared noise table (:mod:`dfd.protocol.noise`), and the sign of that *seed* selects
+ε or −ε, so ES's antithetic pairs θ_u ± σε (paper §2.2, appendix A.2) need no extra field:

====================  ==========================================
seed                  perturbation evaluated
====================  ==========================================
``k >= 0``            θ_u + σ ε_k, ε_k = table[k : k + d]
``-(k + 1) < 0``      θ_u − σ ε_k
``None`` (nil)        θ_u itself: an evaluation episode
====================  ==========================================

Wire form: a msgpack array of exactly four values ``[reward, seed, length, update]``. The reward is
packed as a float32 when float32 holds it exactly and as a float64 otherwise (lossless either way);
ints use msgpack's smallest encoding, so a typical record (float64 reward, seed < 2**32, length and
update < 2**16) is 21 bytes. A batch is a msgpack array of such 4-arrays, for a worker that finishes
several episodes at once.

Decoding is strict and raises only :class:`ProtocolError`: the reward must be a finite number (an
int is accepted, a bool is not), the seed an int64 or nil, the length an int >= 1, the update an
int >= 0, with no trailing bytes and within the size limits below.

:class:`ResultColumns` holds many records as four numpy arrays, for a receiver that validates and
batches thousands of records per second: :func:`decode_result_columns` accepts exactly what
:func:`decode_results` accepts (same records, same :class:`ProtocolError` otherwise) without a
Python object per record, and a ``ResultColumns`` is also a read-only sequence of ``Result``.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any, overload

import msgpack
import numpy as np

from dfd.protocol.errors import (
    INT64_MAX,
    INT64_MIN,
    ProtocolError,
    require_bytes,
    require_float,
    require_int,
    unpack_strict,
)

__all__ = [
    "MAX_BATCH_BYTES",
    "MAX_BATCH_RECORDS",
    "MAX_RECORD_BYTES",
    "Result",
    "ResultColumns",
    "columns_from_fields",
    "decode_result",
    "decode_result_columns",
    "decode_results",
    "encode_result",
    "encode_results",
    "result_fields",
    "signed_seed",
    "split_seed",
]

MAX_RECORD_BYTES = 64
"""Largest accepted single record. The largest valid record, every field at 9 bytes under a 5-byte
array header, is 41 bytes."""

MAX_BATCH_RECORDS = 4096
"""Most records in one batch message."""

MAX_BATCH_BYTES = MAX_BATCH_RECORDS * MAX_RECORD_BYTES
"""Largest accepted batch message (256 KiB)."""

_isfinite = math.isfinite
_I64_LO, _I64_HI = INT64_MIN, INT64_MAX
_F32 = struct.Struct(">f")
_F64 = struct.Struct(">d")
_NIL = b"\xc0"
_FIXARRAY4 = b"\x94"


@dataclass(frozen=True, slots=True)
class Result:
    """One episode's outcome; constructing an invalid one raises :class:`ProtocolError`."""

    reward: float
    """R(α), the episode's undiscounted return; finite."""
    seed: int | None
    """Signed noise seed (see :func:`signed_seed`); None for an evaluation episode on θ_u."""
    length: int
    """T >= 1, the number of environment steps in the episode."""
    update: int
    """u >= 0, the update whose θ was perturbed (or evaluated)."""

    def __post_init__(self) -> None:
        # Fast path for what the decoder produces: exact Python types, in range.
        if (
            type(self.reward) is float
            and _isfinite(self.reward)
            and (self.seed is None or (type(self.seed) is int and _I64_LO <= self.seed <= _I64_HI))
            and type(self.length) is int
            and 1 <= self.length <= _I64_HI
            and type(self.update) is int
            and 0 <= self.update <= _I64_HI
        ):
            return
        object.__setattr__(self, "reward", require_float(self.reward, "reward"))
        if self.seed is not None:
            object.__setattr__(self, "seed", require_int(self.seed, "seed", INT64_MIN, INT64_MAX))
        object.__setattr__(self, "length", require_int(self.length, "length", 1, INT64_MAX))
        object.__setattr__(self, "update", require_int(self.update, "update", 0, INT64_MAX))

    @property
    def is_eval(self) -> bool:
        """True for an evaluation episode of θ_u itself (no perturbation)."""
        return self.seed is None


def signed_seed(offset: int, sign: int) -> int:
    """The seed of ``sign * ε`` at noise-table ``offset``: +1 -> offset, -1 -> -(offset + 1)."""
    offset = require_int(offset, "noise offset", 0, INT64_MAX)
    if isinstance(sign, bool) or sign not in (1, -1):
        raise ProtocolError(f"sign must be +1 or -1, got {sign!r}")
    return offset if sign == 1 else -(offset + 1)


def split_seed(seed: int) -> tuple[int, int]:
    """Inverse of :func:`signed_seed`: ``(offset, sign)``."""
    seed = require_int(seed, "seed", INT64_MIN, INT64_MAX)
    if seed >= 0:
        return seed, 1
    return -seed - 1, -1


def _pack_reward(reward: float) -> bytes:
    try:
        packed = _F32.pack(reward)
    except OverflowError:  # outside float32's range
        packed = b""
    if packed and _F32.unpack(packed)[0] == reward:
        return b"\xca" + packed
    return b"\xcb" + _F64.pack(reward)


def _pack_record(r: Result) -> bytes:
    if not isinstance(r, Result):
        raise ProtocolError(f"expected a Result, got {type(r).__name__}")
    seed = _NIL if r.seed is None else msgpack.packb(r.seed)
    return (
        _FIXARRAY4
        + _pack_reward(r.reward)
        + seed
        + msgpack.packb(r.length)
        + msgpack.packb(r.update)
    )


def encode_result(r: Result) -> bytes:
    """One record as msgpack ``[reward, seed, length, update]``."""
    return _pack_record(r)


def encode_results(rs: Sequence[Result]) -> bytes:
    """A batch of 1 to :data:`MAX_BATCH_RECORDS` records as a msgpack array of 4-arrays."""
    n = len(rs)
    if not 1 <= n <= MAX_BATCH_RECORDS:
        raise ProtocolError(f"a result batch holds 1 to {MAX_BATCH_RECORDS} records, got {n}")
    return msgpack.Packer().pack_array_header(n) + b"".join(_pack_record(r) for r in rs)


def _record_from_obj(obj: Any, what: str) -> Result:
    if type(obj) is not list or len(obj) != 4:
        got = f"an array of {len(obj)}" if type(obj) is list else type(obj).__name__
        raise ProtocolError(
            f"{what}: expected an array of 4 fields [reward, seed, length, update], got {got}"
        )
    reward, seed, length, update = obj
    if type(reward) not in (int, float):
        raise ProtocolError(f"{what}: reward must be a number, got {type(reward).__name__}")
    if seed is not None and type(seed) is not int:
        raise ProtocolError(f"{what}: seed must be an int or nil, got {type(seed).__name__}")
    try:
        return Result(reward, seed, length, update)
    except ProtocolError as e:
        raise ProtocolError(f"{what}: {e}") from None


def decode_result(data: bytes) -> Result:
    """Decode one record; anything but a valid record raises :class:`ProtocolError`."""
    buf = require_bytes(data, "result record", MAX_RECORD_BYTES)
    # Arrays a little longer than 4 still unpack, so a wrong arity gets its own message.
    obj = unpack_strict(buf, "result record", max_array_len=16)
    return _record_from_obj(obj, "result record")


def decode_results(data: bytes) -> list[Result]:
    """Decode a batch, or a single bare record (returned as a one-element list)."""
    buf = require_bytes(data, "result batch", MAX_BATCH_BYTES)
    obj = unpack_strict(buf, "result batch", max_array_len=MAX_BATCH_RECORDS)
    if type(obj) is list and obj and type(obj[0]) is list:
        return [_record_from_obj(rec, f"result batch record {i}") for i, rec in enumerate(obj)]
    if type(obj) is list and not obj:
        raise ProtocolError("result batch: empty batch (a batch holds at least one record)")
    if len(buf) > MAX_RECORD_BYTES:
        raise ProtocolError(
            f"result record: {len(buf)} bytes is over the limit of {MAX_RECORD_BYTES} bytes"
        )
    return [_record_from_obj(obj, "result record")]


class ResultColumns(Sequence[Result]):
    """Records as columns: ``reward_n`` float64, ``seed_n`` int64 (0 where ``eval_n``),
    ``eval_n`` bool (seed None), ``length_n`` and ``update_n`` int64, all of one length.

    A sequence of :class:`Result` (built on access; equal to any sequence of the same records).
    The arrays are trusted to hold valid records: build one with :meth:`from_results`,
    :func:`decode_result_columns` or by slicing another.
    """

    __slots__ = ("eval_n", "length_n", "reward_n", "seed_n", "update_n")

    def __init__(
        self,
        reward_n: np.ndarray,
        seed_n: np.ndarray,
        eval_n: np.ndarray,
        length_n: np.ndarray,
        update_n: np.ndarray,
    ) -> None:
        self.reward_n = reward_n
        self.seed_n = seed_n
        self.eval_n = eval_n
        self.length_n = length_n
        self.update_n = update_n

    @classmethod
    def from_results(cls, results: Sequence[Result]) -> ResultColumns:
        if isinstance(results, ResultColumns):
            return results
        n = len(results)
        return cls(
            np.fromiter((r.reward for r in results), np.float64, n),
            np.fromiter((0 if r.seed is None else r.seed for r in results), np.int64, n),
            np.fromiter((r.seed is None for r in results), np.bool_, n),
            np.fromiter((r.length for r in results), np.int64, n),
            np.fromiter((r.update for r in results), np.int64, n),
        )

    @classmethod
    def empty(cls) -> ResultColumns:
        f, i = np.zeros(0, np.float64), np.zeros(0, np.int64)
        return cls(f, i, np.zeros(0, np.bool_), i.copy(), i.copy())

    def select(self, index: Any) -> ResultColumns:
        """The records at ``index`` (a slice, a bool mask or an index array), as columns."""
        return ResultColumns(
            self.reward_n[index],
            self.seed_n[index],
            self.eval_n[index],
            self.length_n[index],
            self.update_n[index],
        )

    def __len__(self) -> int:
        return self.reward_n.shape[0]

    @overload
    def __getitem__(self, i: int) -> Result: ...
    @overload
    def __getitem__(self, i: slice) -> list[Result]: ...
    def __getitem__(self, i):
        if isinstance(i, slice):
            return list(self.select(i))
        i = range(len(self))[i]  # IndexError, negative indices
        seed = None if self.eval_n[i] else int(self.seed_n[i])
        return Result(float(self.reward_n[i]), seed, int(self.length_n[i]), int(self.update_n[i]))

    def __iter__(self) -> Iterator[Result]:
        for reward, seed, is_eval, length, update in zip(
            self.reward_n.tolist(),
            self.seed_n.tolist(),
            self.eval_n.tolist(),
            self.length_n.tolist(),
            self.update_n.tolist(),
            strict=True,
        ):
            yield Result(reward, None if is_eval else seed, length, update)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Sequence) or isinstance(other, (str, bytes)):
            return NotImplemented
        return len(self) == len(other) and list(self) == list(other)

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        return f"ResultColumns({list(self)!r})"


_INT_ONLY = {int}
_FLOAT_ONLY = {float}
_SEED_TYPES = {int, type(None)}


def columns_from_fields(
    rewards: Sequence, seeds: Sequence, lengths: Sequence, updates: Sequence
) -> ResultColumns | None:
    """The columns of records whose fields have the types :func:`result_fields` checks, when
    every value is valid (finite reward, length ≥ 1, update ≥ 0, ints in int64); else None."""
    n = len(rewards)
    try:
        reward_n = np.fromiter(rewards, np.float64, n)
        length_n = np.fromiter(lengths, np.int64, n)
        update_n = np.fromiter(updates, np.int64, n)
        if None in seeds:
            eval_n = np.fromiter((s is None for s in seeds), np.bool_, n)
            seed_n = np.fromiter((0 if s is None else s for s in seeds), np.int64, n)
        else:
            eval_n = np.zeros(n, np.bool_)
            seed_n = np.fromiter(seeds, np.int64, n)
    except OverflowError:  # an int outside int64
        return None
    if not (np.isfinite(reward_n).all() and length_n.min() >= 1 and update_n.min() >= 0):
        return None
    return ResultColumns(reward_n, seed_n, eval_n, length_n, update_n)


def result_fields(data: bytes) -> tuple[tuple, tuple, tuple, tuple] | None:
    """The (rewards, seeds, lengths, updates) of a batch message whose records have the common
    field types (float rewards, int lengths and updates, int or nil seeds), without checking
    their values; None for anything else (a bare record, other types, bytes that do not unpack),
    which :func:`decode_results` then decides. :func:`columns_from_fields` checks the values, on
    the fields of one message or of many messages laid end to end."""
    if not isinstance(data, (bytes, bytearray, memoryview)) or len(data) > MAX_BATCH_BYTES:
        return None
    try:
        obj = unpack_strict(bytes(data), "result batch", max_array_len=MAX_BATCH_RECORDS)
    except ProtocolError:
        return None
    if type(obj) is list and len(obj) == 1:  # one record: the common case, checked directly
        rec = obj[0]
        if type(rec) is not list or len(rec) != 4:
            return None
        reward, seed, length, update = rec
        if not (
            type(reward) is float
            and type(length) is int
            and type(update) is int
            and (seed is None or type(seed) is int)
        ):
            return None
        return (reward,), (seed,), (length,), (update,)
    if not (type(obj) is list and obj and set(map(type, obj)) == {list}):
        return None
    try:
        fields = tuple(zip(*obj, strict=True))
    except ValueError:  # records of different arities
        return None
    if len(fields) != 4:
        return None
    rewards, seeds, lengths, updates = fields
    if not (
        set(map(type, rewards)) == _FLOAT_ONLY
        and set(map(type, lengths)) == _INT_ONLY
        and set(map(type, updates)) == _INT_ONLY
        and set(map(type, seeds)) <= _SEED_TYPES
    ):
        return None
    return rewards, seeds, lengths, updates


def decode_result_columns(data: bytes) -> ResultColumns:
    """Like :func:`decode_results` (same records accepted, same errors), as columns.

    Batches of float rewards and int fields in int64 range take a vectorised path; anything
    else (int rewards, a bare record, an invalid field) is decided by :func:`decode_results`.
    """
    buf = require_bytes(data, "result batch", MAX_BATCH_BYTES)
    fields = result_fields(buf)
    if fields is not None:
        cols = columns_from_fields(*fields)
        if cols is not None:
            return cols
    return ResultColumns.from_results(decode_results(buf))
