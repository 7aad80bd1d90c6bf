"""θ broadcast codec: bit-exact round trips, the documented wire layout, strict decoding.

Sizes for the paper's Hopper-v5 policy (gaussian-mlp 64-64, obs 11, act 3, d = 5318; raw float32
θ plus the two observation arrays = 21360 bytes), measured with ``python bench/codec_sizes.py``:
at zlib level 1, an initial θ encodes to 18559 B (86.9% of raw), a trained-like θ (init plus 1398
steps of 0.01·N(0, I)) to 18730 B (87.7%), a θ of N(0, 1) entries to 18653 B (87.3%); levels 6
and 9 save under 1% more. Byte shuffling lets zlib squeeze the sign/exponent plane; the low
mantissa bytes are noise, so about 13% is what lossless compression can take off float32 θ
(which is why θ goes out as sign deltas between keyframes: ``tests/protocol/test_delta.py``).
"""

from __future__ import annotations

import hashlib
import math
import tracemalloc
import zlib

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dfd.protocol.codec import (
    MAX_OBS_DIM,
    MAX_PARAMS,
    THETA_FORMAT,
    ThetaMessage,
    decode_theta,
    encode_theta,
    theta_digest,
)
from dfd.protocol.errors import INT64_MAX, ProtocolError
from dfd.protocol.policy import PolicySpec


def _f32_vectors(n: int, positive: bool = False) -> st.SearchStrategy[np.ndarray]:
    """Any finite float32 bit patterns (subnormals, -0.0, extremes), as (n,) arrays."""

    def build(raw: bytes) -> np.ndarray:
        x = np.frombuffer(raw, "<f4").astype(np.float32)
        x = np.where(np.isfinite(x), x, np.float32(1.5))
        return np.abs(x) + np.float32(1e-30) if positive else x

    return st.binary(min_size=4 * n, max_size=4 * n).map(build)


@st.composite
def messages(draw: st.DrawFn, max_d: int = 300) -> ThetaMessage:
    d = draw(st.integers(1, max_d))
    o = draw(st.integers(1, 20))
    return ThetaMessage(
        incarnation=draw(st.integers(0, INT64_MAX)),
        update=draw(st.integers(0, INT64_MAX)),
        theta=draw(_f32_vectors(d)),
        obs_mean=draw(_f32_vectors(o)),
        obs_std=draw(_f32_vectors(o, positive=True)),
        obs_clip=draw(st.floats(min_value=1e-3, max_value=1e6)),
        eval_quota=draw(st.integers(0, 100)),
    )


def _same(a: ThetaMessage, b: ThetaMessage) -> bool:
    return (
        (a.incarnation, a.update, a.obs_clip, a.eval_quota)
        == (b.incarnation, b.update, b.obs_clip, b.eval_quota)
        and a.theta.tobytes() == b.theta.tobytes()
        and a.obs_mean.tobytes() == b.obs_mean.tobytes()
        and a.obs_std.tobytes() == b.obs_std.tobytes()
    )


def _shuffle(*arrays: np.ndarray) -> bytes:
    """The documented payload before zlib, written out plainly: byte plane j = byte j of each."""
    values = np.concatenate(arrays).astype("<f4").tobytes()
    return b"".join(values[j::4] for j in range(4))


def _digest_of_payload(payload: object, d: object, obs_dim: object) -> bytes:
    """The digest a writer would put beside ``payload``: of its θ ‖ mean ‖ std, if it inflates
    to them (8 zero bytes otherwise, for messages that must fail before the digest is checked)."""
    if type(d) is not int or type(obs_dim) is not int or d < 1 or obs_dim < 1:
        return bytes(8)
    n = d + 2 * obs_dim
    try:
        raw = zlib.decompress(payload)  # type: ignore[arg-type]
    except (TypeError, zlib.error):
        return bytes(8)
    if len(raw) != 4 * n:
        return bytes(8)
    flat = np.frombuffer(raw, np.uint8).reshape(4, n).T.copy().view("<f4").reshape(n)
    return theta_digest(flat[:d], flat[d : d + obs_dim], flat[d + obs_dim :])


