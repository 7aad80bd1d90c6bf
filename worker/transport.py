"""The worker's Zenoh session: fetch the run config and θ, put results, stats and status.

Workers run in client mode (peers would form a full mesh through gossip). The θ subscription is a
callback that only queues the payload (a bounded queue: a worker that falls far behind loses the
oldest, which its :class:`~dfd.protocol.delta.ThetaFollower` sees as a gap), so it always drains;
decoding, applying deltas and checking digests happen on the worker's loop. When the follower
wants a keyframe (no θ yet, a gap, a digest mismatch, a new learner) the transport asks the
learner's ``latest_theta`` queryable without waiting for the answer: the reply joins the same
queue, and until then the worker keeps evaluating the last θ it verified.

A host with several rollout processes has one link upstream: `open_host_router` runs a Zenoh
router in the `dfd-worker` parent, connected to `--connect` with the `--zenoh-config` (TLS,
credentials), and listening only on a unix socket in a directory of mode 0700, so that no other
host and no other user of this one can reach it. The rollout processes are its clients; every
message they subscribe to crosses the host's link once, whatever their number, and the router
fans it out locally (through shared memory when Zenoh's is on).
"""

from __future__ import annotations

import json
import logging
import math
import os
import secrets
import shutil
import socket
import tempfile
import threading
import time
from collections import Counter, deque
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from dfd.protocol.beat import ThetaBeat, decode_beat, is_beat
from dfd.protocol.codec import ThetaMessage
from dfd.protocol.delta import (
    DELTA_FORMAT,
    Outcome,
    ThetaDelta,
    ThetaFollower,
    decode_theta_stream,
)
from dfd.protocol.errors import ProtocolError
from dfd.protocol.keys import DISCOVER_CONFIG, Keys, validate_worker_id
from dfd.protocol.noise import NoiseTable
from dfd.protocol.replay import ReplayDelta, ReplayFollower, ReplayState, decode_replay_stream
from dfd.protocol.runconfig import RunConfig, decode_run_config
from dfd.protocol.zenoh_config import build_config
from dfd.worker.relay import HostRelay

log = logging.getLogger(__name__)

THETA_QUEUE = 256
"""θ messages held between two passes of the worker loop (deltas come one per update)."""
KEYFRAME_RETRY_S = 2.0
"""A keyframe query is answered within this long or given up (and asked again if still wanted)."""
KEYFRAME_MIN_GAP_S = 0.1
"""Keyframe queries start at most this often, whatever the learner answers."""
QUERY_TIMEOUT_MAX_S = 30.0
"""A latest-θ query that went unanswered is asked again with twice its timeout, up to this: on a
thin link a replay state (185 KB on Hopper-v5, 432 KB at Ant's d: 1.5 and 3.5 s at 1 Mbit/s)
takes longer than KEYFRAME_RETRY_S, and asking again at the same timeout only queues another
state behind the first, for ever. An answered query brings the timeout back to the start."""
FETCH_TIMEOUT_MAX_S = 8.0
"""The same for a blocking fetch (:meth:`WorkerTransport.fetch_theta`, while the worker has no θ
or has paused), lower so that a stop request waits at most this long."""


def decode_theta_message(
    data: bytes,
) -> ThetaMessage | ThetaDelta | ReplayDelta | ReplayState | ThetaBeat:
    """Whatever the learner's θ key or query carries: a keyframe, a sign delta, a replay, a
    replay state or a beat (told apart by the version tag); anything else raises ProtocolError."""
    if is_beat(data):
        return decode_beat(data)
    if len(data) >= 2 and 0x90 <= data[0] <= 0x9F and data[1] == DELTA_FORMAT:
        return decode_theta_stream(data)
    return decode_replay_stream(data)


_FOLLOWER_COUNTS = {
    "keyframes": "keyframes",
    "states": "states",
    "applied": ("deltas_applied", "replays_applied"),
    "gaps": "gaps",
    "missing": "missing",
    "mismatches": "mismatches",
    "stale": "stale",
}


def _follower_counts(follower: ThetaFollower | ReplayFollower) -> dict[str, int]:
    out = {}
    for name, attrs in _FOLLOWER_COUNTS.items():
        attrs = (attrs,) if isinstance(attrs, str) else attrs
        out[name] = sum(int(getattr(follower, a, 0)) for a in attrs)
    return out


