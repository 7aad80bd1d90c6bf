"""Result records: exact round trips, compact encoding, strict decoding of any byte string."""

from __future__ import annotations

import math
import struct

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dfd.protocol.errors import INT64_MAX, INT64_MIN, ProtocolError
from dfd.protocol.records import (
    MAX_BATCH_BYTES,
    MAX_BATCH_RECORDS,
    MAX_RECORD_BYTES,
    Result,
    ResultColumns,
    decode_result,
    decode_result_columns,
    decode_results,
    encode_result,
    encode_results,
    signed_seed,
    split_seed,
)
from tests.protocol.fuzz import mutate

rewards = st.floats(allow_nan=False, allow_infinity=False) | st.integers(-(2**53), 2**53)
seeds = st.none() | st.integers(INT64_MIN, INT64_MAX)
results = st.builds(
    Result,
    reward=rewards,
    seed=seeds,
    length=st.integers(1, INT64_MAX),
    update=st.integers(0, INT64_MAX),
)
# Records as a worker really produces them: small seeds, realistic lengths and updates.
typical = st.builds(
    Result,
    reward=st.floats(-1e5, 1e5),
    seed=st.none() | st.integers(-(2**26), 2**26 - 1),
    length=st.integers(1, 1000),
    update=st.integers(0, 5000),
)


def _bits(x: float) -> bytes:
    return struct.pack(">d", x)


def _same(a: Result, b: Result) -> bool:
    # Compare rewards bit for bit so -0.0 and 0.0 are told apart.
    return (_bits(a.reward), a.seed, a.length, a.update) == (
        _bits(b.reward),
        b.seed,
        b.length,
        b.update,
    )


@settings(max_examples=500, deadline=None)
@given(results)
def test_round_trip_is_exact(r: Result) -> None:
    data = encode_result(r)
    assert len(data) <= MAX_RECORD_BYTES
    assert _same(decode_result(data), r)
    assert _same(decode_results(data)[0], r)
    # The wire form is plain msgpack: any msgpack reader sees the four values.
    reward, seed, length, update = msgpack.unpackb(data)
    assert (reward, seed, length, update) == (r.reward, r.seed, r.length, r.update)


@settings(max_examples=500, deadline=None)
@given(results)
def test_reward_packed_as_float32_exactly_when_lossless(r: Result) -> None:
    data = encode_result(r)
    with np.errstate(over="ignore"):
        f32_exact = float(np.float32(r.reward)) == r.reward
    assert data[1] == (0xCA if f32_exact else 0xCB)
    # Ints use msgpack's smallest form: the rest of the record is what msgpack itself writes.
    head = 5 if f32_exact else 9
    assert data[1 + head :] == b"".join(msgpack.packb(v) for v in (r.seed, r.length, r.update))


@settings(max_examples=300, deadline=None)
@given(typical)
def test_typical_records_fit_in_24_bytes(r: Result) -> None:
    assert len(encode_result(r)) <= 24


@pytest.mark.parametrize(
    "r",
    [
        Result(1234.5678, 2**26, 1000, 5000),
        Result(1234.5678, -(2**26), 1000, 5000),
        Result(-3.25, 0, 1, 0),
        Result(1234.5678, None, 1000, 5000),
    ],
)
def test_paper_scale_record_sizes(r: Result) -> None:
    assert len(encode_result(r)) <= 24


def test_float64_reward_record_is_21_bytes() -> None:
    # 1 array header + 9 float64 + 5 uint32 seed + 3 uint16 length + 3 uint16 update.
    assert len(encode_result(Result(1234.5678, 2**26, 1000, 5000))) == 21
    # 1234.5 is exact in float32: 4 bytes fewer.
    assert len(encode_result(Result(1234.5, 2**26, 1000, 5000))) == 17


@given(st.integers(0, INT64_MAX), st.sampled_from([1, -1]))
def test_signed_seed_round_trip(offset: int, sign: int) -> None:
    seed = signed_seed(offset, sign)
    assert split_seed(seed) == (offset, sign)
    assert INT64_MIN <= seed <= INT64_MAX
    assert (seed >= 0) == (sign == 1)
    if sign == -1:
        assert seed == -(offset + 1)


@pytest.mark.parametrize(
    ("offset", "sign"), [(-1, 1), (0, 0), (0, 2), (0, True), (1.0, 1), (INT64_MAX + 1, 1)]
)
def test_signed_seed_rejects_bad_arguments(offset: object, sign: object) -> None:
    with pytest.raises(ProtocolError):
        signed_seed(offset, sign)  # type: ignore[arg-type]


def test_result_constructor_normalizes_numpy_scalars() -> None:
    r = Result(np.float32(2.5), np.int64(-7), np.int32(10), np.uint16(3))
    assert (type(r.reward), type(r.seed), type(r.length), type(r.update)) == (float, int, int, int)
    assert r == Result(2.5, -7, 10, 3)
    assert not r.is_eval and Result(1.0, None, 1, 0).is_eval


