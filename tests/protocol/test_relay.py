"""A host relay's messages: batches joined without decoding, and the senders attachment."""

from __future__ import annotations

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dfd.protocol.errors import ProtocolError
from dfd.protocol.records import (
    MAX_BATCH_RECORDS,
    Result,
    decode_result_columns,
    decode_results,
    encode_result,
    encode_results,
)
from dfd.protocol.relay import (
    MAX_SLOT,
    Senders,
    batch_header,
    decode_senders,
    encode_senders,
    join_batches,
    relay_worker_id,
)
from tests.protocol.fuzz import mutate

records = st.builds(
    Result,
    reward=st.floats(allow_nan=False, allow_infinity=False, width=64),
    seed=st.none() | st.integers(-(2**40), 2**40),
    length=st.integers(1, 10**6),
    update=st.integers(0, 10**6),
)
batches = st.lists(st.lists(records, min_size=1, max_size=40), min_size=1, max_size=6)


@settings(max_examples=200, deadline=None)
@given(batches)
def test_joined_batches_decode_to_the_records_laid_end_to_end(parts):
    encoded = [encode_results(p) for p in parts]
    bodies = []
    for data, part in zip(encoded, parts, strict=True):
        n, start = batch_header(data)
        assert n == len(part)
        bodies.append((n, memoryview(data)[start:]))
    joined = join_batches(bodies)
    flat = [r for p in parts for r in p]
    assert decode_results(joined) == flat
    assert list(decode_result_columns(joined)) == flat


@pytest.mark.parametrize("n", [1, 15, 16, 65535 // 16, MAX_BATCH_RECORDS])
def test_the_array_header_of_any_batch_size_is_read_and_written(n):
    batch = [Result(float(i), i, 1 + i % 7, i % 3) for i in range(n)]
    data = encode_results(batch)
    count, start = batch_header(data)
    assert count == n and data[start:] == b"".join(encode_result(r) for r in batch)
    assert join_batches([(count, data[start:])]) == data


@pytest.mark.parametrize(
    ("data", "why"),
    [
        (b"", "bytes"),
        (b"\x91", "bytes"),
        (encode_result(Result(1.0, 1, 1, 0)), "first element"),  # a bare record, not a batch
        (b"\x90\x94", "1 to"),  # an empty array
        (b"\xa3abc", "header"),
        (b"\x92\x01\x02", "first element"),  # an array of ints
        (b"\xdd" + (MAX_BATCH_RECORDS + 1).to_bytes(4, "big") + b"\x94", "1 to"),
        (b"\xdc\x00", "header"),  # a cut array16 header
    ],
)
def test_what_is_not_a_result_batch_is_refused_from_its_header(data, why):
    with pytest.raises(ProtocolError, match=why):
        batch_header(data)


def test_senders_round_trip_and_name_workers_under_the_relay():
    data = encode_senders([0, 3, 0], [2, 1, 5], dropped=7)
    assert decode_senders(data, 8) == Senders((0, 3, 0), (2, 1, 5), 7)
    assert len(data) <= 12  # a few bytes a sender, not a worker id string each
    assert relay_worker_id("host-a.example.org-4242", 3) == "host-a.example.org-4242.3"
    with pytest.raises(ProtocolError):
        relay_worker_id("x" * 126, 17)  # over the 128 characters of a worker id


@pytest.mark.parametrize(
    ("obj", "records", "why"),
    [
        ([1, 0, [0], [2]], 3, "account for 2"),
        ([2, 0, [0], [3]], 3, "format"),
        ([True, 0, [0], [3]], 3, "format"),
        ([1, -1, [0], [3]], 3, "dropped"),
        ([1, 0.0, [0], [3]], 3, "dropped"),
        ([1, 0, [0, 1], [3]], 3, "one length"),
        ([1, 0, [], []], 0, "at least one"),
        ([1, 0, [MAX_SLOT + 1], [3]], 3, "slots"),
        ([1, 0, [False], [3]], 3, "slots"),
        ([1, 0, [0], [0]], 0, "counts"),
        ([1, 0, [0, 1], [4, -1]], 3, "counts"),
        ([1, 0, [0]], 3, "array"),
        ({"slots": [0]}, 3, "msgpack"),
    ],
)
def test_senders_that_do_not_fit_their_batch_are_refused(obj, records, why):
    with pytest.raises(ProtocolError, match=why):
        decode_senders(msgpack.packb(obj), records)


def test_senders_with_trailing_bytes_or_too_long_are_refused():
    good = encode_senders([0], [3])
    with pytest.raises(ProtocolError):
        decode_senders(good + b"\x00", 3)
    with pytest.raises(ProtocolError):
        decode_senders(encode_senders([0] * 9000, [1] * 9000), 9000)


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_any_bytes_as_senders_give_senders_or_a_protocol_error(data):
    raw = mutate(data.draw, encode_senders([0, 1, 2], [1, 1, 2], 3))
    try:
        senders = decode_senders(raw, 4)
    except ProtocolError:
        return
    assert sum(senders.counts) == 4 and len(senders.slots) == len(senders.counts)
