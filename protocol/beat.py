"""θ beats: "θ_u is still the newest", in a few dozen bytes, from a learner between updates.

A learner that makes no update for a while (N = 400 on a long-episode task takes tens of seconds
an update) must still say it is up, and a worker that missed θ_u (it was not connected when θ_u
went out, or a message was lost) must learn that θ_u exists. With every θ in full the learner
repeats θ_u's keyframe for both; between keyframes it sends a beat instead of repeating the
delta or replay (7.5 KB a time at N = 400, every 2 s, is more than the updates themselves). A
worker holding θ_u takes a beat as a sign of life; one holding an older θ, another learner
incarnation's or none asks the latest-θ query for a keyframe or replay state, as after a gap.

Wire form, a msgpack array::

    [6, incarnation, update, digest]

``digest`` (8 bytes) is θ_u's :func:`.codec.theta_digest`: a worker holding update u with another
digest has not got the learner's θ_u and fetches it.
"""

from __future__ import annotations

from dataclasses import dataclass

import msgpack

from dfd.protocol.codec import INT64_MAX, THETA_DIGEST_BYTES
from dfd.protocol.errors import ProtocolError, require_bytes, require_int, unpack_strict

__all__ = ["BEAT_FORMAT", "MAX_BEAT_BYTES", "ThetaBeat", "decode_beat", "encode_beat", "is_beat"]

BEAT_FORMAT = 6
MAX_BEAT_BYTES = 64
"""The largest beat: a 4-element array of a tag, two int64 and 8 bytes is at most 30."""


@dataclass(frozen=True)
class ThetaBeat:
    incarnation: int
    """The learner incarnation whose θ this is."""
    update: int
    """u: θ_u is the newest θ of that incarnation."""
    digest: bytes
    """θ_u's digest (:func:`.codec.theta_digest`)."""

    def __post_init__(self) -> None:
        require_int(self.incarnation, "beat incarnation", 0, INT64_MAX)
        require_int(self.update, "beat update", 0, INT64_MAX)
        if not isinstance(self.digest, bytes) or len(self.digest) != THETA_DIGEST_BYTES:
            raise ProtocolError(f"beat digest must be {THETA_DIGEST_BYTES} bytes")


def encode_beat(beat: ThetaBeat) -> bytes:
    return msgpack.packb(
        [BEAT_FORMAT, int(beat.incarnation), int(beat.update), beat.digest], use_bin_type=True
    )


def is_beat(data: bytes) -> bool:
    """Whether ``data`` is tagged as a beat (a fixarray whose first element is BEAT_FORMAT)."""
    return len(data) >= 2 and 0x90 <= data[0] <= 0x9F and data[1] == BEAT_FORMAT


def decode_beat(data: bytes) -> ThetaBeat:
    """The beat ``data`` encodes; anything else (another format, wrong types, extra or missing
    fields, more than MAX_BEAT_BYTES) raises ProtocolError."""
    buf = require_bytes(data, "θ beat", MAX_BEAT_BYTES)
    obj = unpack_strict(buf, "θ beat", max_array_len=4, max_bin_len=THETA_DIGEST_BYTES)
    if type(obj) is not list or len(obj) != 4 or obj[0] != BEAT_FORMAT or type(obj[0]) is not int:
        raise ProtocolError(f"θ beat: expected [{BEAT_FORMAT}, incarnation, update, digest]")
    _, incarnation, update, digest = obj
    if not isinstance(digest, bytes):
        raise ProtocolError("θ beat: digest must be bytes")
    return ThetaBeat(
        incarnation=require_int(incarnation, "beat incarnation", 0, INT64_MAX),
        update=require_int(update, "beat update", 0, INT64_MAX),
        digest=digest,
    )
