"""θ deltas over real Zenoh: a lost, a corrupted and a garbled delta, a late joiner and a learner
restart each end in a verified θ, and no θ a worker's transport hands out was ever unverified.

A real learner (a thread running `serve`) trains InvertedPendulum-v5 with a real worker. Beside
it the test runs the real worker θ intake (`WorkerTransport.take_theta`, as the worker loop calls
it) as a *probe* and records every θ it hands out. In the first test the probe sits behind a lossy
relay: a Zenoh session that republishes the learner's θ stream on another run's key, dropping one
delta, flipping a sign bit of another (a valid message that reconstructs a wrong θ) and truncating
a third, and that answers the probe's keyframe queries from its own follower of the stream. In the
second the probe joins late, directly on the learner, and the learner is stopped and resumed (a
new incarnation) on the same port while the probe's session stays open. Each run ends with the
probe's θ equal, bit for bit, to the θ in the learner's final checkpoint (the θ it paired results
with).
"""

from __future__ import annotations

import threading

import msgpack
import zenoh

from dfd.learner.state import load_state
from dfd.protocol.codec import ThetaMessage, encode_theta
from dfd.protocol.delta import ThetaDelta, ThetaFollower, decode_theta_stream
from dfd.protocol.keys import Keys
from dfd.protocol.zenoh_config import build_config
from tests.integration.helpers import (
    DELTA_TRAIN,
    LearnerThread,
    Probe,
    WorkerThread,
    final_theta,
    free_port,
    learner_options,
    probe_ends_at,
    read_metrics,
    read_summary,
    wait_for,
    worker_options,
)

TRAIN = DELTA_TRAIN


