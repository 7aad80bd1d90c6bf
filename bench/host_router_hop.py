"""The host router's local hop: unix socket against loopback TCP, for θ-sized messages.

One Zenoh router (the host router's config, `host_router_config`) listening both on a unix socket
and on 127.0.0.1; an upstream session standing for the learner puts θ-sized payloads (18,559 B,
a Hopper-v5 θ message) carrying their send time; two clients of the router, one on each
listener, take them in. One process, one clock: the figures are one-way latencies from the put
to each client's callback, side by side under the same load.

    python bench/host_router_hop.py --messages 2000 --rate 100
"""

from __future__ import annotations

import argparse
import os
import statistics
import struct
import sys
import tempfile
import threading
import time
from pathlib import Path

import zenoh

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from dfd.protocol.zenoh_config import build_config  # noqa: E402
from dfd.worker.transport import host_router_config  # noqa: E402
from tests.conftest import free_tcp_port  # noqa: E402

KEY = "dfd/hop/theta"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--messages", type=int, default=2000)
    ap.add_argument("--rate", type=float, default=100.0, help="puts per second")
    ap.add_argument("--size", type=int, default=18_559)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="dfd-hop-") as tmp:
        unix = f"unixsock-stream/{tmp}/router.sock"
        tcp = f"tcp/127.0.0.1:{free_tcp_port()}"
        up = f"tcp/127.0.0.1:{free_tcp_port()}"
        config = host_router_config(connect=(), config_file=None, endpoint=unix)
        config.insert_json5("listen/endpoints", f'["{unix}", "{tcp}", "{up}"]')
        router = zenoh.open(config)
        sessions = [router]
        try:
            lat: dict[str, list[float]] = {"unix socket": [], "loopback TCP": []}
            lock = threading.Lock()

            def on(name: str):
                def cb(sample: zenoh.Sample) -> None:
                    t = time.perf_counter_ns()
                    (sent,) = struct.unpack_from("<q", sample.payload.to_bytes())
                    with lock:
                        lat[name].append((t - sent) / 1e3)

                return cb

            for name, ep in (("unix socket", unix), ("loopback TCP", tcp)):
                s = zenoh.open(build_config(mode="client", connect=(ep,)))
                sessions.append(s)
                s.declare_subscriber(KEY, on(name))
            pub_s = zenoh.open(build_config(mode="client", connect=(up,)))
            sessions.append(pub_s)
            pub = pub_s.declare_publisher(KEY, congestion_control=zenoh.CongestionControl.BLOCK)
            time.sleep(1.0)
            body = os.urandom(args.size - 8)
            for _ in range(args.messages):
                pub.put(struct.pack("<q", time.perf_counter_ns()) + body)
                time.sleep(1.0 / args.rate)
            time.sleep(1.0)
        finally:
            for s in reversed(sessions):
                s.close()
    print(f"{args.messages} puts of {args.size} B at {args.rate:g}/s; load {os.getloadavg()}")
    print("| client's link | received | p50 µs | p90 µs | p99 µs |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for name, xs in lat.items():
        q = statistics.quantiles(xs, n=100)
        print(f"| {name} | {len(xs)} | {q[49]:.0f} | {q[89]:.0f} | {q[98]:.0f} |")


if __name__ == "__main__":
    main()