class WorkerTransport:
    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self._lock = threading.Lock()
        self._theta_queue: deque[bytes] = deque(maxlen=THETA_QUEUE)
        self.follower: ThetaFollower | ReplayFollower = ThetaFollower()
        self._replay_context: tuple[NoiseTable, int] | None = None  # (noise, window)
        self.replay_unready = 0  # replays that came before the run's noise table was known
        self._taken: tuple[int, int] | None = None  # (incarnation, update) last handed out
        self._keyframe_asked = -1e9
        self._keyframe_pending = False  # a query is out and has not finished
        self._keyframe_replied = False  # the query out has had a reply
        self.query_timeout = KEYFRAME_RETRY_S  # doubled after each unanswered query
        self.keyframe_requests = 0
        self.last_heard = -math.inf  # monotonic time of the last valid θ message, new or not
        self.beats = 0
        self.behind = 0  # beats that named a θ this worker does not hold (it then fetches)
        self._follower_counts: Counter[str] = Counter()  # of followers switched away from
        self._ended: set[int] = set()
        self._decls: list = []
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._result_pubs: dict[int, zenoh.Publisher] = {}  # by learner incarnation
        self.keys: Keys | None = None
        self.worker_id: str | None = None
        self.relay_slot: int | None = None  # set: results go to the host relay, as this slot
        self.bad_theta = 0
        self.bad_control = 0

    # --------------------------------------------------------------- discovery and config
    def discover_run_ids(self, timeout: float = 2.0) -> list[str]:
        ids = set()
        for reply in self.session.get(DISCOVER_CONFIG, timeout=timeout):
            if reply.ok is None:
                continue
            try:
                ids.add(decode_run_config(reply.ok.payload.to_bytes()).run_id)
            except ProtocolError as exc:
                log.warning("ignoring a malformed run config from %s: %s", reply.ok.key_expr, exc)
        return sorted(ids)

    def fetch_config(self, keys: Keys, timeout: float = 2.0) -> RunConfig | None:
        for reply in self.session.get(keys.config, timeout=timeout):
            if reply.ok is None:
                continue
            try:
                cfg = decode_run_config(reply.ok.payload.to_bytes())
            except ProtocolError as exc:
                log.warning("ignoring a malformed run config: %s", exc)
                continue
            if cfg.run_id == keys.run_id:
                return cfg
        return None

    def set_replay_context(self, noise: NoiseTable, window: int) -> None:
        """What following exact replays takes (--theta-delta replay): the run's noise table and
        the θs to keep (the learner's max_staleness + 1). Until it is set, a replay state only
        brings its θ and replays wait for the next state."""
        if self._replay_context != (noise, window):
            self._replay_context = (noise, window)
            if isinstance(self.follower, ReplayFollower):
                self._switch(ReplayFollower(noise, window))

    def theta_counts(self) -> dict[str, int]:
        """What following θ took so far, over every follower this transport has had: keyframes
        and replay states adopted (a fetch or a broadcast), deltas and replays applied, gaps,
        replays that named an older θ not held (missing), digest mismatches, messages not newer
        than the θ held (stale), malformed ones (bad) and latest-θ queries made."""
        counts = Counter(self._follower_counts)
        for name, n in _follower_counts(self.follower).items():
            counts[name] += n
        counts["bad"] = self.bad_theta
        counts["beats"] = self.beats
        counts["behind"] = self.behind
        counts["queries"] = self.keyframe_requests
        return dict(counts)

    def _switch(self, follower: ThetaFollower | ReplayFollower) -> None:
        """Follow θ with another kind of follower, starting from the θ held (as a keyframe)."""
        current = self.follower.current
        self._follower_counts.update(_follower_counts(self.follower))
        self.follower = follower
        if current is not None:
            follower.feed(current)

    @property
    def theta_wanted(self) -> bool:
        """The follower needs the learner's latest θ: a keyframe, or under replay a state."""
        f = self.follower
        return f.state_wanted if isinstance(f, ReplayFollower) else f.keyframe_wanted

    def _feed(self, msg: ThetaMessage | ThetaDelta | ReplayDelta | ReplayState) -> Outcome | None:
        """Give ``msg`` to the follower its kind needs, switching kinds when the learner's θ
        stream does; None when it cannot be used yet (a replay before the noise table)."""
        if isinstance(msg, (ReplayDelta, ReplayState)):
            if self._replay_context is None:
                if isinstance(msg, ReplayState):  # its θ is verified: evaluate it meanwhile
                    return self.follower.feed(msg.message)
                self.replay_unready += 1
                return None
            if not isinstance(self.follower, ReplayFollower):
                self._switch(ReplayFollower(*self._replay_context))
        elif isinstance(msg, ThetaDelta) and isinstance(self.follower, ReplayFollower):
            self._switch(ThetaFollower())
        return self.follower.feed(msg)

    def fetch_theta(self, keys: Keys, timeout: float = 2.0) -> ThetaMessage | None:
        """Ask for the learner's keyframe and wait for it: the newest verified θ once one came,
        None if no learner answered."""
        answered = False
        self.keyframe_requests += 1
        timeout = max(timeout, min(self.query_timeout, FETCH_TIMEOUT_MAX_S))
        for reply in self.session.get(keys.latest_theta, timeout=timeout):
            if reply.ok is None:
                continue
            try:
                msg = decode_replay_stream(reply.ok.payload.to_bytes())  # a keyframe or a state
                if isinstance(msg, ReplayDelta):
                    raise ProtocolError("a replay is not an answer to a θ query")
            except ProtocolError as exc:
                self.bad_theta += 1
                log.warning("ignoring a malformed θ reply: %s", exc)
                continue
            self.last_heard = time.monotonic()
            self._feed(msg)
            answered = True
        self._keyframe_asked = time.monotonic()
        self._query_answered(answered, timeout)
        if not answered:
            return None
        self._take_queued()
        return self._hand_out(always=True)

    # --------------------------------------------------------------- subscriptions
    def attach(self, keys: Keys, worker_id: str) -> None:
        """Subscribe to θ and control, announce this worker, declare its publishers."""
        self.keys = keys
        self.worker_id = worker_id
        self._decls += [
            self.session.declare_subscriber(keys.theta, self._on_theta),
            self.session.declare_subscriber(keys.control, self._on_control),
            self.session.liveliness().declare_token(keys.worker(worker_id)),
        ]
        block = zenoh.CongestionControl.BLOCK
        obs_key = keys.obs_stats if self.relay_slot is None else keys.relay_obs(self.relay_slot)
        self._pubs["obs"] = self.session.declare_publisher(obs_key, congestion_control=block)
        self._pubs["status"] = self.session.declare_publisher(
            keys.status(worker_id), congestion_control=zenoh.CongestionControl.DROP
        )

    def _on_theta(self, sample: zenoh.Sample) -> None:
        self._theta_queue.append(sample.payload.to_bytes())

    def _on_keyframe_reply(self, reply: zenoh.Reply) -> None:
        ok = reply.ok
        if ok is not None:
            self._keyframe_replied = True
            self._theta_queue.append(ok.payload.to_bytes())

    def _on_keyframe_done(self) -> None:
        self._query_answered(self._keyframe_replied, self.query_timeout)
        self._keyframe_pending = False

    def _query_answered(self, answered: bool, timeout: float) -> None:
        """The next query's timeout: the start again after an answer, else twice this one's."""
        if answered:
            self.query_timeout = KEYFRAME_RETRY_S
        else:
            self.query_timeout = min(QUERY_TIMEOUT_MAX_S, max(self.query_timeout, 2.0 * timeout))

    def _on_control(self, sample: zenoh.Sample) -> None:
        try:
            obj = json.loads(sample.payload.to_bytes())
            if obj.get("event") == "end" and isinstance(obj.get("incarnation"), int):
                with self._lock:
                    self._ended.add(obj["incarnation"])
            else:
                raise ValueError("unknown control message")
        except (ValueError, AttributeError, UnicodeDecodeError):
            self.bad_control += 1

    def has_theta(self) -> bool:
        """True if a θ message arrived that :meth:`take_theta` has not taken yet."""
        return bool(self._theta_queue)

    def take_theta(self) -> ThetaMessage | None:
        """The newest verified θ if it is newer than the last one handed out, else None.

        Keyframes and deltas received since the last call go through the follower in order;
        when it wants a keyframe, one is asked for: one query at a time, the next as soon as the
        last has finished (at least KEYFRAME_MIN_GAP_S later)."""
        if self._theta_queue:
            self._take_queued()
        if self.theta_wanted and self.keys is not None:
            now = time.monotonic()
            timeout = self.query_timeout
            due = not self._keyframe_pending or now - self._keyframe_asked >= 2 * timeout
            if due and now - self._keyframe_asked >= KEYFRAME_MIN_GAP_S:
                self._keyframe_asked, self._keyframe_pending = now, True
                self._keyframe_replied = False
                self.keyframe_requests += 1
                self.session.get(
                    self.keys.latest_theta,
                    zenoh.handlers.Callback(self._on_keyframe_reply, self._on_keyframe_done),
                    timeout=timeout,
                )
        return self._hand_out()

    def _take_queued(self) -> None:
        q = self._theta_queue
        while q:
            payload = q.popleft()
            try:
                msg = decode_theta_message(payload)
            except ProtocolError as exc:
                self.bad_theta += 1
                log.warning("ignoring a malformed θ: %s", exc)
                continue
            self.last_heard = time.monotonic()  # a repeat of the θ held says the learner is up
            if isinstance(msg, ThetaBeat):
                self._on_beat(msg)
                continue
            if self._feed(msg) is Outcome.MISMATCH:
                log.warning(
                    "θ %s to update %d does not reconstruct the learner's θ (digest): "
                    "asking for a keyframe, evaluating update %d meanwhile",
                    "replay" if isinstance(msg, ReplayDelta) else "delta",
                    msg.update,
                    self.follower.current.update if self.follower.current else -1,
                )

    def _on_beat(self, beat: ThetaBeat) -> None:
        """A beat naming a θ newer than the one held, another incarnation's, or update u with
        another digest: ask for the learner's latest θ (a keyframe or replay state)."""
        self.beats += 1
        cur = self.follower.current
        if cur is not None and cur.incarnation == beat.incarnation:
            if cur.update > beat.update or (
                cur.update == beat.update and cur.digest == beat.digest
            ):
                return  # held already (or the beat is older than what came since)
        self.behind += 1
        f = self.follower
        if isinstance(f, ReplayFollower):
            f.state_wanted = True
        else:
            f.keyframe_wanted = True

    def _hand_out(self, always: bool = False) -> ThetaMessage | None:
        cur = self.follower.current
        if cur is None:
            return None
        key = (cur.incarnation, cur.update)
        if key == self._taken and not always:
            return None
        self._taken = key
        return cur

    def ended(self, incarnation: int) -> bool:
        with self._lock:
            return incarnation in self._ended

    # --------------------------------------------------------------- puts
    def put_results(self, incarnation: int, payload: bytes) -> None:
        pub = self._result_pubs.get(incarnation)
        if pub is None:
            assert self.keys is not None
            if self.relay_slot is None:
                key = self.keys.results_for(incarnation, self.worker_id)
            else:
                key = self.keys.relay_for(incarnation, self.relay_slot)
            pub = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK
            )
            self._result_pubs[incarnation] = pub
        pub.put(payload)

    def put_obs(self, payload: bytes) -> None:
        self._pubs["obs"].put(payload)

    def put_status(self, payload: bytes) -> None:
        self._pubs["status"].put(payload)

    def close(self) -> None:
        for d in self._decls + list(self._pubs.values()) + list(self._result_pubs.values()):
            try:
                d.undeclare()
            except Exception:
                log.debug("undeclare failed", exc_info=True)