class LossyRelay:
    """Republishes run ``src``'s θ stream as run ``dst``'s, spoiling chosen deltas; answers
    ``dst``'s keyframe queries from its own follower of the (unspoiled) stream."""

    def __init__(self, learner_port: int, listen_port: int, src: Keys, dst: Keys, spoil) -> None:
        config = build_config(
            mode="peer",
            listen=(f"tcp/127.0.0.1:{listen_port}",),
            connect=(f"tcp/127.0.0.1:{learner_port}",),
            multicast=False,
        )
        self.session = zenoh.open(config)
        self.src, self.dst, self.spoil = src, dst, dict(spoil)
        self.lock = threading.Lock()
        self.follower = ThetaFollower()
        self.digests: dict[tuple[int, int], bytes] = {}  # every θ the learner sent
        self.deltas = 0
        self.spoiled: list[str] = []
        self._pub = self.session.declare_publisher(dst.theta)
        self._decls = [
            self.session.declare_subscriber(src.theta, self._on_theta),
            self.session.declare_queryable(dst.latest_theta, self._on_query),
        ]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._fetch_keyframes, daemon=True)
        self._thread.start()

    def _record(self, msg: ThetaMessage | ThetaDelta) -> None:
        with self.lock:
            self.digests[(msg.incarnation, msg.update)] = msg.digest
            self.follower.feed(msg)

    def _on_theta(self, sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        msg = decode_theta_stream(data)
        self._record(msg)
        if isinstance(msg, ThetaDelta):
            self.deltas += 1
            how = self.spoil.pop(self.deltas, None)
            if how == "drop":
                self.spoiled.append(how)
                return
            if how == "flip":
                fields = msgpack.unpackb(data)
                signs = bytearray(fields[9])
                signs[0] ^= 0x01  # parameter 0 moves the other way
                fields[9] = bytes(signs)
                data = msgpack.packb(fields)
            elif how == "truncate":
                data = data[: len(data) // 2]
            if how is not None:
                self.spoiled.append(how)
        self._pub.put(data)

    def _on_query(self, query: zenoh.Query) -> None:
        with self.lock:
            cur = self.follower.current
        if cur is not None:
            query.reply(self.dst.latest_theta, encode_theta(cur))

    def _fetch_keyframes(self) -> None:
        while not self._stop.is_set():
            with self.lock:
                wanted = self.follower.keyframe_wanted
            if wanted:
                for reply in self.session.get(self.src.latest_theta, timeout=1.0):
                    if reply.ok is not None:
                        self._record(decode_theta_stream(reply.ok.payload.to_bytes()))
            self._stop.wait(0.05)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(10)
        for d in self._decls:
            d.undeclare()
        self._pub.undeclare()
        self.session.close()


def test_lost_corrupted_and_garbled_deltas_end_in_a_verified_theta(tmp_path):
    port, relay_port = free_port(), free_port()
    opts = learner_options(tmp_path, port, total_timesteps=40_000, **TRAIN)
    learner = LearnerThread(opts).start()
    spoil = {3: "drop", 12: "flip", 21: "truncate"}  # apart: each ends in its own keyframe
    relay = LossyRelay(port, relay_port, Keys("test"), Keys("lossy"), spoil)
    probe = Probe(relay_port, Keys("lossy"))
    worker = WorkerThread(worker_options(port, envs_per_worker=4, seed=1)).start()
    try:
        assert learner.join(240) == 0
        update, theta = final_theta(opts.resolved_run_dir)
        assert update == read_summary(opts.resolved_run_dir)["updates"] > 24
        assert wait_for(lambda: probe_ends_at(probe, update, theta), 20), (
            f"probe at {probe.current.update if probe.current else None}, learner at {update}"
        )
    finally:
        worker.stop()
        probe.close()
        relay.close()
    assert sorted(relay.spoiled) == ["drop", "flip", "truncate"]
    follower = probe.transport.follower
    assert follower.gaps >= 2  # the dropped delta, the one after the truncated one
    assert follower.mismatches == 1  # the flipped sign bit
    assert probe.transport.bad_theta == 1  # the truncated message
    assert probe.transport.keyframe_requests >= 3
    # every θ handed out carries the digest the learner sent for that update
    for msg in probe.seen:
        assert relay.digests[(msg.incarnation, msg.update)] == msg.digest
    updates = [m.update for m in probe.seen]
    assert updates == sorted(set(updates))


def test_a_late_joiner_and_a_restarted_learner_end_in_a_verified_theta(tmp_path):
    port = free_port()
    opts = learner_options(tmp_path, port, total_timesteps=10**9, **TRAIN)
    first = LearnerThread(opts).start()
    worker = WorkerThread(worker_options(port, envs_per_worker=4, seed=2)).start()
    probe = None
    second = None
    try:
        run_dir = opts.resolved_run_dir
        assert wait_for(lambda: (run_dir / "metrics.jsonl").exists() and read_metrics(run_dir), 120)
        assert wait_for(lambda: read_metrics(run_dir)[-1]["update"] >= 4, 120)
        probe = Probe(port, Keys("test"))  # joins at update ≥ 4: needs a keyframe first
        assert wait_for(lambda: probe.current is not None, 30)
        joined_at = probe.current.update
        assert joined_at >= 4
        assert wait_for(lambda: probe.current.update >= joined_at + 3, 120)
        first.stop_event.set()
        assert first.join(60) == 0
        old_update, old_theta = final_theta(run_dir)
        old_incarnation = load_state(run_dir / "checkpoint.npz").incarnation
        assert wait_for(lambda: probe_ends_at(probe, old_update, old_theta), 20)

        worker.stop()  # a stopped learner ends the run for its workers; the probe stays
        budget = read_summary(run_dir)["timesteps"] + 5_000
        second = LearnerThread(
            learner_options(tmp_path, port, total_timesteps=budget, resume=True, **TRAIN)
        ).start()
        worker = WorkerThread(worker_options(port, envs_per_worker=4, seed=3)).start()
        assert second.join(240) == 0
        new_update, new_theta = final_theta(run_dir)
        new_incarnation = load_state(run_dir / "checkpoint.npz").incarnation
        assert new_incarnation != old_incarnation and new_update > old_update
        assert wait_for(lambda: probe_ends_at(probe, new_update, new_theta, new_incarnation), 20), (
            f"probe at {probe.current.incarnation, probe.current.update}, "
            f"learner at {new_incarnation, new_update}"
        )
    finally:
        worker.stop()
        if probe is not None:
            probe.close()
        first.stop_event.set()
        if second is not None:
            second.stop_event.set()
    follower = probe.transport.follower
    assert follower.mismatches == 0
    assert follower.deltas_applied > 0 and follower.keyframes >= 2
    seen = [(m.incarnation, m.update) for m in probe.seen]
    assert seen[0][0] == old_incarnation and seen[-1][0] == new_incarnation
    # never back to the old learner once the new one's θ was taken
    first_new = [i for i, (inc, _) in enumerate(seen) if inc == new_incarnation][0]
    assert all(inc == new_incarnation for inc, _ in seen[first_new:])
