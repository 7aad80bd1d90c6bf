"""The host relay on real Zenoh sessions over TCP on 127.0.0.1: a router running the relay, the
rollout processes' client sessions putting on relay keys, a learner-side client subscribed to
results. What leaves is every record that came in, in order, each share named by its slot."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager

import numpy as np
import pytest
import zenoh

from dfd.protocol.keys import Keys, parse_results_key_worker
from dfd.protocol.normalizer import RunningStat, decode_obs_delta, encode_obs_delta
from dfd.protocol.records import MAX_BATCH_RECORDS, Result, decode_results, encode_results
from dfd.protocol.relay import decode_senders
from dfd.protocol.zenoh_config import build_config
from dfd.worker.relay import HostRelay
from tests.integration.helpers import free_port, wait_for

KEYS = Keys("relay-test")
INC = 77
RELAY = "host-1-500"
WAIT_S = 120.0  # only a hang reaches it


class Upstream:
    """The learner's side: every results message, with its senders decoded."""

    def __init__(self, session: zenoh.Session) -> None:
        self.got: list[tuple[str, list[Result], object]] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(KEYS.results_all, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        records = decode_results(sample.payload.to_bytes())
        att = sample.attachment
        senders = None if att is None else decode_senders(att.to_bytes(), len(records))
        with self._lock:
            self.got.append((str(sample.key_expr), records, senders))

    def __len__(self) -> int:
        with self._lock:
            return len(self.got)


@contextmanager
def cluster(**relay_kw) -> Iterator[tuple[HostRelay, zenoh.Session, Upstream]]:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    with ExitStack() as stack:
        router = zenoh.open(build_config(mode="router", listen=(ep,)))
        stack.callback(router.close)
        client = zenoh.open(build_config(mode="client", connect=(ep,)))
        stack.callback(client.close)
        learner = zenoh.open(build_config(mode="client", connect=(ep,)))
        stack.callback(learner.close)
        upstream = Upstream(learner)
        relay = HostRelay(router, RELAY, **relay_kw)
        # Zenoh routes a put only once its subscriber's declaration has reached the publisher's
        # side: wait for both hops (processes -> relay, relay -> learner) to be known
        for session, key in (
            (client, KEYS.relay_for(INC, 0)),
            (client, KEYS.relay_obs(0)),
            (router, KEYS.results_for(INC, RELAY)),
        ):
            probe = session.declare_publisher(key)
            assert wait_for(lambda p=probe: p.matching_status.matching, WAIT_S), key
            probe.undeclare()
        try:
            yield relay, client, upstream
        finally:
            relay.close(settle_s=0.05)


def batch(start: int, n: int) -> list[Result]:
    return [Result(float(start + i), start + i, 1 + i % 5, 3) for i in range(n)]


def put(client: zenoh.Session, slot: int, records: list[Result]) -> None:
    client.put(KEYS.relay_for(INC, slot), encode_results(records))


def test_what_comes_in_meanwhile_leaves_as_one_batch_naming_each_share() -> None:
    # one message an hour: the first batch leaves at once, the rest wait for close()
    with cluster(every_s=3600.0) as (relay, client, upstream):
        a, b, c, d = batch(0, 2), batch(10, 3), batch(20, 1), batch(30, 4)
        put(client, 0, a)
        assert wait_for(lambda: len(upstream) == 1, WAIT_S)
        put(client, 1, b)
        put(client, 1, c)
        put(client, 0, d)
        assert wait_for(lambda: relay.counters.messages_in == 4, WAIT_S)
        assert len(upstream) == 1
        relay.close(settle_s=0.05)
        assert wait_for(lambda: len(upstream) == 2, WAIT_S)
    (key1, rec1, s1), (key2, rec2, s2) = upstream.got
    assert parse_results_key_worker(key1) == (INC, RELAY) == parse_results_key_worker(key2)
    assert rec1 == a and (s1.slots, s1.counts, s1.dropped) == ((0,), (2,), 0)
    assert rec2 == b + c + d and (s2.slots, s2.counts, s2.dropped) == ((1, 0), (4, 4), 0)
    assert (relay.counters.messages_out, relay.counters.results_out) == (2, 10)


def test_a_full_relay_drops_and_reports_what_it_dropped() -> None:
    with cluster(every_s=3600.0, max_pending=5) as (relay, client, upstream):
        put(client, 0, batch(0, 1))
        assert wait_for(lambda: len(upstream) == 1, WAIT_S)
        put(client, 0, batch(10, 3))
        put(client, 1, batch(20, 3))  # 3 + 3 > 5: dropped
        put(client, 1, batch(30, 2))
        assert wait_for(lambda: relay.counters.messages_in == 3, WAIT_S)
        assert wait_for(lambda: relay.counters.dropped == 3, WAIT_S)
        relay.close(settle_s=0.05)
        assert wait_for(lambda: len(upstream) == 2, WAIT_S)
    _, records, senders = upstream.got[1]
    assert records == batch(10, 3) + batch(30, 2)
    assert (senders.slots, senders.counts, senders.dropped) == ((0, 1), (3, 2), 3)


def test_a_pending_run_longer_than_a_batch_leaves_in_batches_of_the_limit() -> None:
    n = MAX_BATCH_RECORDS // 2 - 48  # two fit in a message, three do not
    with cluster(every_s=3600.0) as (relay, client, upstream):
        put(client, 0, batch(0, 1))
        assert wait_for(lambda: len(upstream) == 1, WAIT_S)
        for i in range(3):
            put(client, i, batch(1000 * (i + 1), n))
        assert wait_for(lambda: relay.counters.messages_in == 4, WAIT_S)
        relay.close(settle_s=0.05)
        assert wait_for(lambda: len(upstream) == 3, WAIT_S)
    sizes = [len(r) for _, r, _ in upstream.got]
    assert sizes == [1, 2 * n, n]
    assert [r for _, rs, _ in upstream.got[1:] for r in rs] == [
        r for i in range(3) for r in batch(1000 * (i + 1), n)
    ]


def test_what_is_not_a_result_batch_is_dropped_and_counted() -> None:
    with cluster() as (relay, client, upstream):
        client.put(KEYS.relay_for(INC, 0), b"\xa3abc")  # not a batch
        client.put(f"{KEYS.root}/relay/{INC}/99999", encode_results(batch(0, 1)))  # slot > 65535
        put(client, 2, batch(5, 2))
        assert wait_for(lambda: len(upstream) == 1, WAIT_S)
        assert wait_for(lambda: relay.counters.malformed == 2, WAIT_S)
    ((_, records, senders),) = upstream.got
    assert records == batch(5, 2) and senders.slots == (2,)


@pytest.mark.parametrize("every_s", [0.001, 0.02])
def test_every_record_of_every_process_arrives_once_in_its_order(every_s: float) -> None:
    per_slot, slots = 300, 3
    with cluster(every_s=every_s) as (relay, client, upstream):
        for i in range(per_slot):
            for s in range(slots):
                put(client, s, batch(10_000 * s + i, 1))
        assert wait_for(lambda: relay.counters.results_in == per_slot * slots, WAIT_S)
        relay.close(settle_s=0.05)
        assert wait_for(lambda: sum(len(r) for _, r, _ in list(upstream.got)) >= 900, WAIT_S)
    mine: dict[int, list[Result]] = {s: [] for s in range(slots)}
    for _, records, senders in upstream.got:
        start = 0
        for slot, n in zip(senders.slots, senders.counts, strict=True):
            mine[slot] += records[start : start + n]
            start += n
    for s in range(slots):
        assert mine[s] == [r for i in range(per_slot) for r in batch(10_000 * s + i, 1)]
    assert relay.counters.messages_out == len(upstream.got) <= relay.counters.messages_in


def test_observation_deltas_are_merged_into_one_per_interval() -> None:
    rng = np.random.default_rng(4)
    parts = [rng.normal(size=(n, 3)) for n in (5, 7, 11)]
    got: list[RunningStat] = []
    with cluster(obs_every_s=3600.0) as (relay, client, upstream):
        obs_sub = client.declare_subscriber(
            KEYS.obs_stats, lambda s: got.append(decode_obs_delta(s.payload.to_bytes(), 3))
        )
        probe = relay.session.declare_publisher(KEYS.obs_stats)  # the route to it is known
        assert wait_for(lambda: probe.matching_status.matching, WAIT_S)
        probe.undeclare()
        for slot, x in enumerate(parts):
            stat = RunningStat(3)
            stat.push_batch(x)
            client.put(KEYS.relay_obs(slot), encode_obs_delta(stat))
            if slot == 0:  # the first leaves at once, the others wait for the next interval
                assert wait_for(lambda: len(got) == 1, WAIT_S)
        client.put(KEYS.relay_obs(3), b"\x93\x01\x02\x03")  # not a delta
        assert wait_for(lambda: relay.counters.obs_in == 3, WAIT_S)
        assert wait_for(lambda: relay.counters.malformed == 1, WAIT_S)
        relay.close(settle_s=0.05)
        assert wait_for(lambda: len(got) == 2, WAIT_S)
        obs_sub.undeclare()
    assert got[0].count == 5
    rest = np.concatenate(parts[1:])
    assert got[1].count == len(rest)
    np.testing.assert_allclose(got[1].mean, rest.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(got[1].var, rest.var(axis=0), rtol=1e-9)
    assert (relay.counters.obs_in, relay.counters.obs_out) == (3, 2)