class TransportStopError(Exception):
    """Stopped before a session could be opened."""


WAIT_BEFORE_CLOSE = "transport/link/tx/queue/congestion_control/block/wait_before_close"
ZENOH_DEFAULT_WAIT_BEFORE_CLOSE_US = 5_000_000


def hold_blocked_puts(config: zenoh.Config) -> None:
    """Let a put blocked by a stalled learner wait up to the lease, not Zenoh's 5 s.

    Results go out with BLOCK, so when the learner stops draining (a SIGSTOP, a long pause) and
    the socket buffers are full, a put waits. Zenoh closes a transport whose BLOCK messages
    waited `wait_before_close` (5 s by default), and what the worker puts until it reconnects is
    lost. Waiting up to the lease instead keeps the transport through any stall the lease
    tolerates (a learner silent for longer is given up on by Zenoh anyway). A value other than
    Zenoh's default set in --zenoh-config is kept.
    """
    if json.loads(config.get_json(WAIT_BEFORE_CLOSE)) != ZENOH_DEFAULT_WAIT_BEFORE_CLOSE_US:
        return
    lease_ms = json.loads(config.get_json("transport/link/tx/lease"))
    config.insert_json5(WAIT_BEFORE_CLOSE, json.dumps(int(lease_ms) * 1000))


