"""θ beats: the round trip and what the decoder refuses."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from dfd.protocol.beat import (
    BEAT_FORMAT,
    MAX_BEAT_BYTES,
    ThetaBeat,
    decode_beat,
    encode_beat,
    is_beat,
)
from dfd.protocol.codec import INT64_MAX, ThetaMessage, encode_theta
from dfd.protocol.errors import ProtocolError

DIGEST = bytes(range(8))


@pytest.mark.parametrize(("inc", "update"), [(0, 0), (7, 123), (INT64_MAX, INT64_MAX)])
def test_round_trip(inc: int, update: int) -> None:
    beat = ThetaBeat(inc, update, DIGEST)
    data = encode_beat(beat)
    assert is_beat(data) and len(data) <= MAX_BEAT_BYTES
    assert decode_beat(data) == beat


def test_a_keyframe_is_not_a_beat() -> None:
    msg = ThetaMessage(
        incarnation=1,
        update=2,
        theta=np.zeros(5, np.float32),
        obs_mean=np.zeros(2, np.float32),
        obs_std=np.ones(2, np.float32),
        obs_clip=5.0,
        eval_quota=0,
    )
    data = encode_theta(msg)
    assert not is_beat(data)
    with pytest.raises(ProtocolError):
        decode_beat(data)


@pytest.mark.parametrize(
    "obj",
    [
        [BEAT_FORMAT, 1, 2],  # a field missing
        [BEAT_FORMAT, 1, 2, DIGEST, 0],  # one too many
        [BEAT_FORMAT + 1, 1, 2, DIGEST],  # another format
        [True, 1, 2, DIGEST],
        [BEAT_FORMAT, -1, 2, DIGEST],
        [BEAT_FORMAT, 1, -2, DIGEST],
        [BEAT_FORMAT, True, 2, DIGEST],
        [BEAT_FORMAT, 1, 2.0, DIGEST],
        [BEAT_FORMAT, 1, 2, DIGEST[:7]],
        [BEAT_FORMAT, 1, 2, "01234567"],
        {"format": BEAT_FORMAT},
    ],
)
def test_malformed_beats_are_refused(obj) -> None:
    with pytest.raises(ProtocolError):
        decode_beat(msgpack.packb(obj, use_bin_type=True))


def test_bounds_and_garbage() -> None:
    with pytest.raises(ProtocolError):
        decode_beat(b"")
    with pytest.raises(ProtocolError):
        decode_beat(bytes(MAX_BEAT_BYTES + 1))
    with pytest.raises(ProtocolError):
        ThetaBeat(1, 2, b"short")
    good = encode_beat(ThetaBeat(3, 4, DIGEST))
    rng = np.random.default_rng(0)
    for _ in range(2000):  # mutated and truncated beats: a beat or ProtocolError, nothing else
        buf = bytearray(good)
        for _ in range(int(rng.integers(1, 4))):
            buf[int(rng.integers(len(buf)))] = int(rng.integers(256))
        cut = bytes(buf[: int(rng.integers(1, len(buf) + 1))])
        try:
            beat = decode_beat(cut)
        except ProtocolError:
            continue
        assert isinstance(beat, ThetaBeat) and len(beat.digest) == 8
