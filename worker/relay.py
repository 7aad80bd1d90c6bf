"""The host relay: a host's rollout processes' results go upstream as one message a millisecond.

A learner spends about as much on taking in a message as on 2 results in it (docs/performance.md),
so many one-env workers, each sending its episodes as they end, bound a learner by their
messages. The `dfd-worker` parent, which runs the host's router (:func:`open_host_router`), also
runs this relay: its rollout processes put their batches on host-local relay keys
(:meth:`~dfd.protocol.keys.Keys.relay_for`), and the relay sends what arrived meanwhile as one
batch, with a senders attachment naming each process's share (:mod:`dfd.protocol.relay`), at most
every `every_s` (1 ms). Nothing waits longer than that for company: the first batch after a quiet
spell leaves at once.

The records are not decoded here, only their batch's header read: a batch whose header is not a
result batch's is dropped and counted (`malformed`); the learner checks everything else. While the
link upstream blocks (a learner that stopped reading), at most `max_pending` results wait; more are
dropped, counted, and reported to the learner with the next message (``dropped`` in the senders),
so they appear among its rejected results.

The processes' observation deltas go through the relay too (``relay_obs`` keys): it merges them
(the running moments add up exactly, Chan et al.) and sends one delta per run at most every
`obs_every_s` (50 ms) on the run's ``obs_stats`` key. Each process sends a delta every 200
observations while it is young, so without this a thousand young processes would send the
learner tens of thousands of deltas a second.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from dataclasses import dataclass

import msgpack
import zenoh

from dfd.protocol.errors import ProtocolError
from dfd.protocol.keys import RELAY_ALL, RELAY_OBS_ALL, Keys, parse_relay_key, parse_relay_obs_key
from dfd.protocol.normalizer import RunningStat, decode_obs_delta, encode_obs_delta
from dfd.protocol.records import MAX_BATCH_BYTES, MAX_BATCH_RECORDS
from dfd.protocol.relay import batch_header, encode_senders, join_batches

log = logging.getLogger(__name__)

RELAY_EVERY_S = 0.001
"""Default interval between two messages of one relay (--relay-ms 1)."""
RELAY_OBS_EVERY_S = 0.05
"""Interval between two merged observation deltas of one run."""
RELAY_MAX_PENDING = 16 * MAX_BATCH_RECORDS
"""Results held while the link upstream blocks, ~1.4 MB of typical records."""
MAX_PUBLISHERS = 8
"""Result publishers (one per run and learner incarnation) kept declared; older ones go."""
SETTLE_S = 0.2
"""On close, the relay first waits until its processes have sent nothing for this long."""
SETTLE_MAX_S = 2.0


@dataclass
class RelayCounters:
    messages_in: int = 0
    results_in: int = 0
    messages_out: int = 0
    results_out: int = 0
    dropped: int = 0
    """Results that found the buffer full."""
    malformed: int = 0
    """Messages whose payload is not a result batch, or whose key is not a relay key."""
    lost: int = 0
    """Results whose message upstream failed (the session closed under it)."""
    obs_in: int = 0
    obs_out: int = 0


class HostRelay:
    """Relays the results put on `session`'s relay keys as `relay_id`'s batches (see module)."""

    def __init__(
        self,
        session: zenoh.Session,
        relay_id: str,
        every_s: float = RELAY_EVERY_S,
        max_pending: int = RELAY_MAX_PENDING,
        obs_every_s: float = RELAY_OBS_EVERY_S,
    ) -> None:
        if every_s <= 0 or obs_every_s <= 0:
            raise ValueError(f"intervals must be > 0, got {every_s}, {obs_every_s}")
        self.session = session
        self.relay_id = relay_id
        self.every_s = every_s
        self.obs_every_s = obs_every_s
        self.max_pending = max_pending
        self.counters = RelayCounters()
        self._cond = threading.Condition()
        # (run, incarnation) -> [(slot, records, their bytes)], in arrival order
        self._pending: dict[tuple[str, int], list[tuple[int, int, memoryview]]] = {}
        self._held = 0
        self._dropped: Counter[tuple[str, int]] = Counter()  # not reported upstream yet
        self._last_in = time.monotonic()
        self._stopping = False
        self._closed = False
        self._obs: dict[str, RunningStat] = {}  # run -> merged deltas not sent yet
        self._pubs: dict[tuple[str, int], zenoh.Publisher] = {}
        self._obs_pubs: dict[str, zenoh.Publisher] = {}
        self._subs = [
            session.declare_subscriber(RELAY_ALL, self._on_batch),
            session.declare_subscriber(RELAY_OBS_ALL, self._on_obs),
        ]
        self._thread = threading.Thread(target=self._run, name="host-relay", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------ Zenoh's callback thread
    def _on_batch(self, sample: zenoh.Sample) -> None:
        self.offer(str(sample.key_expr), sample.payload.to_bytes())

    def offer(self, key: str, data: bytes) -> None:
        """Take in one rollout process's batch put on relay key `key` (never blocks)."""
        try:
            run_id, incarnation, slot = parse_relay_key(key)
            n, start = batch_header(data)
        except ProtocolError as exc:
            with self._cond:
                self.counters.malformed += 1
            log.debug("host relay: dropped a message: %s", exc)
            return
        where = (run_id, incarnation)
        with self._cond:
            self._last_in = time.monotonic()
            if self._held + n > self.max_pending:
                self.counters.dropped += n
                self._dropped[where] += n
                return
            if not self._pending:
                self._cond.notify()  # the relay thread waits for a first batch; later ones join it
            self._pending.setdefault(where, []).append((slot, n, memoryview(data)[start:]))
            self._held += n
            self.counters.messages_in += 1
            self.counters.results_in += n

    def _on_obs(self, sample: zenoh.Sample) -> None:
        self.offer_obs(str(sample.key_expr), sample.payload.to_bytes())

    def offer_obs(self, key: str, data: bytes) -> None:
        """Take in one rollout process's observation delta put on relay key `key`."""
        try:
            run_id, _slot = parse_relay_obs_key(key)
            delta = decode_obs_delta(data, _obs_dim(data))
        except ProtocolError as exc:
            with self._cond:
                self.counters.malformed += 1
            log.debug("host relay: dropped an observation delta: %s", exc)
            return
        with self._cond:
            merged = self._obs.get(run_id)
            if merged is not None and merged.dim != delta.dim:  # a new run's env under that id
                self._obs.pop(run_id)
                merged = None
            if not self._obs:
                self._cond.notify()
            if merged is None:
                self._obs[run_id] = delta
            else:
                merged.merge(delta)
            self.counters.obs_in += 1

    # ------------------------------------------------------------ the relay's thread
    def _run(self) -> None:
        last = last_obs = -float("inf")
        while True:
            with self._cond:
                while True:
                    now = time.monotonic()
                    due = []
                    if self._pending:
                        due.append(last + self.every_s)
                    if self._obs:
                        due.append(last_obs + self.obs_every_s)
                    if self._stopping or (due and min(due) <= now):
                        break
                    # company for the first batch, until its message is due or the relay closes
                    self._cond.wait(min(due) - now if due else None)
                pending: dict = {}
                obs: dict[str, RunningStat] = {}
                dropped: dict = {}
                if self._pending and (self._stopping or last + self.every_s <= now):
                    pending, self._pending, self._held = self._pending, {}, 0
                    dropped = {w: self._dropped.pop(w) for w in pending if w in self._dropped}
                    last = now
                if self._obs and (self._stopping or last_obs + self.obs_every_s <= now):
                    obs, self._obs = self._obs, {}
                    last_obs = now
                if self._stopping and not pending and not obs:
                    return  # nothing left
            for where, items in pending.items():
                self._send(where, items, dropped.get(where, 0))
            for run_id, stat in obs.items():
                self._send_obs(run_id, stat)

    def _send_obs(self, run_id: str, stat: RunningStat) -> None:
        pub = self._obs_pubs.get(run_id)
        try:
            if pub is None:
                if len(self._obs_pubs) >= MAX_PUBLISHERS:
                    self._obs_pubs.pop(next(iter(self._obs_pubs))).undeclare()
                pub = self._obs_pubs[run_id] = self.session.declare_publisher(
                    Keys(run_id).obs_stats, congestion_control=zenoh.CongestionControl.BLOCK
                )
            pub.put(encode_obs_delta(stat))
        except Exception as exc:  # the session closing under the relay
            log.warning("host relay: an observation delta could not be sent: %s", exc)
        else:
            self.counters.obs_out += 1

    def _send(
        self, where: tuple[str, int], items: list[tuple[int, int, memoryview]], dropped: int
    ) -> None:
        start = 0
        while start < len(items):
            end, records, size = start, 0, 5
            while end < len(items) and (
                end == start
                or (
                    records + items[end][1] <= MAX_BATCH_RECORDS
                    and size + len(items[end][2]) <= MAX_BATCH_BYTES
                )
            ):
                records += items[end][1]
                size += len(items[end][2])
                end += 1
            chunk = items[start:end]
            slots: list[int] = []
            counts: list[int] = []
            for slot, n, _ in chunk:
                if slots and slots[-1] == slot:
                    counts[-1] += n
                else:
                    slots.append(slot)
                    counts.append(n)
            payload = join_batches([(n, body) for _, n, body in chunk])
            try:
                self._publisher(where).put(
                    payload, attachment=encode_senders(slots, counts, dropped)
                )
            except Exception as exc:  # the session closing under the relay
                self.counters.lost += records
                log.warning("host relay: %d results could not be sent: %s", records, exc)
            else:
                self.counters.messages_out += 1
                self.counters.results_out += records
                dropped = 0
            start = end

    def _publisher(self, where: tuple[str, int]) -> zenoh.Publisher:
        pub = self._pubs.get(where)
        if pub is None:
            if len(self._pubs) >= MAX_PUBLISHERS:
                oldest = next(iter(self._pubs))
                self._pubs.pop(oldest).undeclare()
            run_id, incarnation = where
            key = Keys(run_id).results_for(incarnation, self.relay_id)
            pub = self._pubs[where] = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK
            )
        return pub

    # ------------------------------------------------------------ the end
    def close(self, settle_s: float = SETTLE_S, settle_max_s: float = SETTLE_MAX_S) -> None:
        """Send everything received, once the processes have gone quiet (`settle_s` without a
        message, at most `settle_max_s`), then stop relaying; a second call does nothing."""
        if self._closed:
            return
        self._closed = True
        t0 = time.monotonic()
        while True:
            with self._cond:
                quiet = time.monotonic() - self._last_in
            if quiet >= settle_s or time.monotonic() - t0 >= settle_max_s:
                break
            time.sleep(min(0.05, settle_s - quiet))
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:
                log.debug("undeclare failed", exc_info=True)
        with self._cond:
            self._stopping = True
            self._cond.notify()
        self._thread.join()
        for pub in [*self._pubs.values(), *self._obs_pubs.values()]:
            try:
                pub.undeclare()
            except Exception:
                log.debug("undeclare failed", exc_info=True)
        c = self.counters
        log.info(
            "host relay: %d results in %d messages from this host's processes, sent in %d "
            "messages; %d observation deltas merged into %d%s",
            c.results_in,
            c.messages_in,
            c.messages_out,
            c.obs_in,
            c.obs_out,
            "".join(
                f"; {n} {what}"
                for n, what in (
                    (c.dropped, "results dropped (buffer full)"),
                    (c.malformed, "malformed messages dropped"),
                    (c.lost, "results lost at the end"),
                )
                if n
            ),
        )


def _obs_dim(data: bytes) -> int:
    """The observation dim an encoded delta declares (its mean's bytes / 8), for decoding it;
    ProtocolError if it declares none."""
    try:
        obj = msgpack.unpackb(data) if len(data) <= 1 << 20 else None
    except Exception:
        obj = None
    if type(obj) is not list or len(obj) != 3 or type(obj[1]) is not bytes or not obj[1]:
        raise ProtocolError("not an observation delta [count, mean, M2]")
    return max(1, len(obj[1]) // 8)
