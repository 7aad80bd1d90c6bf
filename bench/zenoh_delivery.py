"""What it costs a busy Python loop to receive messages from Zenoh: callbacks against a channel.

    python bench/zenoh_delivery.py                       # rates 0, 2000, 6000 messages/s
    python bench/zenoh_delivery.py --rates 6000 --seconds 8 --handlers callback,fifo

The learner's loop is CPU-bound Python and numpy; its results arrive as Zenoh samples. Two ways to
get them to the loop, measured side by side in one run:

* ``callback``: the learner's way (learner/transport.py): Zenoh calls a Python function per
  sample on its own thread, which copies the payload into a locked deque; the loop drains it.
  Every sample needs the GIL on Zenoh's thread, taken from the loop.
* ``fifo``: a ``zenoh.handlers.FifoChannel``; Zenoh queues samples without Python, and the loop
  pulls them with ``try_recv`` between pieces of work.

A receiver process (pinned to CPU 0 with taskset when there are ≥ 2 CPUs) runs a fixed piece of
work in a loop, the size of a learner update at N = 40 and d = 5,318 (a float32 gather-and-dot
of 40 noise rows, an Adam step on d values), draining what arrived between pieces. A sender
process (CPU 1) publishes 340-byte messages (16 records' worth) at a set rate over TCP on
127.0.0.1, with its send time in the payload. Reported per (handler, rate): pieces of work per
second (against the same receiver with nothing sent), the receiver's CPU per message received
above the idle run, messages received, and the latency from send to the loop's hands (p50/p99).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import struct
import subprocess
import sys
import time

KEY = "bench/delivery/results"
PAYLOAD = 340


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def zconfig(listen: str | None, connect: str | None):
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps([listen]))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps([connect]))
    return conf


def receiver(args) -> None:
    import collections
    import threading

    import numpy as np
    import zenoh

    session = zenoh.open(zconfig(f"tcp/127.0.0.1:{args.port}", None))
    q: collections.deque = collections.deque()
    lock = threading.Lock()
    if args.handler == "callback":

        def on_sample(sample) -> None:
            data = sample.payload.to_bytes()
            with lock:
                q.append(data)

        sub = session.declare_subscriber(KEY, on_sample)

        def drain() -> list[bytes]:
            with lock:
                out = list(q)
                q.clear()
            return out
    else:
        sub = session.declare_subscriber(KEY, zenoh.handlers.FifoChannel(args.capacity))

        def drain() -> list[bytes]:
            out = []
            while (s := sub.try_recv()) is not None:
                out.append(s.payload.to_bytes())
            return out

    rng = np.random.default_rng(0)
    d, n = 5318, 40
    table = rng.standard_normal(2**22, dtype=np.float32)
    theta = np.zeros(d, np.float32)
    m = np.zeros(d, np.float64)
    v = np.zeros(d, np.float64)
    print("ready", flush=True)
    sys.stdin.readline()  # the sender is about to start
    t_end = time.monotonic() + args.seconds
    pieces = received = 0
    lat: list[float] = []
    c0 = time.process_time()
    w0 = time.monotonic()
    while (now := time.monotonic()) < t_end:
        for data in drain():
            received += 1
            lat.append(now - struct.unpack_from("<d", data)[0])
        offs = rng.integers(0, table.size - d, n)
        eps = np.stack([table[o : o + d] for o in offs])
        w = rng.standard_normal(n).astype(np.float32)
        g = (w @ eps).astype(np.float64) / n
        m = 0.9 * m + 0.1 * g
        v = 0.999 * v + 0.001 * g * g
        theta += (0.01 * m / (np.sqrt(v) + 1e-8)).astype(np.float32)
        pieces += 1
    cpu = time.process_time() - c0
    wall = time.monotonic() - w0
    received += len(drain())
    lat_ms = np.array(lat) * 1e3
    print(
        json.dumps(
            {
                "pieces_s": pieces / wall,
                "cpu_s": cpu / wall,
                "received": received,
                "p50_ms": float(np.percentile(lat_ms, 50)) if lat else None,
                "p99_ms": float(np.percentile(lat_ms, 99)) if lat else None,
            }
        ),
        flush=True,
    )
    sub.undeclare()
    session.close()


def sender(args) -> None:
    import zenoh

    session = zenoh.open(zconfig(None, f"tcp/127.0.0.1:{args.port}"))
    pub = session.declare_publisher(KEY, congestion_control=zenoh.CongestionControl.BLOCK)
    time.sleep(1.0)  # routes settle
    print("ready", flush=True)
    sys.stdin.readline()
    body = bytes(PAYLOAD - 8)
    sent = 0
    t0 = time.monotonic()
    t_end = t0 + args.seconds
    while (now := time.monotonic()) < t_end:
        due = int((now - t0) * args.rate)
        while sent < due:
            pub.put(struct.pack("<d", time.monotonic()) + body)
            sent += 1
        time.sleep(0.0005)
    print(json.dumps({"sent": sent}), flush=True)
    time.sleep(0.5)
    session.close()


def pinned(cpu: int) -> list[str]:
    if shutil.which("taskset") and (os.cpu_count() or 1) >= 2:
        return ["taskset", "-c", str(cpu)]
    return []


def one(handler: str, rate: int, seconds: float, capacity: int) -> dict:
    port = free_port()
    common = [f"--port={port}", f"--seconds={seconds}", f"--rate={rate}"]
    me = [sys.executable, __file__]
    rx = subprocess.Popen(
        pinned(0)
        + me
        + ["--role=receiver", f"--handler={handler}", f"--capacity={capacity}"]
        + common,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert rx.stdout.readline().strip() == "ready"
    tx = None
    if rate > 0:
        tx = subprocess.Popen(
            pinned(1) + me + ["--role=sender"] + common,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert tx.stdout.readline().strip() == "ready"
    rx.stdin.write("go\n")
    rx.stdin.flush()
    if tx:
        tx.stdin.write("go\n")
        tx.stdin.flush()
    out = json.loads(rx.stdout.readline())
    out["sent"] = json.loads(tx.stdout.readline())["sent"] if tx else 0
    rx.wait(30)
    if tx:
        tx.wait(30)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--role", default="driver", choices=["driver", "receiver", "sender"])
    ap.add_argument("--handlers", default="callback,fifo")
    ap.add_argument("--handler", default="callback")
    ap.add_argument("--rates", default="2000,6000")
    ap.add_argument("--rate", type=int, default=0)
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--capacity", type=int, default=200_000)
    ap.add_argument("--port", type=int, default=0)
    args = ap.parse_args()
    if args.role == "receiver":
        receiver(args)
        return 0
    if args.role == "sender":
        sender(args)
        return 0
    handlers = args.handlers.split(",")
    rates = [int(r) for r in args.rates.split(",")]
    print(f"load before: {os.getloadavg()[0]:.2f}; {args.seconds:g} s per point")
    idle = {h: one(h, 0, args.seconds, args.capacity) for h in handlers}
    print(
        "| handler | sent msgs/s | received msgs/s | work pieces/s | vs idle | rx CPU µs/msg",
        end="",
    )
    print(" | p50 ms | p99 ms |")
    print("|" + "---|" * 8)
    for h in handlers:
        r0 = idle[h]
        print(f"| {h} | 0 | 0 | {r0['pieces_s']:.0f} | 1.00 | — | — | — |")
    for rate in rates:
        for h in handlers:
            r = one(h, rate, args.seconds, args.capacity)
            r0 = idle[h]
            # CPU the process spent beyond the idle run's, per message, at its own work rate
            extra = (r["cpu_s"] - r0["cpu_s"]) + (1 - r["pieces_s"] / r0["pieces_s"]) * r0["cpu_s"]
            per_msg = (
                extra / (r["received"] / args.seconds) * 1e6 if r["received"] else float("nan")
            )
            p50 = f"{r['p50_ms']:.2f}" if r["p50_ms"] is not None else "—"
            p99 = f"{r['p99_ms']:.2f}" if r["p99_ms"] is not None else "—"
            print(
                f"| {h} | {r['sent'] / args.seconds:,.0f} | {r['received'] / args.seconds:,.0f} | "
                f"{r['pieces_s']:.0f} | {r['pieces_s'] / r0['pieces_s']:.2f} | {per_msg:.1f} | "
                f"{p50} | {p99} |"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