def _message(payload: bytes, d: int, obs_dim: int, **kw: object) -> bytes:
    fields = {"version": THETA_FORMAT, "inc": 7, "update": 3, "quota": 0, "clip": 5.0}
    fields.update(kw)
    digest = fields.get("digest", _digest_of_payload(payload, d, obs_dim))
    return msgpack.packb(
        [fields["version"], fields["inc"], fields["update"], fields["quota"], fields["clip"]]
        + [d, obs_dim, payload, digest]
    )


def _hopper(theta: np.ndarray) -> ThetaMessage:
    return ThetaMessage(2**62 + 5, 1398, theta, np.zeros(11), np.ones(11), 5.0)


def _hopper_thetas() -> dict[str, np.ndarray]:
    spec = PolicySpec("gaussian-mlp", 11, 3)
    rng = np.random.default_rng(124)
    init = spec.init(rng)
    trained = init.copy()
    for _ in range(1398):  # DFD's Hopper update count; Adam-sized steps of lr = 0.01
        trained += np.float32(0.01) * rng.standard_normal(spec.num_params, dtype=np.float32)
    return {
        "init": init,
        "trained-like": trained,
        "random normal": rng.standard_normal(spec.num_params, dtype=np.float32),
    }


@settings(max_examples=300, deadline=None)
@given(messages(), st.integers(0, 9))
def test_round_trip_is_bit_exact(msg: ThetaMessage, level: int) -> None:
    data = encode_theta(msg, level)
    out = decode_theta(data)
    assert _same(out, msg)
    assert out.theta.dtype == np.float32 and not out.theta.flags.writeable


@settings(max_examples=100, deadline=None)
@given(messages(), st.integers(0, 9))
def test_wire_layout_is_as_documented(msg: ThetaMessage, level: int) -> None:
    z = zlib.compressobj(level, zlib.DEFLATED, zlib.MAX_WBITS, 8, zlib.Z_HUFFMAN_ONLY)
    payload = z.compress(_shuffle(msg.theta, msg.obs_mean, msg.obs_std)) + z.flush()
    header = [THETA_FORMAT, msg.incarnation, msg.update, msg.eval_quota, msg.obs_clip]
    digest = hashlib.blake2b(
        msg.theta.astype("<f4").tobytes()
        + msg.obs_mean.astype("<f4").tobytes()
        + msg.obs_std.astype("<f4").tobytes(),
        digest_size=8,
    ).digest()
    expected = msgpack.packb([*header, msg.num_params, msg.obs_dim, payload, digest])
    assert encode_theta(msg, level) == expected


@pytest.mark.parametrize("name", ["init", "trained-like", "random normal"])
def test_hopper_paper_policy_encodes_losslessly_within_raw_size(name: str) -> None:
    theta = _hopper_thetas()[name]
    msg = _hopper(theta)
    raw = theta.nbytes + 2 * 11 * 4
    for level in (1, 6, 9):
        data = encode_theta(msg, level)
        assert len(data) < raw + 64
        assert _same(decode_theta(data), msg)
    # Byte shuffling pays off on real θ: the exponent planes compress well.
    assert len(encode_theta(msg, 1)) < raw


def test_constructor_validates() -> None:
    ok = {
        "incarnation": 1,
        "update": 0,
        "theta": np.zeros(4, np.float32),
        "obs_mean": np.zeros(2),
        "obs_std": np.ones(2),
        "obs_clip": 5.0,
    }
    msg = ThetaMessage(**ok)
    assert msg.obs_mean.dtype == np.float32 and msg.eval_quota == 0
    bad = [
        {"theta": np.zeros(4)},  # float64: would not be the learner's θ bit for bit
        {"theta": [0.0, 1.0]},
        {"theta": np.zeros((2, 2), np.float32)},
        {"theta": np.zeros(0, np.float32)},
        {"theta": np.array([0, np.nan], np.float32)},
        {"theta": np.array([np.inf], np.float32)},
        {"obs_mean": np.array([0, np.inf])},
        {"obs_mean": np.zeros(3)},
        {"obs_mean": np.array([1e300, 0.0])},  # overflows float32
        {"obs_std": np.array([1.0, 0.0])},
        {"obs_std": np.array([1.0, -2.0])},
        {"obs_std": np.array([1.0, np.nan])},
        {"obs_std": "ones"},
        {"obs_clip": 0.0},
        {"obs_clip": math.nan},
        {"obs_clip": True},
        {"incarnation": -1},
        {"incarnation": 2**63},
        {"update": -1},
        {"update": 1.0},
        {"eval_quota": -1},
    ]
    for change in bad:
        with pytest.raises(ProtocolError):
            ThetaMessage(**{**ok, **change})


