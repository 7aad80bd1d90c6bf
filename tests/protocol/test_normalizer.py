"""Running observation statistics: Chan merges equal the statistics of the concatenated data."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from dfd.protocol.errors import ProtocolError
from dfd.protocol.normalizer import (
    STD_FLOOR,
    RunningStat,
    decode_obs_delta,
    encode_obs_delta,
    max_obs_delta_bytes,
    normalize,
)
from tests.protocol.fuzz import mutate

DIM = 3
values = st.floats(-1e3, 1e3, allow_nan=False, width=64)
chunks = st.lists(
    st.integers(0, 12).flatmap(lambda n: hnp.arrays(np.float64, (n, DIM), elements=values)),
    max_size=6,
)


def _stat(x: np.ndarray) -> RunningStat:
    s = RunningStat(DIM)
    s.push_batch(x)
    return s


def _assert_matches(s: RunningStat, data: np.ndarray) -> None:
    assert s.count == len(data)
    if len(data) == 0:
        assert not s.mean.any() and not s.m2.any() and np.array_equal(s.var, np.ones(DIM))
        return
    scale = 1.0 + np.abs(data).max()
    assert np.allclose(s.mean, np.mean(data, axis=0), rtol=0, atol=1e-12 * scale)
    assert np.allclose(s.var, np.var(data, axis=0), rtol=1e-9, atol=1e-9 * scale**2)
    assert np.allclose(s.std, np.maximum(np.std(data, axis=0), STD_FLOOR), rtol=1e-6, atol=1e-6)


@settings(max_examples=300, deadline=None)
@given(chunks)
def test_merged_deltas_equal_stats_of_the_concatenation(parts: list[np.ndarray]) -> None:
    total = RunningStat(DIM)
    for part in parts:
        total.merge(_stat(part))
    _assert_matches(total, np.concatenate([np.zeros((0, DIM)), *parts]))


@settings(max_examples=300, deadline=None)
@given(chunks, st.randoms(use_true_random=False))
def test_merge_order_and_grouping_do_not_matter(parts: list[np.ndarray], random) -> None:
    data = np.concatenate([np.zeros((0, DIM)), *parts])
    shuffled = list(parts)
    random.shuffle(shuffled)
    sequential = RunningStat(DIM)
    for part in shuffled:
        sequential.merge(_stat(part))
    # Pairwise tree of merges.
    level = [_stat(p) for p in parts] or [RunningStat(DIM)]
    while len(level) > 1:
        nxt = []
        for i in range(0, len(level), 2):
            a = level[i].copy()
            if i + 1 < len(level):
                a.merge(level[i + 1])
            nxt.append(a)
        level = nxt
    for s in (sequential, level[0]):
        _assert_matches(s, data)


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 20).flatmap(lambda n: hnp.arrays(np.float64, (n, DIM), elements=values)))
def test_push_one_by_one_equals_push_batch(x: np.ndarray) -> None:
    one = RunningStat(DIM)
    for row in x:
        one.push(row)
    _assert_matches(one, x)
    _assert_matches(_stat(x), x)


def test_single_sample_and_empty_deltas() -> None:
    s = RunningStat(DIM)
    s.merge(RunningStat(DIM))
    assert s.count == 0
    s.merge(_stat(np.array([[1.0, 2.0, 3.0]])))
    assert s.count == 1 and np.array_equal(s.mean, [1, 2, 3]) and not s.var.any()
    assert np.array_equal(s.std, np.full(DIM, STD_FLOOR))
    s.merge(_stat(np.array([[3.0, 2.0, -1.0]])))
    assert np.allclose(s.mean, [2, 2, 1]) and np.allclose(s.var, [1, 0, 4])
    s.push_batch(np.zeros((0, DIM)))
    assert s.count == 2


def test_delta_and_reset_feeds_the_learner_exactly() -> None:
    rng = np.random.default_rng(0)
    worker, learner = RunningStat(DIM), RunningStat(DIM)
    seen = []
    for _ in range(5):
        x = rng.normal(3, 2, (int(rng.integers(1, 50)), DIM))
        seen.append(x)
        worker.push_batch(x)
        delta = worker.delta_and_reset()
        assert worker.count == 0
        _assert_matches(delta, x)
        learner.merge(decode_obs_delta(encode_obs_delta(delta), DIM))
    _assert_matches(learner, np.concatenate(seen))


def test_nonfinite_rows_are_dropped_and_counted() -> None:
    s = RunningStat(2)
    s.push_batch(np.array([[1.0, 2.0], [np.nan, 0.0], [3.0, np.inf], [3.0, 4.0]]))
    assert s.count == 2 and s.nonfinite_rows == 2 and np.allclose(s.mean, [2, 3])


def test_shape_and_dim_checks() -> None:
    s = RunningStat(2)
    with pytest.raises(ProtocolError, match="shape"):
        s.push_batch(np.zeros((3, 3)))
    with pytest.raises(ProtocolError, match="dim 2"):
        s.merge(RunningStat(3))
    for dim in (0, -1, True, 2.0):
        with pytest.raises(ProtocolError):
            RunningStat(dim)


def test_from_moments_validates() -> None:
    s = RunningStat.from_moments(4.0, [1.0, 2.0], [0.5, 0.0])  # checkpoints may store a float
    assert s.count == 4 and np.allclose(s.var, [0.125, 0.0])
    for args in [
        (-1, [0.0], [0.0]),
        (1.5, [0.0], [0.0]),
        (1, [0.0, 1.0], [0.0]),
        (1, [np.nan], [0.0]),
        (1, [0.0], [-1.0]),
        (1, [[0.0]], [[0.0]]),
        (0, [1.0], [0.0]),
    ]:
        with pytest.raises(ProtocolError):
            RunningStat.from_moments(*args)


def test_normalize_standardizes_and_clips() -> None:
    mean = np.array([1.0, -2.0, 0.0], np.float32)
    std = np.array([2.0, 0.5, 1e-2], np.float32)
    obs = np.array([[5.0, -2.25, 0.004], [1.0, 10.0, -1.0]])
    out = normalize(obs, mean, std)
    assert out.dtype == np.float32
    expected = [[2.0, -0.5, 0.4], [0.0, 5.0, -5.0]]
    assert np.allclose(out, expected, atol=1e-6)
    assert np.array_equal(normalize(obs, mean, std, clip=0.1), np.clip(out, -0.1, 0.1))


def _delta(count: object, mean: object, m2: object) -> bytes:
    return msgpack.packb([count, mean, m2], use_bin_type=True)


def _f8(*xs: float) -> bytes:
    return np.array(xs, "<f8").tobytes()


@settings(max_examples=300, deadline=None)
@given(chunks.filter(lambda parts: sum(len(p) for p in parts) > 0))
def test_encode_decode_round_trip_is_exact(parts: list[np.ndarray]) -> None:
    s = _stat(np.concatenate(parts))
    data = encode_obs_delta(s)
    assert len(data) <= max_obs_delta_bytes(DIM)
    out = decode_obs_delta(data, DIM)
    assert out.count == s.count
    assert out.mean.tobytes() == s.mean.tobytes() and out.m2.tobytes() == s.m2.tobytes()


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (_delta(0, _f8(0, 0), _f8(0, 0)), "count must be an int >= 1"),
        (_delta(-3, _f8(0, 0), _f8(0, 0)), "count must be an int >= 1"),
        (_delta(True, _f8(0, 0), _f8(0, 0)), "count must be an int"),
        (_delta(2.0, _f8(0, 0), _f8(0, 0)), "count must be an int"),
        (_delta(2, _f8(0, 0, 0), _f8(0, 0)), "mean must be 16 bytes"),
        (_delta(2, _f8(0, 0), _f8(0)), "M2 must be 16 bytes"),
        (_delta(2, [0.0, 0.0], _f8(0, 0)), "mean must be 16 bytes"),
        (_delta(2, "ab", _f8(0, 0)), "mean must be 16 bytes"),
        (_delta(2, _f8(0, math.nan), _f8(0, 0)), "finite"),
        (_delta(2, _f8(0, 0), _f8(math.inf, 0)), "finite"),
        (_delta(2, _f8(0, 0), _f8(-1e-9, 0)), "M2 must be >= 0"),
        (_delta(2, _f8(0, 0), _f8(0, 0)) + b"\x00", "trailing bytes"),
        (msgpack.packb([2, _f8(0, 0)]), r"expected \[count, mean, M2\]"),
        (msgpack.packb({"count": 2}), "not a valid msgpack"),
        (b"\x93" + b"\x00" * 200, "over the limit"),
        (b"", "empty"),
    ],
)
def test_malformed_deltas_give_clear_errors(data: bytes, message: str) -> None:
    with pytest.raises(ProtocolError, match=message):
        decode_obs_delta(data, 2)


def test_encode_refuses_an_empty_delta() -> None:
    with pytest.raises(ProtocolError, match="at least one"):
        encode_obs_delta(RunningStat(2))


def _decode_or_reject(data: bytes, dim: int) -> None:
    try:
        s = decode_obs_delta(data, dim)
    except ProtocolError:
        return
    assert s.count >= 1 and s.dim == dim
    assert np.isfinite(s.mean).all() and np.isfinite(s.m2).all() and (s.m2 >= 0).all()


@settings(max_examples=1000, deadline=None)
@given(st.binary(max_size=80), st.integers(1, 4))
def test_arbitrary_bytes_only_protocol_error(data: bytes, dim: int) -> None:
    _decode_or_reject(data, dim)


@st.composite
def mutated(draw: st.DrawFn) -> tuple[bytes, int]:
    dim = draw(st.integers(1, 4))
    x = draw(hnp.arrays(np.float64, (draw(st.integers(1, 5)), dim), elements=values))
    s = RunningStat(dim)
    s.push_batch(x)
    data = bytearray(encode_obs_delta(s))
    data = mutate(draw, bytes(data))
    return bytes(data), draw(st.sampled_from([dim, dim + 1]))


@settings(max_examples=600, deadline=None)
@given(mutated())
def test_mutated_deltas_only_protocol_error(case: tuple[bytes, int]) -> None:
    _decode_or_reject(*case)
