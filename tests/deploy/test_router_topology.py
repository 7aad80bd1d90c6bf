"""The router topology of docker-compose.yml and deploy/k8s, at the transport level.

A Python Zenoh session in router mode, opened from the shipped deploy/zenoh/router.json5 (only
its listen endpoint moved to a free loopback port), and two client sessions that connect to it
and not to each other, as the learner and the workers do: a BLOCK put stream, a θ-sized message
and a query pass from one client to the other through the router, and stop when it closes.
"""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager

import zenoh

from .support import REPO

ROUTER_CONFIG = REPO / "deploy/zenoh/router.json5"
WAIT_S = 120.0
"""Bound on each wait for a route or a message: only a hang reaches it, however busy the machine."""


def _until(pred: Callable[[], bool], timeout: float = WAIT_S) -> bool:
    """Poll `pred` every 10 ms until it holds or `timeout` seconds have passed."""
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def _recv(sub: zenoh.Subscriber) -> zenoh.Sample:
    """The next sample of a channel subscriber, within WAIT_S."""
    got: list[zenoh.Sample] = []

    def arrived() -> bool:
        sample = sub.try_recv()
        if sample is not None:
            got.append(sample)
        return bool(got)

    assert _until(arrived), "no sample arrived"
    return got[0]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def client_config(endpoint: str) -> zenoh.Config:
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    return config


@contextmanager
def router_and_clients() -> Iterator[tuple[zenoh.Session, zenoh.Session, zenoh.Session]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = zenoh.Config.from_file(str(ROUTER_CONFIG))
    config.insert_json5("listen/endpoints", json.dumps([endpoint]))
    with ExitStack() as stack:
        router = zenoh.open(config)
        stack.callback(router.close)
        a = zenoh.open(client_config(endpoint))
        stack.callback(a.close)
        b = zenoh.open(client_config(endpoint))
        stack.callback(b.close)
        yield router, a, b


def test_shipped_router_config_is_a_router_without_multicast() -> None:
    config = zenoh.Config.from_file(str(ROUTER_CONFIG))
    assert json.loads(config.get_json("mode")) == "router"
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    (listen,) = json.loads(config.get_json("listen/endpoints"))
    assert listen.startswith("tcp/0.0.0.0:")  # reachable from other containers and pods


def test_clients_talk_only_through_the_router() -> None:
    with router_and_clients() as (router, a, b):
        rid = str(router.info.zid())
        for client in (a, b):
            assert [str(z) for z in client.info.routers_zid()] == [rid]
            assert list(client.info.peers_zid()) == []


def test_block_puts_pass_the_router_complete_and_in_order() -> None:
    n = 2000
    with router_and_clients() as (_, learner, worker):
        got: list[int] = []
        done = threading.Event()

        def on_sample(sample: zenoh.Sample) -> None:
            got.append(int.from_bytes(sample.payload.to_bytes()[:4], "little"))
            if len(got) == n:
                done.set()

        sub = learner.declare_subscriber("dfd/topology/results/1", on_sample)
        big = worker.declare_subscriber("dfd/topology/theta", zenoh.handlers.FifoChannel(4))
        try:
            pub = worker.declare_publisher(
                "dfd/topology/results/1", congestion_control=zenoh.CongestionControl.BLOCK
            )
            # Declarations travel through the router too; wait until the route exists.
            assert _until(lambda: pub.matching_status.matching)
            for i in range(n):
                pub.put(i.to_bytes(4, "little") + bytes(28))
            assert done.wait(WAIT_S), f"{len(got)} of {n} puts arrived"
            assert got == list(range(n))

            # A θ message for d = 10^6 float32 parameters is about 4 MB: fragmented on the way.
            theta = bytes(range(256)) * (4 * 2**20 // 256)
            learner.put(
                "dfd/topology/theta", theta, congestion_control=zenoh.CongestionControl.BLOCK
            )
            assert _recv(big).payload.to_bytes() == theta
        finally:
            sub.undeclare()
            big.undeclare()


def test_queries_pass_the_router() -> None:
    with router_and_clients() as (_, learner, worker):

        def answer(query: zenoh.Query) -> None:
            query.reply(query.key_expr, b"config for " + str(query.key_expr).encode())

        queryable = learner.declare_queryable("dfd/topology/config", answer)
        try:
            replies = []

            def answered() -> bool:
                replies[:] = [r.ok for r in worker.get("dfd/topology/config", timeout=2.0)]
                return bool(replies)

            assert _until(answered), "the query was never answered"
            assert [r.payload.to_bytes() for r in replies] == [b"config for dfd/topology/config"]
        finally:
            queryable.undeclare()


def test_nothing_passes_once_the_router_is_gone() -> None:
    with router_and_clients() as (router, learner, worker):
        sub = learner.declare_subscriber("dfd/topology/theta", zenoh.handlers.FifoChannel(16))
        try:
            pub = worker.declare_publisher("dfd/topology/theta")
            assert _until(lambda: pub.matching_status.matching)
            pub.put(b"before")
            assert _recv(sub).payload.to_bytes() == b"before"
            router.close()
            _until(lambda: not pub.matching_status.matching)
            # Clients have no link to each other, so without the router there is no route.
            assert not pub.matching_status.matching
            pub.put(b"after")
            assert sub.try_recv() is None
        finally:
            sub.undeclare()