def test_bad_level_rejected() -> None:
    msg = _hopper(np.zeros(5318, np.float32))
    for level in (-1, 10, 1.5):
        with pytest.raises(ProtocolError, match="zlib level"):
            encode_theta(msg, level)  # type: ignore[arg-type]


def test_malformed_messages_give_clear_errors() -> None:
    theta, mean, std = np.ones(10, np.float32), np.zeros(2, np.float32), np.ones(2, np.float32)
    good = zlib.compress(_shuffle(theta, mean, std))
    assert _same(decode_theta(_message(good, 10, 2)), ThetaMessage(7, 3, theta, mean, std, 5.0))
    cases = [
        (_message(good, 11, 2), "inflates to 56 bytes, the header declares 60"),
        (_message(good, 9, 2), "more than the declared"),
        (_message(good, 10, 1), "more than the declared"),
        (_message(good + b"x", 10, 2), "trailing bytes after the zlib"),
        (_message(good[:-3], 10, 2), "truncated|corrupt"),
        (_message(good[:-3] + bytes([good[-3] ^ 1]) + good[-2:], 10, 2), "corrupt"),
        (_message(b"not zlib", 10, 2), "corrupt"),
        (_message(good, 10, 2) + b"\x00", "trailing bytes"),
        (_message(good, 10, 2, version=1), "format 1 is not supported"),
        (_message(good, 10, 2, version=3), "format 3 is not supported"),
        (_message(good, 10, 2, digest=bytes(8)), "digest 0000000000000000 does not match"),
        (_message(good, 10, 2, digest=bytes(7)), "digest must be 8 bytes"),
        (_message(good, 10, 2, digest="x" * 8), "digest must be 8 bytes"),
        (_message(good, 10, 2, version="1"), "format"),
        (_message(good, 0, 2), "d must be an int in"),
        (_message(good, MAX_PARAMS + 1, 2), "d must be an int in"),
        (_message(good, 10, 0), "obs_dim"),
        (_message(good, 10, MAX_OBS_DIM + 1), "obs_dim"),
        (_message(good, 10.0, 2), "d must be an int"),
        (_message(good, 10, 2, inc=-5), "incarnation"),
        (_message(good, 10, 2, update=True), "update must be an int"),
        (_message(good, 10, 2, quota=-1), "eval_quota"),
        (_message(good, 10, 2, clip=math.inf), "obs_clip"),
        (_message(good, 10, 2, clip=-5.0), "obs_clip"),
        (_message(good, 10, 2, clip="5"), "obs_clip"),
        (_message(good.decode("latin-1"), 10, 2), "payload must be bin"),
        (msgpack.packb([2, 7, 3, 0, 5.0, 10, 2, good]), "array of 9 fields, got an array of 8"),
        (msgpack.packb({"theta": good}), "not a valid msgpack"),
        (b"", "empty"),
        ("text", "expected bytes"),
    ]
    for data, message in cases:
        with pytest.raises(ProtocolError, match=message):
            decode_theta(data)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("arrays", "message"),
    [
        ((np.array([1, np.nan], np.float32), [0.0], [1.0]), "theta has non-finite"),
        ((np.array([1, 2], np.float32), [np.inf], [1.0]), "obs_mean has non-finite"),
        ((np.array([1, 2], np.float32), [0.0], [0.0]), "obs_std must be > 0"),
        ((np.array([1, 2], np.float32), [0.0], [-1.0]), "obs_std must be > 0"),
        ((np.array([1, 2], np.float32), [0.0], [np.nan]), "obs_std has non-finite"),
    ],
)
def test_non_finite_or_nonpositive_payload_values_rejected(arrays: tuple, message: str) -> None:
    theta, mean, std = (np.asarray(a, np.float32) for a in arrays)
    data = _message(zlib.compress(_shuffle(theta, mean, std)), len(theta), len(mean))
    with pytest.raises(ProtocolError, match=message):
        decode_theta(data)


