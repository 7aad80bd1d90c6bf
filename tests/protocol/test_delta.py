"""θ deltas: bit-exact reconstruction over a long update sequence, the wire layout, strict decoding,
and the follower's rule (a worker holds only verified θ, and asks for a keyframe otherwise)."""

from __future__ import annotations

import hashlib

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dfd.protocol.codec import ThetaMessage, encode_theta, theta_digest
from dfd.protocol.delta import (
    DEFAULT_CHUNK,
    DELTA_FORMAT,
    Outcome,
    ThetaDelta,
    ThetaFollower,
    apply_delta,
    decode_delta,
    decode_theta_stream,
    encode_delta,
    quantize_delta,
)
from dfd.protocol.errors import INT64_MAX, ProtocolError

OBS = 5
INC = 2**62 + 11


class _Sender:
    """The learner's side, as the service does it: Adam-like steps on a target θ, a sign delta
    toward it, the reconstruction adopted as θ."""

    def __init__(self, d: int, chunk: int, seed: int, lr: float = 0.01) -> None:
        self.rng = np.random.default_rng(seed)
        self.chunk, self.lr = chunk, lr
        # magnitudes from 1e-3 to 1e2, so float32 rounding of θ + step really happens
        self.theta = (self.rng.standard_normal(d) * 10.0 ** self.rng.uniform(-3, 2, d)).astype(
            np.float32
        )
        self.target = self.theta.copy()
        self.m, self.v, self.t = np.zeros(d), np.zeros(d), 0
        self.drift = self.rng.standard_normal(d)
        self.update = 0
        self.obs_mean = np.zeros(OBS, np.float32)
        self.obs_std = np.ones(OBS, np.float32)

    def keyframe(self) -> ThetaMessage:
        return ThetaMessage(INC, self.update, self.theta, self.obs_mean, self.obs_std, 5.0)

    def step(self) -> bytes:
        g = self.drift + 2.0 * self.rng.standard_normal(self.theta.shape[0])
        self.t += 1
        self.m = 0.9 * self.m + 0.1 * g
        self.v = 0.999 * self.v + 0.001 * g * g
        mhat, vhat = self.m / (1 - 0.9**self.t), self.v / (1 - 0.999**self.t)
        step = self.lr * mhat / (np.sqrt(vhat) + 1e-8)
        self.target = (self.target.astype(np.float64) + step).astype(np.float32)
        scales, signs = quantize_delta(self.target, self.theta, self.chunk)
        base = self.update
        self.theta = apply_delta(self.theta, scales, signs, self.chunk)
        self.update += 1
        if self.update % 97 == 0:  # observation statistics move now and then
            self.obs_mean = self.rng.normal(0, 1, OBS).astype(np.float32)
            self.obs_std = self.rng.uniform(0.5, 2, OBS).astype(np.float32)
        delta = ThetaDelta(
            incarnation=INC,
            base_update=base,
            num_params=self.theta.shape[0],
            chunk=self.chunk,
            scales=scales,
            signs=signs,
            obs_mean=self.obs_mean,
            obs_std=self.obs_std,
            obs_clip=5.0,
            digest=theta_digest(self.theta, self.obs_mean, self.obs_std),
        )
        return encode_delta(delta)