def _open_session(
    *,
    mode: str,
    connect: tuple[str, ...],
    config_file: Path | None,
    multicast: bool,
    stop: threading.Event | None,
    wait_s: float,
    overrides: Mapping[str, object] | None = None,
) -> zenoh.Session:
    """Open the session, retrying while the learner (or router) is unreachable.

    Each attempt is bounded (a client's open otherwise blocks until the other side appears, deaf
    to SIGINT), so a stop request or `wait_s` is honoured between attempts.
    """
    t0 = time.monotonic()
    last_log = -1e9
    while True:
        config = build_config(
            mode=mode,
            connect=connect,
            config_file=config_file,
            multicast=multicast,
            connect_timeout_s=2.0,
            overrides=overrides,
        )
        hold_blocked_puts(config)
        try:
            return zenoh.open(config)
        except zenoh.ZError as exc:
            waited = time.monotonic() - t0
            if stop is not None and stop.is_set():
                raise TransportStopError("stopped while connecting") from None
            if wait_s and waited > wait_s:
                raise TransportStopError(
                    f"could not connect to {','.join(connect)} in {wait_s:g} s: {exc}"
                ) from None
            if waited - last_log >= 10.0:
                last_log = waited
                log.warning("waiting for the learner at %s (%s) ...", ",".join(connect), exc)
            if stop is not None:
                stop.wait(0.5)
            else:
                time.sleep(0.5)


