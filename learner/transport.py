"""The learner's Zenoh session: everything the learner sends and receives, and nothing else.

Subscriptions are callbacks that only copy the payload into a bounded inbox (`Inbox`), so Zenoh's
threads always drain: with BLOCK congestion control a consumer that stalls makes the publisher's
transport close after 5 s. Decoding and validation happen on the learner's own loop. When the
inbox is full (the learner is far behind), new messages are dropped and counted (result records
by the count each message declares), never blocking.

θ goes out with DROP congestion control: a worker that does not drain (stopped, or on a link
slower than the θ messages) misses θ messages instead of holding the learner's put. With BLOCK,
one SIGSTOPped worker (d = 67k, 8 updates/s) filled its socket buffers in ~3 s and then stalled
every update of the run for 5 s, until Zenoh closed that worker's transport. A worker only ever
uses the newest θ, and the loop sends θ_u again after 2 s without an update; a worker that
misses a delta asks the ``latest_theta`` queryable for a keyframe.

The ``learner_status`` queryable answers with the figures the loop last handed over (refreshed
every second), so a status view that joins late gets them at once; nothing is put for it.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import zenoh

from dfd.protocol.codec import ThetaMessage, encode_theta
from dfd.protocol.keys import Keys
from dfd.protocol.zenoh_config import build_config

log = logging.getLogger(__name__)

RESULTS = "results"
OBS = "obs"
STATUS = "status"


@dataclass(frozen=True, slots=True)
class Message:
    kind: str  # RESULTS | OBS | STATUS
    key: str
    payload: bytes
    attachment: bytes | None = None  # a host relay's senders (dfd.protocol.relay)


DEFAULT_INBOX_MESSAGES = 200_000
DEFAULT_INBOX_BYTES = 64 * 2**20


def declared_records(payload: bytes) -> int:
    """How many records a results payload declares (its msgpack array header), without decoding
    it: the count of a batch, 1 for a bare record or anything else."""
    if len(payload) < 2:
        return 1
    b = payload[0]
    if 0x90 <= b <= 0x9F:
        n, first = b & 0x0F, payload[1]
    elif b == 0xDC and len(payload) >= 4:
        n, first = int.from_bytes(payload[1:3], "big"), payload[3]
    elif b == 0xDD and len(payload) >= 6:
        n, first = int.from_bytes(payload[1:5], "big"), payload[5]
    else:
        return 1
    return n if 0x90 <= first <= 0x9F or first in (0xDC, 0xDD) else 1


class Inbox:
    """A bounded multi-producer queue that never blocks its producers (Zenoh callbacks).

    At most `max_messages` messages and `max_bytes` payload bytes wait; a message that arrives at
    a full inbox is dropped and counted (`dropped`): result records by the count their message
    declares, other messages one each. The learner's loop empties the inbox on every pass, so it
    fills only while the loop is held up for long (a checkpoint on a slow disk, a stopped process).
    """

    def __init__(
        self, max_messages: int = DEFAULT_INBOX_MESSAGES, max_bytes: int = DEFAULT_INBOX_BYTES
    ) -> None:
        self._q: deque[Message] = deque()
        self._max = max_messages
        self._max_bytes = max_bytes
        self._bytes = 0
        self._cond = threading.Condition()
        self.overflow = 0
        """Messages dropped, of any kind."""
        self._dropped_records = 0
        self._dropped_other: dict[str, int] = {}

    def put(self, msg: Message) -> None:
        with self._cond:
            if len(self._q) >= self._max or self._bytes + len(msg.payload) > self._max_bytes:
                self.overflow += 1
                if msg.kind == RESULTS:
                    self._dropped_records += declared_records(msg.payload)
                else:
                    self._dropped_other[msg.kind] = self._dropped_other.get(msg.kind, 0) + 1
                return
            self._q.append(msg)
            self._bytes += len(msg.payload)
            self._cond.notify()

    def drain(self, timeout: float = 0.0) -> list[Message]:
        """Everything queued now; waits up to `timeout` seconds for the first message."""
        with self._cond:
            if not self._q and timeout > 0:
                self._cond.wait(timeout)
            out = list(self._q)
            self._q.clear()
            self._bytes = 0
            return out

    def dropped(self) -> dict[str, int]:
        """What a full inbox dropped, by reason: ``inbox_overflow`` counts result records,
        ``inbox_overflow_<kind>`` other messages; only reasons with drops appear."""
        with self._cond:
            out = {f"inbox_overflow_{k}": n for k, n in self._dropped_other.items()}
            if self._dropped_records:
                out["inbox_overflow"] = self._dropped_records
            return out

    def __len__(self) -> int:
        return len(self._q)


class LearnerTransport:
    """Owns the learner's session; use `open_learner_transport` to get one that always closes."""

    def __init__(self, session: zenoh.Session, keys: Keys, inbox: Inbox) -> None:
        self.session = session
        self.keys = keys
        self.inbox = inbox
        self._config_bytes = b""
        self._status_bytes = b""
        self._keyframe: ThetaMessage | bytes | None = None  # θ_u's keyframe, encoded on demand
        self._workers: set[str] = set()
        self._lock = threading.Lock()
        block = zenoh.CongestionControl.BLOCK
        self._theta_pub = session.declare_publisher(
            keys.theta, congestion_control=zenoh.CongestionControl.DROP
        )
        self._control_pub = session.declare_publisher(keys.control, congestion_control=block)
        self._decls = [
            session.declare_subscriber(keys.results_all, self._on_results),
            session.declare_subscriber(keys.obs_stats, self._on_obs),
            session.declare_subscriber(keys.status_all, self._on_status),
            session.declare_queryable(keys.config, self._on_config_query),
            session.declare_queryable(keys.latest_theta, self._on_theta_query),
            session.declare_queryable(keys.learner_status, self._on_learner_status_query),
            session.liveliness().declare_subscriber(
                keys.workers, self._on_liveliness, history=True
            ),
        ]

    # --------------------------------------------------------------- callbacks (Zenoh threads)
    def _on_results(self, sample: zenoh.Sample) -> None:
        attachment = sample.attachment
        self.inbox.put(
            Message(
                RESULTS,
                str(sample.key_expr),
                sample.payload.to_bytes(),
                None if attachment is None else attachment.to_bytes(),
            )
        )

    def _on_obs(self, sample: zenoh.Sample) -> None:
        self.inbox.put(Message(OBS, str(sample.key_expr), sample.payload.to_bytes()))

    def _on_status(self, sample: zenoh.Sample) -> None:
        self.inbox.put(Message(STATUS, str(sample.key_expr), sample.payload.to_bytes()))

    def _on_config_query(self, query: zenoh.Query) -> None:
        if self._config_bytes:
            query.reply(self.keys.config, self._config_bytes)

    def _on_learner_status_query(self, query: zenoh.Query) -> None:
        payload = self._status_bytes  # replaced whole by the loop: no lock needed
        if payload:
            query.reply(self.keys.learner_status, payload)

    def _on_theta_query(self, query: zenoh.Query) -> None:
        with self._lock:
            keyframe = self._keyframe
            if isinstance(keyframe, ThetaMessage):
                # encoded once per θ asked for, not once per update (most are sent as deltas)
                keyframe = self._keyframe = encode_theta(keyframe)
            elif callable(keyframe):  # a replay state, encoded once when first asked for
                keyframe = self._keyframe = keyframe()
        if keyframe is not None:
            query.reply(self.keys.latest_theta, keyframe)

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._workers.add(key)
            else:
                self._workers.discard(key)

    # --------------------------------------------------------------- learner loop side
    @property
    def worker_count(self) -> int:
        with self._lock:
            return len(self._workers)

    def set_config(self, payload: bytes) -> None:
        self._config_bytes = payload

    def set_learner_status(self, payload: bytes) -> None:
        """What the ``learner_status`` queryable answers from now on (the loop's latest)."""
        self._status_bytes = payload

    def publish_theta(
        self, payload: bytes, keyframe: ThetaMessage | bytes | Callable[[], bytes]
    ) -> None:
        """Put ``payload`` (θ_u's keyframe, delta or replay) on the θ key; ``keyframe`` (a
        message, its encoding when ``payload`` is that, or a function that encodes the replay
        state) is what the ``latest_theta`` queryable answers."""
        with self._lock:
            self._keyframe = keyframe
        self._theta_pub.put(payload)

    def publish_control(self, payload: bytes) -> None:
        self._control_pub.put(payload)

    def close(self) -> None:
        for d in self._decls:
            try:
                d.undeclare()
            except Exception:  # already gone with the session
                log.debug("undeclare failed", exc_info=True)
        for p in (self._theta_pub, self._control_pub):
            try:
                p.undeclare()
            except Exception:
                log.debug("undeclare failed", exc_info=True)


@contextmanager
def open_learner_transport(
    keys: Keys,
    *,
    mode: str,
    listen: tuple[str, ...],
    connect: tuple[str, ...],
    config_file: Path | None,
    multicast: bool,
    inbox_size: int = DEFAULT_INBOX_MESSAGES,
) -> Iterator[LearnerTransport]:
    config = build_config(
        mode=mode, listen=listen, connect=connect, config_file=config_file, multicast=multicast
    )
    session = zenoh.open(config)
    transport = None
    try:
        transport = LearnerTransport(session, keys, Inbox(inbox_size))
        yield transport
    finally:
        if transport is not None:
            transport.close()
        session.close()
