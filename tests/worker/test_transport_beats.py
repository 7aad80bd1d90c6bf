"""A worker's θ intake and beats: a beat of the θ held is a sign of life; one naming a θ the
worker does not hold (newer, another incarnation's, another digest) makes it ask for the
learner's latest θ."""

from __future__ import annotations

import numpy as np
import pytest

from dfd.protocol.beat import ThetaBeat, encode_beat
from dfd.protocol.codec import ThetaMessage, encode_theta
from dfd.protocol.noise import NoiseTable
from dfd.protocol.replay import ReplayFollower
from dfd.worker.transport import WorkerTransport


def keyframe(inc: int, update: int, value: float = 0.5) -> ThetaMessage:
    return ThetaMessage(
        incarnation=inc,
        update=update,
        theta=np.full(7, value, np.float32),
        obs_mean=np.zeros(3, np.float32),
        obs_std=np.ones(3, np.float32),
        obs_clip=5.0,
        eval_quota=0,
    )


def same(a: ThetaMessage | None, b: ThetaMessage) -> bool:
    return a is not None and (a.incarnation, a.update, a.digest) == (
        b.incarnation,
        b.update,
        b.digest,
    )


def intake(replay: bool) -> tuple[WorkerTransport, ThetaMessage]:
    """A transport without a session (no keys: it never queries) holding keyframe (4, 10)."""
    t = WorkerTransport(session=None)
    if replay:
        t.follower = ReplayFollower(NoiseTable.in_memory(1, 4096), window=4)
    held = keyframe(4, 10)
    t._theta_queue.append(encode_theta(held))
    assert same(t.take_theta(), held)
    if replay:  # a keyframe alone cannot be replayed from: adopt a state's worth of "held"
        t.follower.state_wanted = False
    assert not t.theta_wanted
    return t, held


@pytest.mark.parametrize("replay", [False, True])
def test_a_beat_of_the_theta_held_is_a_sign_of_life(replay: bool) -> None:
    t, held = intake(replay)
    heard = t.last_heard
    t._theta_queue.append(encode_beat(ThetaBeat(4, 10, held.digest)))
    t._theta_queue.append(encode_beat(ThetaBeat(4, 9, b"\0" * 8)))  # older than what is held
    assert t.take_theta() is None  # nothing new to hand out
    assert not t.theta_wanted
    assert t.last_heard > heard
    counts = t.theta_counts()
    assert counts["beats"] == 2 and counts["behind"] == 0 and counts["bad"] == 0


@pytest.mark.parametrize("replay", [False, True])
@pytest.mark.parametrize(
    "beat",
    [
        lambda held: ThetaBeat(4, 11, b"\1" * 8),  # a newer θ: a delta or replay was missed
        lambda held: ThetaBeat(5, 0, held.digest),  # another learner incarnation
        lambda held: ThetaBeat(4, 10, b"\2" * 8),  # update 10, but not the learner's θ_10
    ],
)
def test_a_beat_of_another_theta_asks_for_the_latest(replay: bool, beat) -> None:
    t, held = intake(replay)
    t._theta_queue.append(encode_beat(beat(held)))
    assert t.take_theta() is None
    assert t.theta_wanted  # the next pass asks the latest-θ query
    assert same(t.follower.current, held)  # and evaluates the θ it has meanwhile
    assert t.theta_counts()["behind"] == 1


def test_a_malformed_beat_is_counted_and_dropped() -> None:
    t, held = intake(False)
    t._theta_queue.append(encode_beat(ThetaBeat(4, 10, held.digest))[:-1])
    assert t.take_theta() is None and not t.theta_wanted
    assert t.theta_counts()["bad"] == 1 and t.bad_theta == 1


class NoReplies:
    """A session whose latest-θ query ends without a reply (no learner, or a reply that did not
    make it through a thin link in time); it records each query's timeout."""

    def __init__(self) -> None:
        self.timeouts: list[float] = []
        self.reply: list = []

    def get(self, key, handler=None, timeout: float = 0.0):
        self.timeouts.append(timeout)
        if handler is not None:  # the background query: its callbacks, at once
            for r in self.reply:
                handler_reply, _ = handler
                handler_reply(r)
            handler[1]()
            return None
        return list(self.reply)


def test_an_unanswered_query_is_asked_again_with_twice_the_timeout(monkeypatch) -> None:
    """A replay state over a thin link can take longer than the first timeout: asking again at
    the same timeout would queue state behind state for ever, so each unanswered query doubles
    the next one's timeout (the blocking fetch up to FETCH_TIMEOUT_MAX_S, the background query up
    to QUERY_TIMEOUT_MAX_S), and an answer brings it back to the start."""
    from types import SimpleNamespace

    from dfd.protocol.keys import Keys
    from dfd.worker import transport as tr

    session = NoReplies()
    t = WorkerTransport(session=session)
    keys = Keys("run")
    for _ in range(6):
        assert t.fetch_theta(keys, timeout=1.0) is None
    assert session.timeouts == [2.0, 4.0, 8.0, 8.0, 8.0, 8.0]  # capped: a stop waits ≤ 8 s
    # the background query keeps doubling up to its own cap (callbacks stand for zenoh's)
    t.keys = keys
    monkeypatch.setattr(
        tr.zenoh.handlers, "Callback", lambda on_reply, on_done: (on_reply, on_done)
    )
    session.timeouts.clear()
    for _ in range(4):
        t._keyframe_asked = -1e9  # due at once
        t.take_theta()
    assert session.timeouts == [16.0, 30.0, 30.0, 30.0]
    # an answer (a keyframe) resets it
    held = keyframe(4, 10)
    session.reply = [SimpleNamespace(ok=SimpleNamespace(payload=SimpleNamespace(
        to_bytes=lambda: encode_theta(held))))]  # fmt: skip
    assert same(t.fetch_theta(keys, timeout=1.0), held)
    assert t.query_timeout == tr.KEYFRAME_RETRY_S