def test_decompression_bomb_is_stopped_at_the_declared_size() -> None:
    bomb = zlib.compress(b"\x00" * (64 * 2**20), 9)  # 64 MiB of zeros in ~64 KB
    data = _message(bomb, 10, 2)
    tracemalloc.start()
    try:
        with pytest.raises(ProtocolError, match="more than the declared"):
            decode_theta(data)
        _current, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 4 * 2**20  # never inflated beyond the declared 56 bytes (+ overheads)


def test_max_bytes_limit() -> None:
    data = encode_theta(_hopper(np.zeros(5318, np.float32)))
    assert _same(decode_theta(data, max_bytes=len(data)), _hopper(np.zeros(5318, np.float32)))
    with pytest.raises(ProtocolError, match="over the limit"):
        decode_theta(data, max_bytes=len(data) - 1)


def _decode_or_reject(data: bytes) -> None:
    try:
        msg = decode_theta(data)
    except ProtocolError:
        return
    assert isinstance(msg, ThetaMessage)
    assert np.isfinite(msg.theta).all() and (msg.obs_std > 0).all()


@settings(max_examples=1000, deadline=None)
@given(st.binary(max_size=200))
def test_arbitrary_bytes_only_protocol_error(data: bytes) -> None:
    _decode_or_reject(data)


@st.composite
def mutated(draw: st.DrawFn) -> bytes:
    data = bytearray(encode_theta(draw(messages(max_d=40)), draw(st.integers(0, 9))))
    op = draw(st.sampled_from(["flip", "truncate", "extend", "set", "splice"]))
    if op == "flip":
        for _ in range(draw(st.integers(1, 4))):
            i = draw(st.integers(0, len(data) - 1))
            data[i] ^= 1 << draw(st.integers(0, 7))
    elif op == "truncate":
        del data[draw(st.integers(0, len(data) - 1)) :]
    elif op == "extend":
        data += draw(st.binary(min_size=1, max_size=32))
    elif op == "set":
        data[draw(st.integers(0, min(20, len(data) - 1)))] = draw(st.integers(0, 255))
    else:
        i = draw(st.integers(0, len(data)))
        data[i:i] = draw(st.binary(min_size=1, max_size=8))
    return bytes(data)


@settings(max_examples=600, deadline=None)
@given(mutated())
def test_mutated_messages_only_protocol_error(data: bytes) -> None:
    _decode_or_reject(data)


@settings(max_examples=300, deadline=None)
@given(
    st.binary(max_size=64),
    st.integers(-2, MAX_PARAMS + 2),
    st.integers(-2, 40),
)
def test_arbitrary_payloads_under_a_valid_header_only_protocol_error(
    payload: bytes, d: int, obs_dim: int
) -> None:
    _decode_or_reject(_message(payload, d, obs_dim))
    _decode_or_reject(_message(zlib.compress(payload), d, obs_dim))


@pytest.mark.parametrize("level", [0, 1, 9])
def test_other_valid_zlib_streams_are_accepted(level: int) -> None:
    # A writer may flush in pieces: empty blocks after the last output byte are still valid.
    theta, mean, std = np.arange(50, dtype=np.float32), np.zeros(3, np.float32), np.ones(3)
    c = zlib.compressobj(level)
    raw = _shuffle(theta, mean, std)
    payload = c.compress(raw[:77]) + c.flush(zlib.Z_FULL_FLUSH) + c.compress(raw[77:])
    payload += c.flush(zlib.Z_SYNC_FLUSH) + c.flush(zlib.Z_FINISH)
    out = decode_theta(_message(payload, 50, 3))
    assert out.theta.tobytes() == theta.tobytes()