@pytest.mark.parametrize(
    "fields",
    [
        (math.nan, 0, 1, 0),
        (math.inf, 0, 1, 0),
        (-math.inf, 0, 1, 0),
        (True, 0, 1, 0),
        ("1.0", 0, 1, 0),
        (1.0, True, 1, 0),
        (1.0, 1.5, 1, 0),
        (1.0, INT64_MAX + 1, 1, 0),
        (1.0, INT64_MIN - 1, 1, 0),
        (1.0, 0, 0, 0),
        (1.0, 0, -1, 0),
        (1.0, 0, 1.0, 0),
        (1.0, 0, False, 0),
        (1.0, 0, None, 0),
        (1.0, 0, 1, -1),
        (1.0, 0, 1, 2.0),
        (1.0, 0, 1, None),
    ],
)
def test_invalid_fields_rejected_on_both_sides(fields: tuple) -> None:
    with pytest.raises(ProtocolError):
        Result(*fields)
    try:
        data = msgpack.packb(list(fields))
    except OverflowError:  # below int64: msgpack cannot even write it
        return
    with pytest.raises(ProtocolError):
        decode_result(data)
    with pytest.raises(ProtocolError):
        decode_results(data)


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (msgpack.packb([1.0, 0, 1]), "array of 4"),
        (msgpack.packb([1.0, 0, 1, 0, 0]), "array of 5"),
        (msgpack.packb({"reward": 1.0}), "not a valid msgpack"),
        (msgpack.packb(1.0), "got float"),
        (msgpack.packb([1.0, 0, 1, 0]) + b"\x00", "trailing bytes"),
        (msgpack.packb([1.0, 0, 1, 0])[:-1], "not a valid msgpack"),
        (msgpack.packb([1.0, 2**63, 1, 0]), "seed"),
        (msgpack.packb([1.0, 0, 2**64 - 1, 0]), "length"),
        (msgpack.packb([1.0, 0, 1, 0], use_bin_type=True) + b"", None),
        (b"", "empty"),
        (b"\x94" + b"\xcb" + b"\x00" * (MAX_RECORD_BYTES), "over the limit"),
        (msgpack.packb([b"ab", 0, 1, 0]), "not a valid msgpack"),
        (msgpack.packb([msgpack.ExtType(1, b"x"), 0, 1, 0]), "not a valid msgpack"),
    ],
)
def test_malformed_records_give_clear_errors(data: bytes, message: str | None) -> None:
    if message is None:  # control: the well-formed record decodes
        assert decode_result(data) == Result(1.0, 0, 1, 0)
        return
    with pytest.raises(ProtocolError, match=message):
        decode_result(data)


def test_int_reward_is_accepted_as_a_number() -> None:
    assert decode_result(msgpack.packb([-12, 5, 3, 2])) == Result(-12.0, 5, 3, 2)


@pytest.mark.parametrize(
    "data", [bytearray(b"\x94\x01\x00\x01\x00"), memoryview(b"\x94\x01\x00\x01\x00")]
)
def test_bytes_like_input_accepted(data: bytes) -> None:
    assert decode_result(data) == Result(1.0, 0, 1, 0)


@pytest.mark.parametrize("data", ["\x94\x01\x00\x01\x00", None, 5, [1.0, 0, 1, 0]])
def test_non_bytes_input_rejected(data: object) -> None:
    with pytest.raises(ProtocolError, match="expected bytes"):
        decode_result(data)  # type: ignore[arg-type]
    with pytest.raises(ProtocolError, match="expected bytes"):
        decode_results(data)  # type: ignore[arg-type]


def _decode_or_reject(data: bytes) -> None:
    """Either decoder returns valid Results or raises ProtocolError; nothing else escapes."""
    for decoder in (decode_result, decode_results):
        try:
            out = decoder(data)
        except ProtocolError:
            continue
        for r in out if isinstance(out, list) else [out]:
            assert isinstance(r, Result)
            assert math.isfinite(r.reward) and r.length >= 1 and r.update >= 0
            assert r.seed is None or INT64_MIN <= r.seed <= INT64_MAX


@settings(max_examples=1000, deadline=None)
@given(st.binary(max_size=80))
def test_arbitrary_bytes_only_protocol_error(data: bytes) -> None:
    _decode_or_reject(data)


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=1, max_size=8).map(lambda b: bytes([0x94]) + b))
def test_arbitrary_4_array_bodies_only_protocol_error(data: bytes) -> None:
    _decode_or_reject(data)


@st.composite
def mutated(draw: st.DrawFn) -> bytes:
    rs = draw(st.lists(results, min_size=1, max_size=4))
    data = bytearray(encode_results(rs) if draw(st.booleans()) else encode_result(rs[0]))
    return mutate(draw, bytes(data))


@settings(max_examples=600, deadline=None)
@given(mutated())
def test_mutated_records_only_protocol_error(data: bytes) -> None:
    _decode_or_reject(data)