HOST_ROUTER_SOCKET = "router.sock"
LOCAL_PROTOCOL = "unixsock-stream"
_MAX_SOCKET_PATH = 100  # sun_path holds 108 bytes on Linux, 104 on macOS


def _socket_dir() -> str:
    """A fresh directory of mode 0700 for the router's socket, short enough for sun_path."""
    path = tempfile.mkdtemp(prefix="dfd-worker-")
    if len(os.path.join(path, HOST_ROUTER_SOCKET)) > _MAX_SOCKET_PATH:
        os.rmdir(path)
        path = tempfile.mkdtemp(prefix="dfd-worker-", dir="/tmp")
    return path


def host_router_config(
    *, connect: tuple[str, ...], config_file: Path | None, endpoint: str, multicast: bool = False
) -> zenoh.Config:
    """The host router's config: the worker's file and `connect` upstream, `endpoint` below.

    The file's own listen endpoints are replaced by `endpoint` (a worker host serves nothing to
    the network), its mode by "router", and gossip is off: the router talks to what it connects
    to and to its own processes, never to other workers' routers. A file that restricts
    `transport/link/protocols` gets the unix socket added to the list.
    """
    config = build_config(
        mode="router",
        listen=(endpoint,),
        connect=connect,
        config_file=config_file,
        multicast=multicast,
        overrides={"scouting/gossip/enabled": False},
    )
    protocols = json.loads(config.get_json("transport/link/protocols"))
    if isinstance(protocols, list) and LOCAL_PROTOCOL not in protocols:
        config.insert_json5("transport/link/protocols", json.dumps([*protocols, LOCAL_PROTOCOL]))
    hold_blocked_puts(config)
    return config


UPSTREAM_WARN_S = 10.0


def _watch_upstream(
    session: zenoh.Session, connect: tuple[str, ...], done: threading.Event
) -> None:
    """Log when the router's upstream link comes and goes, and every 10 s while it is down: its
    processes only see a learner that does not answer, and why (a refused certificate, a wrong
    address) is in Zenoh's own log."""
    where = ",".join(connect)
    up, since = False, time.monotonic()
    while not done.wait(1.0):
        now_up = bool(list(session.info.routers_zid()) or list(session.info.peers_zid()))
        if now_up != up:
            if now_up:
                log.info("host router: connected to %s", where)
            else:
                log.warning("host router: lost its link to %s; reconnecting", where)
            up, since = now_up, time.monotonic()
        elif not up and time.monotonic() - since >= UPSTREAM_WARN_S:
            log.warning(
                "host router: no link to %s for %.0f s (RUST_LOG=zenoh=info says why)",
                where,
                time.monotonic() - since,
            )
            since = time.monotonic()