def test_ten_thousand_updates_reconstruct_bit_for_bit() -> None:
    d = 1001  # neither a multiple of the chunk nor of 8
    sender = _Sender(d, chunk=64, seed=3)
    follower = ThetaFollower()
    assert follower.feed(decode_theta_stream(encode_theta(sender.keyframe()))) is Outcome.ADVANCED
    lag_sq = []
    total_bytes = 0
    for _ in range(10_000):
        data = sender.step()
        total_bytes += len(data)
        assert follower.feed(decode_theta_stream(data)) is Outcome.ADVANCED
        cur = follower.current
        assert cur is not None and cur.update == sender.update
        assert cur.theta.tobytes() == sender.theta.tobytes()
        assert cur.obs_mean.tobytes() == sender.obs_mean.tobytes()
        lag_sq.append(float(np.mean((sender.target.astype(np.float64) - sender.theta) ** 2)))
    assert follower.deltas_applied == 10_000 and follower.mismatches == follower.gaps == 0
    # error feedback: the adopted θ stays within a few steps of the optimizer's, never drifts off
    assert np.sqrt(max(lag_sq)) < 5 * sender.lr
    # about one bit per parameter: far below the 4 bytes of a float32
    assert total_bytes / 10_000 < d / 8 + 4 * (d // 64 + 1) + 2 * 4 * OBS + 80


def test_apply_matches_a_per_parameter_float32_loop() -> None:
    rng = np.random.default_rng(0)
    d, chunk = 77, 10
    base = (rng.standard_normal(d) * 1e3).astype(np.float32)
    scales = rng.uniform(0, 1e-2, 8).astype(np.float32)
    up = rng.integers(0, 2, d).astype(bool)
    signs = np.packbits(up, bitorder="little")
    expected = []
    for j in range(d):
        s = scales[j // chunk]
        expected.append(np.float32(base[j] + (s if up[j] else -s)))
    out = apply_delta(base, scales, signs, chunk)
    assert out.dtype == np.float32
    assert out.tobytes() == np.array(expected, np.float32).tobytes()


def test_quantize_takes_signs_and_the_mean_magnitude_per_chunk() -> None:
    base = np.zeros(5, np.float32)
    target = np.array([1, -3, 0, -2, 4], np.float32)
    scales, signs = quantize_delta(target, base, chunk=2)
    assert scales.tolist() == [2.0, 1.0, 4.0]
    assert np.unpackbits(signs, count=5, bitorder="little").tolist() == [1, 0, 1, 0, 1]


@st.composite
def deltas(draw: st.DrawFn) -> ThetaDelta:
    d = draw(st.integers(1, 300))
    chunk = draw(st.integers(1, 400))
    o = draw(st.integers(1, 8))
    n = -(-d // chunk)
    scales = np.array(
        draw(st.lists(st.floats(0, 2.0**100, width=32), min_size=n, max_size=n)), np.float32
    )
    bits = np.array(draw(st.lists(st.booleans(), min_size=d, max_size=d)), bool)
    return ThetaDelta(
        incarnation=draw(st.integers(0, INT64_MAX)),
        base_update=draw(st.integers(0, INT64_MAX - 1)),
        num_params=d,
        chunk=chunk,
        scales=scales,
        signs=np.packbits(bits, bitorder="little"),
        obs_mean=np.array(draw(st.lists(st.floats(-1e6, 1e6), min_size=o, max_size=o))),
        obs_std=np.array(draw(st.lists(st.floats(1e-3, 1e6), min_size=o, max_size=o))),
        obs_clip=draw(st.floats(1e-3, 1e6)),
        digest=draw(st.binary(min_size=8, max_size=8)),
        eval_quota=draw(st.integers(0, 100)),
    )


def _same(a: ThetaDelta, b: ThetaDelta) -> bool:
    fields = ("incarnation", "base_update", "num_params", "chunk", "obs_clip", "digest")
    return all(getattr(a, f) == getattr(b, f) for f in (*fields, "eval_quota")) and all(
        getattr(a, f).tobytes() == getattr(b, f).tobytes()
        for f in ("scales", "signs", "obs_mean", "obs_std")
    )


@settings(max_examples=200, deadline=None)
@given(deltas())
def test_round_trip_and_documented_layout(delta: ThetaDelta) -> None:
    data = encode_delta(delta)
    assert _same(decode_delta(data), delta)
    assert isinstance(decode_theta_stream(data), ThetaDelta)
    expected = msgpack.packb(
        [
            DELTA_FORMAT,
            delta.incarnation,
            delta.base_update,
            delta.eval_quota,
            delta.obs_clip,
            delta.num_params,
            delta.obs_dim,
            delta.chunk,
            delta.scales.astype("<f4").tobytes(),
            delta.signs.tobytes(),
            delta.obs_mean.astype("<f4").tobytes() + delta.obs_std.astype("<f4").tobytes(),
            delta.digest,
        ]
    )
    assert data == expected


def _ok_fields() -> dict:
    return {
        "incarnation": 1,
        "base_update": 0,
        "num_params": 10,
        "chunk": 4,
        "scales": np.ones(3, np.float32),
        "signs": np.zeros(2, np.uint8),
        "obs_mean": np.zeros(2),
        "obs_std": np.ones(2),
        "obs_clip": 5.0,
        "digest": bytes(8),
    }


def test_constructor_validates() -> None:
    ThetaDelta(**_ok_fields())
    bad = [
        {"scales": np.ones(2, np.float32)},
        {"scales": np.ones(3)},  # float64
        {"scales": np.array([1, -1, 1], np.float32)},
        {"scales": np.array([1, np.nan, 1], np.float32)},
        {"scales": np.array([1, np.inf, 1], np.float32)},
        {"signs": np.zeros(3, np.uint8)},
        {"signs": np.array([0, 4], np.uint8)},  # bit 10 is past d = 10
        {"signs": [0, 0]},
        {"chunk": 0},
        {"num_params": 0},
        {"base_update": INT64_MAX},
        {"digest": bytes(7)},
        {"digest": "01234567"},
        {"obs_std": np.array([1.0, 0.0])},
        {"obs_mean": np.zeros(3)},
        {"obs_clip": 0.0},
        {"incarnation": -1},
        {"eval_quota": True},
    ]
    for change in bad:
        with pytest.raises(ProtocolError):
            ThetaDelta(**{**_ok_fields(), **change})


def test_malformed_deltas_give_clear_errors() -> None:
    good = encode_delta(ThetaDelta(**_ok_fields()))
    fields = msgpack.unpackb(good)

    def with_(i: int, value: object) -> bytes:
        f = list(fields)
        f[i] = value
        return msgpack.packb(f)

    cases = [
        (with_(0, 4), "format 4 is not supported"),
        (with_(1, -1), "incarnation"),
        (with_(2, 1.0), "base_update must be an int"),
        (with_(5, 17), "signs must be 3 bytes"),
        (with_(5, 0), "d must be an int in"),
        (with_(7, 3), "scales must be 16 bytes"),
        (with_(7, 0), "chunk must be an int in"),
        (with_(8, fields[8][:-1]), "scales must be 12 bytes"),
        (with_(8, np.array([1, 1, -1], "<f4").tobytes()), "scales must be finite and >= 0"),
        (with_(9, b"\x00\x04"), "padding bits"),
        (with_(10, fields[10] + b"\x00"), "obs must be 16 bytes"),
        (with_(11, bytes(9)), "digest must be 8 bytes"),
        (with_(11, "digest"), "digest must be bin"),
        (msgpack.packb(fields[:11]), "expected an array of 12 fields"),
        (good + b"\x00", "trailing bytes"),
        (b"", "empty"),
    ]
    for data, message in cases:
        with pytest.raises(ProtocolError, match=message):
            decode_delta(data)
    for data, message in [(msgpack.packb([7, 1, 2]), "neither a keyframe"), (b"\xc1", "msgpack")]:
        with pytest.raises(ProtocolError, match=message):
            decode_theta_stream(data)


def _decode_or_reject(data: bytes) -> None:
    try:
        msg = decode_theta_stream(data)
    except ProtocolError:
        return
    assert isinstance(msg, (ThetaDelta, ThetaMessage))


@settings(max_examples=1000, deadline=None)
@given(st.binary(max_size=200))
def test_arbitrary_bytes_only_protocol_error(data: bytes) -> None:
    _decode_or_reject(data)
    try:
        decode_delta(data)
    except ProtocolError:
        pass


@st.composite
def mutated(draw: st.DrawFn) -> bytes:
    data = bytearray(encode_delta(draw(deltas())))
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
        data[draw(st.integers(0, min(30, len(data) - 1)))] = draw(st.integers(0, 255))
    else:
        i = draw(st.integers(0, len(data)))
        data[i:i] = draw(st.binary(min_size=1, max_size=8))
    return bytes(data)


@settings(max_examples=300, deadline=None)
@given(mutated())
def test_mutated_deltas_only_protocol_error(data: bytes) -> None:
    _decode_or_reject(data)


# ---------------------------------------------------------------------------- the follower


def _stream(n: int, d: int = 100) -> tuple[ThetaMessage, list[bytes], list[ThetaMessage]]:
    """A keyframe at update 0, n deltas after it, and the θ each delta produces."""
    sender = _Sender(d, chunk=DEFAULT_CHUNK, seed=1)
    start = sender.keyframe()
    data, thetas = [], []
    for _ in range(n):
        data.append(sender.step())
        thetas.append(sender.keyframe())
    return start, data, thetas


def test_follower_needs_a_keyframe_first_and_buffers_deltas_until_then() -> None:
    start, data, thetas = _stream(4)
    f = ThetaFollower()
    assert f.keyframe_wanted and f.current is None
    assert f.feed(decode_delta(data[0])) is Outcome.BUFFERED
    assert f.feed(decode_delta(data[1])) is Outcome.BUFFERED
    assert f.current is None and f.keyframe_wanted
    assert f.feed(start) is Outcome.ADVANCED  # the keyframe, then the buffered deltas on it
    assert not f.keyframe_wanted
    assert f.current is not None and f.current.update == 2
    assert f.current.theta.tobytes() == thetas[1].theta.tobytes()
    assert f.feed(decode_delta(data[2])) is Outcome.ADVANCED and f.current.update == 3
    assert f.feed(decode_delta(data[1])) is Outcome.STALE


def test_follower_gap_asks_for_a_keyframe_and_keeps_the_verified_theta() -> None:
    start, data, thetas = _stream(6)
    f = ThetaFollower()
    f.feed(start)
    f.feed(decode_delta(data[0]))
    # data[1] is lost: data[2] does not follow update 1
    assert f.feed(decode_delta(data[2])) is Outcome.BUFFERED
    assert f.keyframe_wanted and f.gaps == 1
    assert f.current is not None and f.current.theta.tobytes() == thetas[0].theta.tobytes()
    assert f.feed(decode_delta(data[3])) is Outcome.BUFFERED and f.gaps == 1
    assert f.feed(thetas[1]) is Outcome.ADVANCED  # keyframe of update 2; buffered 2→3, 3→4 apply
    assert f.current.update == 4 and f.current.theta.tobytes() == thetas[3].theta.tobytes()
    assert not f.keyframe_wanted
    assert f.feed(thetas[2]) is Outcome.STALE  # an older keyframe changes nothing


def test_follower_rejects_a_delta_whose_reconstruction_does_not_match() -> None:
    start, data, thetas = _stream(3)
    f = ThetaFollower()
    f.feed(start)
    fields = msgpack.unpackb(data[0])
    signs = bytearray(fields[9])
    signs[0] ^= 1  # one parameter moves the wrong way: a valid message, a wrong θ
    fields[9] = bytes(signs)
    corrupt = decode_delta(msgpack.packb(fields))
    assert f.feed(corrupt) is Outcome.MISMATCH
    assert f.mismatches == 1 and f.keyframe_wanted
    assert f.current is start  # still the last verified θ
    assert f.feed(decode_delta(data[1])) is Outcome.BUFFERED
    assert f.feed(thetas[0]) is Outcome.ADVANCED
    assert f.current.update == 2 and f.current.theta.tobytes() == thetas[1].theta.tobytes()


def test_follower_new_incarnation_needs_its_keyframe() -> None:
    start, data, _ = _stream(1)
    f = ThetaFollower()
    f.feed(start)
    other = ThetaMessage(INC + 1, 0, start.theta, start.obs_mean, start.obs_std, 5.0)
    fields = msgpack.unpackb(data[0])
    fields[1] = INC + 1
    assert f.feed(decode_delta(msgpack.packb(fields))) is Outcome.BUFFERED
    assert f.keyframe_wanted
    assert f.feed(other) is Outcome.ADVANCED  # a new learner's θ at update 0 is not "older"
    assert f.current.incarnation == INC + 1 and f.current.update == 1


def test_follower_buffer_is_bounded_to_the_newest() -> None:
    start, data, thetas = _stream(10)
    f = ThetaFollower(max_buffered=3)
    for b in data:
        f.feed(decode_delta(b))
    assert f.feed(thetas[6]) is Outcome.ADVANCED  # keyframe at 7; 7→8, 8→9, 9→10 were kept
    assert f.current.update == 10 and f.current.theta.tobytes() == thetas[9].theta.tobytes()


def test_follower_buffer_evicts_another_learners_deltas_first() -> None:
    """A restarted learner numbers its updates from where its checkpoint was, often below the
    old one's: a full buffer drops the old incarnation's deltas, not the new one's lower ones."""
    start, data, thetas = _stream(6)
    f = ThetaFollower(max_buffered=3)
    old = msgpack.unpackb(data[0])
    for base in (40, 41, 42):  # the old learner's deltas, far ahead in update numbers
        fields = list(old)
        fields[1], fields[2] = INC - 1, base
        f.feed(decode_delta(msgpack.packb(fields)))
    for b in data[2:5]:  # this learner's 2→3, 3→4, 4→5, each arriving into a full buffer
        assert f.feed(decode_delta(b)) is Outcome.BUFFERED
    assert f.feed(thetas[1]) is Outcome.ADVANCED  # keyframe at 2: all three of its deltas apply
    assert f.current.update == 5 and f.current.theta.tobytes() == thetas[4].theta.tobytes()


def test_digest_is_blake2b_of_the_little_endian_floats() -> None:
    theta = np.arange(3, dtype=np.float32)
    mean, std = np.zeros(1, np.float32), np.ones(1, np.float32)
    raw = theta.astype("<f4").tobytes() + mean.astype("<f4").tobytes() + std.tobytes()
    assert theta_digest(theta, mean, std) == hashlib.blake2b(raw, digest_size=8).digest()