@settings(max_examples=300, deadline=None)
@given(st.lists(results, min_size=1, max_size=40))
def test_batch_round_trip(rs: list[Result]) -> None:
    data = encode_results(rs)
    out = decode_results(data)
    assert len(out) == len(rs) and all(_same(a, b) for a, b in zip(out, rs, strict=True))
    # The batch is the msgpack array of the single-record encodings.
    assert data == msgpack.Packer().pack_array_header(len(rs)) + b"".join(map(encode_result, rs))


def test_batch_limits() -> None:
    one = Result(1.0, 0, 1, 0)
    with pytest.raises(ProtocolError, match="1 to"):
        encode_results([])
    with pytest.raises(ProtocolError, match="1 to"):
        encode_results([one] * (MAX_BATCH_RECORDS + 1))
    full = encode_results([Result(-1234.5678, -(2**62), INT64_MAX, INT64_MAX)] * MAX_BATCH_RECORDS)
    assert len(full) <= MAX_BATCH_BYTES and len(decode_results(full)) == MAX_BATCH_RECORDS
    with pytest.raises(ProtocolError, match="empty batch"):
        decode_results(msgpack.packb([]))
    with pytest.raises(ProtocolError):
        decode_results(msgpack.packb([[1.0, 0, 1, 0]] * (MAX_BATCH_RECORDS + 1)))
    with pytest.raises(ProtocolError, match="over the limit"):
        decode_results(b"\x91" + b"\x00" * MAX_BATCH_BYTES)
    # A single record decoder does not take batches.
    with pytest.raises(ProtocolError):
        decode_result(encode_results([one]))


def test_batch_with_one_bad_record_names_it() -> None:
    data = msgpack.packb([[1.0, 0, 1, 0], [2.0, 1, 0, 0]])
    with pytest.raises(ProtocolError, match="record 1: length"):
        decode_results(data)
    with pytest.raises(ProtocolError, match="record 1"):
        decode_results(msgpack.packb([[1.0, 0, 1, 0], 7]))


# -- columns ----------------------------------------------------------------------------------


def _both(data: bytes) -> tuple[object, object]:
    """What decode_results and decode_result_columns make of `data`: records or the error text."""
    out = []
    for decode in (decode_results, decode_result_columns):
        try:
            out.append(list(decode(data)))
        except ProtocolError as e:
            out.append(f"ProtocolError: {e}")
    return out[0], out[1]


@st.composite
def batches_and_mutations(draw: st.DrawFn) -> bytes:
    rs = draw(st.lists(results | typical, min_size=1, max_size=12))
    data = encode_results(rs) if len(rs) > 1 or draw(st.booleans()) else encode_result(rs[0])
    return mutate(draw, data) if draw(st.booleans()) else data


@settings(max_examples=800, deadline=None)
@given(batches_and_mutations() | st.binary(max_size=60))
def test_columns_decode_exactly_what_decode_results_does(data: bytes) -> None:
    ref, cols = _both(data)
    assert cols == ref
    if isinstance(ref, list):  # the same values with the same types, bit for bit
        assert all(_same(a, b) for a, b in zip(ref, cols, strict=True))


@pytest.mark.parametrize(
    "records",
    [
        [[1.0, 2, 0, 1]],  # length 0
        [[1.0, 2, 1, -1]],  # negative update
        [[1.0, 2**64 - 1, 1, 1]],  # seed beyond int64
        [[1.0, 2, 2**63, 1]],  # length beyond int64
        [[True, 2, 1, 1]],  # bool reward
        [[1.0, 2, 1]],  # three fields
        [[1.0, 2, 1, 1], [1.0, 2, 1]],  # arities differ
        [[1.0, 2, 1, 1], "abcd"],  # a string is not a record
        [[math.nan, 2, 1, 1]],
        [[1.0, 2.0, 1, 1]],  # float seed
        [[1.0, True, 1, 1]],  # bool seed (one record: the direct type checks)
        [[1.0, 2, 1, False]],  # bool update
        [[1.0, 2, 1.0, 1]],  # float length
        [[1.0, 2, 1, 1, 5]],  # five fields
        [[]],  # an empty record
        [1.0, 2, 1, 1],  # a bare record
        [[3, None, 1, 1], [2.5, -7, 4, 0]],  # int reward, evaluation record
    ],
)
def test_columns_fall_back_to_the_reference_decoder(records: list) -> None:
    ref, cols = _both(msgpack.packb(records))
    assert cols == ref


def test_columns_are_a_sequence_of_results() -> None:
    rs = [Result(0.5, 3, 2, 1), Result(-1.0, None, 7, 0), Result(2.0, -(2**63), 1, 2)]
    cols = ResultColumns.from_results(rs)
    assert len(cols) == 3 and cols == rs and list(cols) == rs and cols[-1] == rs[-1]
    assert cols[1:] == rs[1:] and cols.select(np.array([True, False, True])) == [rs[0], rs[2]]
    assert cols != rs[:2] and ResultColumns.empty() == []
    with pytest.raises(IndexError):
        cols[3]
