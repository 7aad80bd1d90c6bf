"""The learner's ingest of whole result messages, against the same records one at a time, and
what it does when results arrive faster than updates use them."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from dfd.learner.batcher import Verdict
from dfd.learner.options import LearnerOptions
from dfd.learner.service import Learner
from dfd.learner.transport import RESULTS, STATUS, Inbox, Message, declared_records
from dfd.protocol.errors import ProtocolError
from dfd.protocol.keys import Keys, parse_results_key_worker
from dfd.protocol.records import Result, decode_results, encode_result, encode_results
from dfd.protocol.relay import batch_header, encode_senders, join_batches, relay_worker_id

MAX_STEPS = 50
KEYS = Keys("ing")


def make(method: str = "dfd", batch_size: int = 8, **kw) -> Learner:
    opts = LearnerOptions(
        env="InvertedPendulum-v5",
        run_id="ing",
        policy="linear",
        noise_size=2**20,
        batch_size=batch_size,
        method=method,
        **{"max_staleness": 3, **kw},
    ).validate()
    return Learner.create(opts, 4, 1, MAX_STEPS)


class PlainNoise:
    """The noise table behind its per-offset interface only (no `data` to gather from)."""

    def __init__(self, table) -> None:
        self.size, self._table = table.size, table

    def get(self, offset: int, dim: int) -> np.ndarray:
        return self._table.get(offset, dim)

    def valid_offset(self, offset, dim) -> bool:
        return self._table.valid_offset(offset, dim)


def one_by_one(learner: Learner, key: str, payload: bytes) -> None:
    """The ingest of a message as a loop over its records (`ingest_result` each)."""
    try:
        incarnation, worker = parse_results_key_worker(key)
    except ProtocolError:
        learner.rejected["bad_key"] += 1
        return
    if incarnation != learner.incarnation:
        learner.rejected["other_incarnation"] += 1
        return
    try:
        results = decode_results(payload)
    except ProtocolError:
        learner.rejected["malformed"] += 1
        return
    accepted = sum(learner.ingest_result(r) for r in results)
    if worker is not None and accepted:
        learner.results_by_worker[worker] += accepted


def messages(learner: Learner, rng: np.random.Generator, update: int, count: int):
    """(key, payload) of `count` messages of mixed records: fresh, delayed, too stale, future,
    evaluations, bad lengths and seeds, with now and then a malformed or foreign message."""
    d, size = learner.spec.num_params, learner.noise.size
    for _ in range(count):
        worker = f"w{rng.integers(3)}"
        key = KEYS.results_for(learner.incarnation, worker)
        kind = rng.random()
        if kind < 0.05:
            yield (
                KEYS.results_for(learner.incarnation + 1, worker),
                encode_result(Result(1.0, 0, 1, 0)),
            )
            continue
        if kind < 0.08:
            yield key, b"\x93\x01\x02"
            continue
        rs = []
        for _ in range(int(rng.integers(1, 20))):
            u = max(0, update - int(rng.integers(-1, 7)))
            r = rng.random()
            seed = int(rng.integers(0, size - d)) * (1 if rng.random() < 0.5 else -1)
            length = int(rng.integers(1, MAX_STEPS + 1))
            if r < 0.05:
                seed = None
            elif r < 0.08:
                length = MAX_STEPS + 1
            elif r < 0.11:
                seed = size - d + 1 + int(rng.integers(0, 5))
            rs.append(Result(float(rng.normal() * 10), seed, length, u))
        yield key, encode_results(rs) if len(rs) > 1 or rng.random() < 0.5 else encode_result(rs[0])


@pytest.mark.parametrize("method", ["dfd", "fd", "es"])
def test_whole_messages_give_what_one_record_at_a_time_gives(method: str) -> None:
    """Same θ bit for bit after every update, same metrics, counters, rejections, evaluations
    and pending results. The reference also takes its batches as Result lists and reads ε
    one offset at a time."""
    fast, ref = make(method), make(method)
    ref.incarnation = fast.incarnation
    ref.noise = PlainNoise(ref.noise)
    take = ref.batcher.take
    ref.batcher.take = lambda u: list(take(u))
    rng = np.random.default_rng(3)
    updates = 0
    for round_ in range(40):
        for key, payload in messages(fast, rng, fast.update, 6):
            fast.ingest_results(key, payload, now=float(round_))
            one_by_one(ref, key, payload)
        while fast.ready():
            assert ref.ready()
            assert fast.step() == ref.step()
            assert fast.theta.tobytes() == ref.theta.tobytes()
            updates += 1
        assert not ref.ready()
    assert updates >= 20
    assert fast.batcher.counters() == ref.batcher.counters()
    assert fast.rejected == ref.rejected and fast.results_by_worker == ref.results_by_worker
    assert fast.batcher.pending_results() == ref.batcher.pending_results()
    assert {u: fast.evals.returns(u) for u in fast.evals.updates()} == {
        u: ref.evals.returns(u) for u in ref.evals.updates()
    }
    for reason in ("bad_length", "bad_seed", "future_update", "malformed", "other_incarnation"):
        assert fast.rejected[reason] > 0, reason


def odd_messages(learner: Learner, rng: np.random.Generator, update: int, count: int):
    """`messages` plus what only the block path could get wrong: one-record batches, batches
    whose types are right but a value is not (NaN reward, length 0, a negative update, a seed
    outside int64), int rewards (decided record by record), a bad key."""
    d, size = learner.spec.num_params, learner.noise.size
    key = KEYS.results_for(learner.incarnation, "odd")
    for key_payload in messages(learner, rng, update, count):
        yield key_payload
        kind = rng.random()
        seed = int(rng.integers(0, size - d))
        fresh = [float(rng.normal()), seed, int(rng.integers(1, MAX_STEPS)), update]
        if kind < 0.15:
            yield key, msgpack.packb([fresh])
        elif kind < 0.2:
            bad = [[float("nan"), seed, 3, update], [0.5, -1, 0, update], [0.5, 2, 3, -1]]
            yield key, msgpack.packb([fresh, bad[int(rng.integers(3))], fresh])
        elif kind < 0.23:
            yield key, msgpack.packb([fresh, [1.0, 2**63, 3, update]])
        elif kind < 0.26:
            yield key, msgpack.packb([fresh, [1, seed, 3, update]])
        elif kind < 0.28:
            yield "dfd/ing/results/not-a-number/w", msgpack.packb([fresh])


@pytest.mark.parametrize("method", ["dfd", "fd", "es"])
def test_a_drain_taken_in_at_once_gives_what_one_message_at_a_time_gives(method: str) -> None:
    """`ingest_result_messages` (the loop's path: every result message of one inbox drain)
    against `ingest_results` per message: same θ after every update, counters, rejections,
    evaluations, pending results and per-worker counts and staleness."""
    block, ref = make(method), make(method)
    ref.incarnation = block.incarnation
    rng = np.random.default_rng(11)
    updates = 0
    for round_ in range(60):
        drain = list(odd_messages(block, rng, block.update, int(rng.integers(1, 9))))
        block.ingest_result_messages(drain, now=float(round_))
        for key, payload in drain:
            ref.ingest_results(key, payload, now=float(round_))
        while block.ready():
            assert ref.ready()
            assert block.step() == ref.step()
            assert block.theta.tobytes() == ref.theta.tobytes()
            updates += 1
        assert not ref.ready()
    assert updates >= 20
    assert block.batcher.counters() == ref.batcher.counters()
    assert block.rejected == ref.rejected
    assert block.results_by_worker == ref.results_by_worker
    assert block.staleness_by_worker == ref.staleness_by_worker
    assert block.batcher.pending_results() == ref.batcher.pending_results()
    assert {u: block.evals.returns(u) for u in block.evals.updates()} == {
        u: ref.evals.returns(u) for u in ref.evals.updates()
    }
    for reason in ("bad_length", "bad_seed", "malformed", "other_incarnation", "bad_key"):
        assert block.rejected[reason] > 0, reason


def test_a_flood_still_updates_and_every_result_has_one_fate() -> None:
    """Results arrive ten times faster than updates use them: pending stays bounded (the oldest
    are dropped as overflow), an update follows every drain that completes a batch, and every
    record offered ends under exactly one counted fate."""
    learner = make(batch_size=10, max_staleness=50)
    b = learner.batcher
    key = KEYS.results_for(learner.incarnation, "flood")
    rng = np.random.default_rng(5)
    d, size = learner.spec.num_params, learner.noise.size
    offered = 0
    for _drain in range(60):
        for _ in range(10):  # one drain: 10 messages of 10 fresh records each
            rs = [
                Result(float(rng.normal()), int(rng.integers(0, size - d)), 1, learner.update)
                for _ in range(10)
            ]
            offered += len(rs)
            learner.ingest_results(key, encode_results(rs))
            assert len(b.pending_results()) <= b.max_pending
        before = learner.update
        learner.step()  # the loop makes one update per drain here: ten times too few
        assert learner.update == before + 1
    counts = b.counts
    assert counts[Verdict.OVERFLOW_DROPPED] > 0 and learner.update == 60
    validation = sum(v for k, v in learner.rejected.items() if k != "too_stale")
    assert offered == validation + sum(counts.values())
    assert counts[Verdict.ACCEPTED] == b.taken + len(b.pending_results())
    assert b.taken == 60 * 10 and len(b.pending_results()) == b.max_pending - 10
    assert counts[Verdict.STALE_DROPPED] == learner.rejected["too_stale"] == 0


def test_the_inbox_is_bounded_and_counts_the_records_it_drops() -> None:
    batch = encode_results([Result(1.0, 0, 1, 0)] * 16)
    big = encode_results([Result(1.0, 0, 1, 0)] * 300)  # a 0xdc array header
    inbox = Inbox(max_messages=3, max_bytes=10**6)
    for _ in range(5):
        inbox.put(Message(RESULTS, "k", batch))
    inbox.put(Message(RESULTS, "k", big))
    inbox.put(Message(RESULTS, "k", encode_result(Result(1.0, 0, 1, 0))))
    inbox.put(Message(STATUS, "s", b"x"))
    assert len(inbox) == 3 and inbox.overflow == 5
    assert inbox.dropped() == {"inbox_overflow": 2 * 16 + 300 + 1, "inbox_overflow_status": 1}
    assert len(inbox.drain()) == 3 and len(inbox) == 0
    by_bytes = Inbox(max_messages=100, max_bytes=len(batch) + 10)
    by_bytes.put(Message(RESULTS, "k", batch))
    by_bytes.put(Message(RESULTS, "k", batch))
    assert len(by_bytes) == 1 and by_bytes.dropped() == {"inbox_overflow": 16}
    by_bytes.drain()
    by_bytes.put(Message(RESULTS, "k", batch))  # room again once drained
    assert len(by_bytes) == 1
    assert declared_records(b"") == 1 and declared_records(b"\x94\xcb") == 1


def test_a_batch_with_results_max_staleness_old_updates() -> None:
    """θ_{u+1} entering the window evicts θ_{u − max_staleness}; the batch's diagnostics read
    the θ of its oldest results before that."""
    learner = make(batch_size=4, max_staleness=3)
    key = KEYS.results_for(learner.incarnation, "w")
    d, size = learner.spec.num_params, learner.noise.size
    rng = np.random.default_rng(8)

    def four(u: int) -> bytes:
        rs = [Result(float(rng.normal()), int(rng.integers(0, size - d)), 1, u) for _ in range(4)]
        return encode_results(rs)

    for u in (0, 1, 2):  # three updates from fresh results
        learner.ingest_results(key, four(u))
        learner.step()
    learner.ingest_results(key, four(0))  # then a batch of results of θ_0
    fields = learner.step()
    assert learner.update == 4 and fields["mean_staleness"] == 3.0
    assert fields["nu_over_sigma_eps"] > 0


RELAY = "host-9-77"


def relayed(learner: Learner, rng: np.random.Generator, update: int, count: int):
    """`count` host relay messages (key, batch, senders) and, for each, the per-worker messages
    it stands for (key ``<relay>.<slot>``, payload): valid batches of fresh, delayed, too stale,
    future and evaluation records from three slots, now and then with int rewards (which the
    block path leaves to the record-by-record decoder) or a relay-dropped count. Each slot's
    records come in the order of their update, as a one-env worker's do (--batch-order start
    reads that order)."""
    d, size = learner.spec.num_params, learner.noise.size
    for _ in range(count):
        parts: list[tuple[int, list[Result]]] = []
        int_rewards = rng.random() < 0.15
        for _ in range(int(rng.integers(1, 6))):
            rs = []
            for _ in range(int(rng.integers(1, 8))):
                u = max(0, update - int(rng.integers(-1, 7)))
                seed = int(rng.integers(0, size - d)) * (1 if rng.random() < 0.5 else -1)
                reward = float(rng.normal() * 10)
                rs.append(
                    Result(
                        int(reward) if int_rewards else reward,
                        None if rng.random() < 0.05 else seed,
                        int(rng.integers(1, MAX_STEPS + 1)),
                        u,
                    )
                )
            parts.append((int(rng.integers(3)), rs))
        # a one-env worker reports its episodes in the order of the θ they started on
        for slot in range(3):
            mine = [rs for s, rs in parts if s == slot]
            ordered = iter(sorted((r for rs in mine for r in rs), key=lambda r: r.update))
            for rs in mine:
                rs[:] = [next(ordered) for _ in rs]
        slots, counts = [], []
        for slot, rs in parts:
            if slots and slots[-1] == slot:
                counts[-1] += len(rs)
            else:
                slots.append(slot)
                counts.append(len(rs))
        bodies = []
        for _, rs in parts:
            data = encode_results(rs)
            n, start = batch_header(data)
            bodies.append((n, data[start:]))
        dropped = int(rng.integers(1, 4)) if rng.random() < 0.1 else 0
        message = (
            KEYS.results_for(learner.incarnation, RELAY),
            join_batches(bodies),
            encode_senders(slots, counts, dropped),
        )
        originals = [
            (KEYS.results_for(learner.incarnation, relay_worker_id(RELAY, s)), encode_results(rs))
            for s, rs in parts
        ]
        yield message, originals, dropped


@pytest.mark.parametrize("order", ["arrival", "start", "merge"])
@pytest.mark.parametrize("path", ["drain", "message"])
def test_a_relayed_batch_gives_what_its_workers_own_messages_give(order: str, path: str) -> None:
    """A host relay's batch with its senders against the same records as each worker's own
    messages: same θ after every update, counters, pending results, and per-worker counts and
    staleness under each worker's own id (which --batch-order start also tracks); what the
    relay dropped is counted as relay_overflow."""
    relay, ref = make(batch_order=order), make(batch_order=order)
    ref.incarnation = relay.incarnation
    rng = np.random.default_rng(21)
    updates = dropped_total = 0
    for round_ in range(50):
        drain = list(relayed(relay, rng, relay.update, int(rng.integers(1, 5))))
        if path == "drain":
            relay.ingest_result_messages([m for m, _, _ in drain], now=float(round_))
        else:
            for (key, payload, senders), _, _ in drain:
                relay.ingest_results(key, payload, now=float(round_), senders=senders)
        ref.ingest_result_messages([o for _, os, _ in drain for o in os], now=float(round_))
        dropped_total += sum(n for _, _, n in drain)
        while relay.ready():
            assert ref.ready()
            assert relay.step() == ref.step()
            assert relay.theta.tobytes() == ref.theta.tobytes()
            updates += 1
        assert not ref.ready()
    assert updates >= 15
    assert relay.batcher.counters() == ref.batcher.counters()
    assert relay.batcher.pending_results() == ref.batcher.pending_results()
    assert relay.results_by_worker == ref.results_by_worker
    assert set(relay.results_by_worker) == {f"{RELAY}.{s}" for s in range(3)}
    assert relay.staleness_by_worker == ref.staleness_by_worker
    assert dropped_total > 0
    assert relay.rejected.pop("relay_overflow") == dropped_total
    assert relay.rejected == ref.rejected


def test_senders_that_do_not_fit_the_batch_reject_the_message() -> None:
    learner = make()
    key = KEYS.results_for(learner.incarnation, RELAY)
    d, size = learner.spec.num_params, learner.noise.size
    batch = encode_results([Result(1.0, int(size - d - 1 - i), 3, 0) for i in range(4)])
    for senders in (encode_senders([0], [3]), b"\x93", encode_senders([0, 1], [2, 2])[:-1]):
        learner.ingest_result_messages([(key, batch, senders)])
        learner.ingest_results(key, batch, senders=senders)
    assert learner.rejected == {"malformed": 6}
    assert not learner.results_by_worker and not learner.batcher.pending_results()
    learner.ingest_result_messages([(key, batch, encode_senders([0, 1], [1, 3]))])
    assert learner.results_by_worker == {f"{RELAY}.0": 1, f"{RELAY}.1": 3}


def test_any_senders_bytes_are_taken_or_rejected_and_counted() -> None:
    """Fuzzed senders attachments on a valid relayed batch: the learner never raises; each
    message is either taken in whole (its senders fit the batch) or rejected as malformed."""
    learner = make(max_staleness=50)
    key = KEYS.results_for(learner.incarnation, RELAY)
    d, size = learner.spec.num_params, learner.noise.size
    rng = np.random.default_rng(9)
    good = encode_senders([0, 1, 2], [1, 2, 1])
    rejected = 0
    for _ in range(200):
        batch = encode_results(
            [Result(float(rng.normal()), int(rng.integers(0, size - d)), 3, 0) for _ in range(4)]
        )
        raw = bytes(good)
        i = int(rng.integers(0, len(raw)))
        op = rng.integers(3)
        if op == 0:
            raw = raw[:i] + bytes([int(rng.integers(256))]) + raw[i + 1 :]
        elif op == 1:
            raw = raw[:i]
        else:
            raw = raw + rng.bytes(int(rng.integers(1, 8)))
        before = dict(learner.rejected)
        n_before = sum(learner.results_by_worker.values())
        learner.ingest_result_messages([(key, batch, raw)])
        if learner.rejected.get("malformed", 0) > before.get("malformed", 0):
            rejected += 1
            assert sum(learner.results_by_worker.values()) == n_before
        else:
            assert sum(learner.results_by_worker.values()) == n_before + 4
    assert rejected > 50
