"""A worker host's relay: what it costs the host and what it saves the learner.

A host router process (the `dfd-worker` parent: a Zenoh router on a unix socket, connected to an
upstream router that stands in for the learner's) runs with the relay (`--relay-ms 1`, the
default) or without (`0`: the router forwards each process's messages). P rollout-like client
processes put one-record result batches on the host router, each at R messages/s (one-env
workers on short episodes send about one per episode). An upstream client subscribed to the
run's results counts the messages and records that arrive and the delay from put to arrival
(each record's reward is its put time on the host's CLOCK_MONOTONIC).

Reported per mode: messages/s and records/s offered and arriving upstream, records per upstream
message, the put-to-arrival delay (p50/p99), and the host router process's CPU (user + system)
per record, which is what the relay costs the host.

    python bench/host_relay.py --procs 8 --rate 500 --seconds 10
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
RUN = "relaybench"
INC = 7


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run_host(a: argparse.Namespace) -> None:
    """The host router (and relay), connected upstream; runs until stdin closes."""
    import zenoh

    from dfd.worker.relay import HostRelay
    from dfd.worker.transport import host_router_config

    config = host_router_config(
        connect=(a.upstream,), config_file=None, endpoint=a.endpoint, multicast=False
    )
    session = zenoh.open(config)
    relay = HostRelay(session, "benchhost-1", a.relay_ms / 1e3) if a.relay_ms > 0 else None
    print("ready", flush=True)
    sys.stdin.read()
    if relay is not None:
        relay.close()
        print(json.dumps(relay.counters.__dict__), flush=True)
    else:
        print("{}", flush=True)
    session.close()


def run_proc(a: argparse.Namespace) -> None:
    """One rollout-like process: one-record batches at `rate` for `seconds`."""
    import zenoh

    from dfd.protocol.keys import Keys
    from dfd.protocol.records import Result, encode_results
    from dfd.protocol.zenoh_config import build_config

    session = zenoh.open(build_config(mode="client", connect=(a.endpoint,)))
    keys = Keys(RUN)
    key = (
        keys.relay_for(INC, a.slot)
        if a.relay_ms > 0
        else keys.results_for(INC, f"benchhost-{a.slot}")
    )
    pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    time.sleep(1.0)  # let the routes settle
    t0 = time.monotonic()
    sent = 0
    while True:
        now = time.monotonic()
        if now - t0 >= a.seconds:
            break
        due = int((now - t0) * a.rate)
        if sent >= due:
            time.sleep(min(0.001, (sent + 1 - due) / a.rate))
            continue
        pub.put(encode_results([Result(time.monotonic(), sent, 1, 0)]))
        sent += 1
    time.sleep(0.5)
    print(json.dumps({"sent": sent}), flush=True)
    pub.undeclare()
    session.close()


def measure(a: argparse.Namespace, relay_ms: float) -> dict:
    import zenoh

    from dfd.protocol.keys import Keys
    from dfd.protocol.records import decode_result_columns
    from dfd.protocol.zenoh_config import build_config

    tmp = Path(tempfile.mkdtemp(prefix="relaybench-"))
    port = 20000 + os.getpid() % 20000
    upstream = f"tcp/127.0.0.1:{port}"
    endpoint = f"unixsock-stream/{tmp / 'r.sock'}"
    top = zenoh.open(build_config(mode="router", listen=(upstream,)))
    arrivals: list[tuple[float, int, float]] = []  # (arrival, records, first put time)
    delays: list[float] = []

    def on_results(sample: zenoh.Sample) -> None:
        t = time.monotonic()
        cols = decode_result_columns(sample.payload.to_bytes())
        arrivals.append((t, len(cols), float(cols.reward_n[0])))
        delays.extend((t - cols.reward_n).tolist())

    sub = top.declare_subscriber(Keys(RUN).results_all, on_results)
    me = [sys.executable, __file__]
    host = subprocess.Popen(
        [*me, "_host", "--upstream", upstream, "--endpoint", endpoint, "--relay-ms", str(relay_ms)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert host.stdout is not None and host.stdin is not None
    assert host.stdout.readline().strip() == "ready"
    time.sleep(1.0)
    procs = [
        subprocess.Popen(
            [
                *me,
                "_proc",
                "--endpoint",
                endpoint,
                "--slot",
                str(i),
                "--rate",
                str(a.rate),
                "--seconds",
                str(a.seconds),
                "--relay-ms",
                str(relay_ms),
            ],
            stdout=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        for i in range(a.procs)
    ]
    time.sleep(1.0 + a.warmup)
    c0, w0 = cpu_seconds(host.pid), time.monotonic()
    n0 = len(arrivals)
    time.sleep(a.seconds - a.warmup - 0.5)
    c1, w1 = cpu_seconds(host.pid), time.monotonic()
    window = arrivals[n0:]
    sent = sum(json.loads(p.communicate()[0])["sent"] for p in procs)
    host.stdin.close()
    counters = json.loads(host.stdout.readline() or "{}")
    host.wait(timeout=30)
    sub.undeclare()
    top.close()
    records = sum(r for _, r, _ in window)
    span = w1 - w0
    d = np.array(delays) * 1e3
    return {
        "relay_ms": relay_ms,
        "procs": a.procs,
        "offered_msgs_s": a.procs * a.rate,
        "upstream_msgs_s": len(window) / span,
        "upstream_records_s": records / span,
        "records_per_msg": records / max(1, len(window)),
        "sent": sent,
        "arrived": sum(r for _, r, _ in arrivals),
        "delay_p50_ms": float(np.percentile(d, 50)) if d.size else None,
        "delay_p99_ms": float(np.percentile(d, 99)) if d.size else None,
        "host_cpu_us_per_record": 1e6 * (c1 - c0) / max(1, records),
        "host_cpu": (c1 - c0) / span,
        "relay": counters,
    }


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] in ("_host", "_proc"):
        p = argparse.ArgumentParser()
        for name, typ in (("upstream", str), ("endpoint", str), ("relay-ms", float),
                          ("slot", int), ("rate", float), ("seconds", float)):  # fmt: skip
            p.add_argument(f"--{name}", type=typ, default=None)
        a = p.parse_args(sys.argv[2:])
        (run_host if sys.argv[1] == "_host" else run_proc)(a)
        return
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--procs", type=int, default=8, help="rollout-like processes on the host")
    p.add_argument("--rate", type=float, default=500.0, help="messages/s each process puts")
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--warmup", type=float, default=2.0)
    p.add_argument("--modes", default="1,0", help="--relay-ms values, comma separated")
    p.add_argument("--json", type=Path)
    a = p.parse_args()
    print(f"load before: {os.getloadavg()[0]:.2f}", flush=True)
    rows = []
    for mode in (float(m) for m in a.modes.split(",")):
        row = measure(a, mode)
        rows.append(row)
        print(json.dumps(row), flush=True)
    print(f"load after: {os.getloadavg()[0]:.2f}")
    print()
    print("| --relay-ms | procs | offered msgs/s | upstream msgs/s | records/msg | records/s "
          "| arrived / sent | delay p50 ms | p99 ms | host CPU µs/record | host CPU |")  # fmt: skip
    print("| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for r in rows:
        print(
            f"| {r['relay_ms']:g} | {r['procs']} | {r['offered_msgs_s']:,.0f} | "
            f"{r['upstream_msgs_s']:,.0f} | {r['records_per_msg']:.1f} | "
            f"{r['upstream_records_s']:,.0f} | {r['arrived']:,} / {r['sent']:,} | "
            f"{r['delay_p50_ms']:.2f} | {r['delay_p99_ms']:.2f} | "
            f"{r['host_cpu_us_per_record']:.1f} | {r['host_cpu']:.2f} |"
        )
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
