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
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager

import zenoh

from .support import REPO

ROUTER_CONFIG = REPO / "deploy/zenoh/router.json5"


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
            for _ in range(200):
                if pub.matching_status.matching:
                    break
                threading.Event().wait(0.01)
            assert pub.matching_status.matching
            for i in range(n):
                pub.put(i.to_bytes(4, "little") + bytes(28))
            assert done.wait(30), f"{len(got)} of {n} puts arrived"
            assert got == list(range(n))

            # A θ message for d = 10^6 float32 parameters is about 4 MB: fragmented on the way.
            theta = bytes(range(256)) * (4 * 2**20 // 256)
            learner.put(
                "dfd/topology/theta", theta, congestion_control=zenoh.CongestionControl.BLOCK
            )
            assert big.recv().payload.to_bytes() == theta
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
            for _ in range(200):
                replies = [r.ok for r in worker.get("dfd/topology/config", timeout=2.0)]
                if replies:
                    break
                threading.Event().wait(0.01)
            assert [r.payload.to_bytes() for r in replies] == [b"config for dfd/topology/config"]
        finally:
            queryable.undeclare()


def test_nothing_passes_once_the_router_is_gone() -> None:
    with router_and_clients() as (router, learner, worker):
        sub = learner.declare_subscriber("dfd/topology/theta", zenoh.handlers.FifoChannel(16))
        try:
            pub = worker.declare_publisher("dfd/topology/theta")
            for _ in range(200):
                if pub.matching_status.matching:
                    break
                threading.Event().wait(0.01)
            pub.put(b"before")
            assert sub.recv().payload.to_bytes() == b"before"
            router.close()
            for _ in range(200):
                if not pub.matching_status.matching:
                    break
                threading.Event().wait(0.01)
            # Clients have no link to each other, so without the router there is no route.
            assert not pub.matching_status.matching
            pub.put(b"after")
            assert sub.try_recv() is None
        finally:
            sub.undeclare()