@dataclass(frozen=True)
class LocalLink:
    """How a rollout process reaches its host router: the endpoint, and the Zenoh config
    overrides its client session needs (local credentials, when the router has some)."""

    endpoint: str
    overrides: dict[str, object] = field(default_factory=dict)
    relay: str | None = None
    """The id of the host relay its results go through (:mod:`dfd.worker.relay`); None: each
    process sends its own."""


LOCAL_USER = "dfd-local"


def _local_credentials(config: zenoh.Config, sock_dir: str) -> dict[str, object]:
    """Credentials for the local hop, if the router authenticates upstream with a user name.

    Zenoh applies `transport/auth/usrpwd` to every link of a session: a router that presents a
    user and password upstream also asks its own clients for one. It is given a dictionary of one
    fresh random pair, in the socket's 0700 directory, and the processes get that pair (through
    the spawn pipe, never the command line); the upstream user and password stay the router's.
    """
    try:
        user = json.loads(config.get_json("transport/auth/usrpwd/user"))
    except zenoh.ZError:
        user = None
    if not user:
        return {}
    password = secrets.token_urlsafe(24)
    path = os.path.join(sock_dir, "local-credentials.txt")
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(f"{LOCAL_USER}:{password}\n")
    config.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(path))
    return {"transport/auth/usrpwd/user": LOCAL_USER, "transport/auth/usrpwd/password": password}


@contextmanager
def open_host_router(
    *,
    connect: tuple[str, ...],
    config_file: Path | None,
    multicast: bool = False,
    relay_every_s: float = 0.0,
) -> Iterator[LocalLink]:
    """Run this host's Zenoh router; yields how its rollout processes connect to it.

    The router opens at once and keeps connecting upstream in the background (and reconnects
    after a lost link), so a learner that is not up yet is waited for by the processes, as
    without it. With `relay_every_s` > 0 it also relays the processes' results, one message at
    most that often (:class:`~dfd.worker.relay.HostRelay`); on the way out the relay sends what
    it holds before the router closes. The socket's directory is removed last.
    """
    sock_dir = _socket_dir()
    endpoint = f"{LOCAL_PROTOCOL}/{os.path.join(sock_dir, HOST_ROUTER_SOCKET)}"
    try:
        config = host_router_config(
            connect=connect, config_file=config_file, endpoint=endpoint, multicast=multicast
        )
        relay_id = validate_worker_id(f"{socket.gethostname()}-{os.getpid()}")
        link = LocalLink(
            endpoint, _local_credentials(config, sock_dir), relay_id if relay_every_s > 0 else None
        )
        session = zenoh.open(config)
        relay = None
        done = threading.Event()
        watch = threading.Thread(
            target=_watch_upstream, args=(session, connect, done), name="host-router", daemon=True
        )
        try:
            if relay_every_s > 0:
                relay = HostRelay(session, relay_id, relay_every_s)
            log.info(
                "host router: %s upstream, rollout processes on %s", ",".join(connect), endpoint
            )
            watch.start()
            yield link
        finally:
            done.set()
            if relay is not None:
                relay.close()
            if watch.is_alive():
                watch.join(timeout=2.0)
            session.close()
    finally:
        shutil.rmtree(sock_dir, ignore_errors=True)


@contextmanager
def open_worker_transport(
    *,
    mode: str,
    connect: tuple[str, ...],
    config_file: Path | None,
    multicast: bool = False,
    stop: threading.Event | None = None,
    wait_s: float = 0.0,
    overrides: Mapping[str, object] | None = None,
) -> Iterator[WorkerTransport]:
    session = _open_session(
        mode=mode,
        connect=connect,
        config_file=config_file,
        multicast=multicast,
        stop=stop,
        wait_s=wait_s,
        overrides=overrides,
    )
    transport = None
    try:
        transport = WorkerTransport(session)
        yield transport
    finally:
        if transport is not None:
            transport.close()
        session.close()
