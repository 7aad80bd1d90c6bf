"""A host relay's result messages: many rollout processes' batches as one (paper §3.2's results
channel, at scale).

A learner pays for every message it takes in, whatever its size (docs/performance.md, "The cost
of a message"): hundreds of one-env workers that each send their episodes as they end bound it
by messages, not by results. The `dfd-worker` parent of a host's rollout processes therefore
relays their results: each process puts its batches on the host-local key
``dfd/<run>/relay/<inc>/<slot>`` (:meth:`~dfd.protocol.keys.Keys.relay_for`), which only the
relay subscribes to, and the relay sends what came in meanwhile as one ordinary result batch on
``dfd/<run>/results/<inc>/<relay>``, about once a millisecond.

The payload stays a batch of 4-field records (:mod:`.records`), so a learner that ignores the
rest still takes every result in. What the relay adds travels as the message's Zenoh
*attachment*, the *senders*: a msgpack array ``[1, dropped, slots, counts]`` where ``slots[j]``
sent the next ``counts[j]`` records of the batch, in order, and ``dropped`` counts the results
the relay had to drop since its last message (its buffer was full while the link upstream was
blocked). Slot ``s`` of relay ``<relay>`` is the worker ``<relay>.<s>``
(:func:`relay_worker_id`), the id under which that process also reports its status, so a
learner's per-worker figures are the same with or without a relay. Three small ints a sender:
the records' own bytes dominate, unlike a worker id string per sender would.

The relay does not decode the records it forwards: :func:`batch_header` reads a batch's array
header and :func:`join_batches` lays the records of several batches end to end under one new
header.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import msgpack

from dfd.protocol.errors import INT64_MAX, ProtocolError, require_bytes, unpack_strict
from dfd.protocol.keys import validate_worker_id
from dfd.protocol.records import MAX_BATCH_BYTES, MAX_BATCH_RECORDS

__all__ = [
    "MAX_SENDERS_BYTES",
    "MAX_SLOT",
    "SENDERS_FORMAT",
    "Senders",
    "batch_header",
    "decode_senders",
    "encode_senders",
    "join_batches",
    "relay_worker_id",
]

SENDERS_FORMAT = 1
"""First element of a senders attachment."""
MAX_SLOT = 2**16 - 1
"""Largest rollout-process slot a relay names (a host's processes are numbered from 0)."""
MAX_SENDERS_BYTES = 16 + 2 * MAX_BATCH_RECORDS * 4
"""Largest accepted senders attachment: a sender per record of a full batch, each slot and count
a msgpack uint16 (3 bytes) or less, under a few header bytes."""


_INT = {int}


@dataclass(frozen=True, slots=True)
class Senders:
    """Who sent the records of a relayed batch: ``slots[j]`` the next ``counts[j]`` of them."""

    slots: tuple[int, ...]
    counts: tuple[int, ...]
    dropped: int = 0
    """Results the relay dropped since its previous message (counted, not sent)."""


def relay_worker_id(relay: str, slot: int) -> str:
    """The worker id of rollout process `slot` behind relay `relay` (``<relay>.<slot>``)."""
    return validate_worker_id(f"{relay}.{slot}")


def encode_senders(slots: Sequence[int], counts: Sequence[int], dropped: int = 0) -> bytes:
    """The attachment of a relayed batch; consecutive records of one slot are one sender."""
    return msgpack.packb([SENDERS_FORMAT, int(dropped), list(slots), list(counts)])


def decode_senders(data: bytes, records: int) -> Senders:
    """Parse a senders attachment for a batch of `records` records; strict, ProtocolError only:
    format 1, a dropped count >= 0, as many slots (ints in [0, MAX_SLOT]) as counts (ints >= 1),
    and counts that add up to exactly `records`."""
    buf = require_bytes(data, "relay senders", MAX_SENDERS_BYTES)
    obj = unpack_strict(buf, "relay senders", max_array_len=MAX_BATCH_RECORDS)
    if type(obj) is not list or len(obj) != 4:
        raise ProtocolError("relay senders must be an array [format, dropped, slots, counts]")
    fmt, dropped, slots, counts = obj
    if fmt != SENDERS_FORMAT or type(fmt) is not int:
        raise ProtocolError(f"relay senders: unknown format {fmt!r} (this side reads 1)")
    if type(dropped) is not int or not 0 <= dropped <= INT64_MAX:
        raise ProtocolError(f"relay senders: dropped must be an int >= 0, got {dropped!r}")
    if type(slots) is not list or type(counts) is not list or len(slots) != len(counts):
        raise ProtocolError("relay senders: slots and counts must be arrays of one length")
    if not slots:
        raise ProtocolError("relay senders: a relayed batch names at least one sender")
    if set(map(type, slots)) != _INT or not 0 <= min(slots) <= max(slots) <= MAX_SLOT:
        raise ProtocolError(f"relay senders: slots must be ints in [0, {MAX_SLOT}]")
    if set(map(type, counts)) != _INT or min(counts) < 1:
        raise ProtocolError("relay senders: counts must be ints >= 1")
    total = sum(counts)
    if total != records:
        raise ProtocolError(f"relay senders account for {total} records, the batch holds {records}")
    return Senders(tuple(slots), tuple(counts), dropped)


def batch_header(data: bytes | memoryview) -> tuple[int, int]:
    """(records declared, offset of the first record) of a result batch, from its msgpack array
    header alone; ProtocolError if `data` does not start with the header of a non-empty array
    of at most MAX_BATCH_RECORDS arrays."""
    n = len(data)
    if n < 2 or n > MAX_BATCH_BYTES:
        raise ProtocolError(f"a result batch is 2 to {MAX_BATCH_BYTES} bytes, got {n}")
    b = data[0]
    if 0x90 <= b <= 0x9F:
        count, start = b & 0x0F, 1
    elif b == 0xDC and n >= 3:
        count, start = int.from_bytes(data[1:3], "big"), 3
    elif b == 0xDD and n >= 5:
        count, start = int.from_bytes(data[1:5], "big"), 5
    else:
        raise ProtocolError("not a result batch: no msgpack array header")
    if not 1 <= count <= MAX_BATCH_RECORDS:
        raise ProtocolError(f"a result batch holds 1 to {MAX_BATCH_RECORDS} records, not {count}")
    if start >= n:
        raise ProtocolError("a result batch without records")
    first = data[start]
    if not (0x90 <= first <= 0x9F or first in (0xDC, 0xDD)):
        raise ProtocolError("not a result batch: its first element is not an array")
    return count, start


def _array_header(count: int) -> bytes:
    if count <= 15:
        return bytes((0x90 | count,))
    if count <= 0xFFFF:
        return b"\xdc" + count.to_bytes(2, "big")
    return b"\xdd" + count.to_bytes(4, "big")


def join_batches(parts: Sequence[tuple[int, bytes | memoryview]]) -> bytes:
    """One batch of the records of `parts`, each (record count, its records' bytes without the
    array header), in order. The caller keeps the total within MAX_BATCH_RECORDS and
    MAX_BATCH_BYTES."""
    total = sum(n for n, _ in parts)
    return b"".join([_array_header(total), *(body for _, body in parts)])
