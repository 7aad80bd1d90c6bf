"""θ bytes per update on a worker host's link, for `dfd-worker --workers P`, router or direct.

Two test hosts (network namespaces on one bridge, tests/netns.py): the learner on one, a
`dfd-worker --workers P` on the other, over TCP. The worker host runs with a /dev/shm of its own
(`own_shm`): namespaces otherwise share the machine's, and Zenoh's shared-memory transport would
carry each θ past the veth (the link then shows a small descriptor per update). Once every
process of the worker host is counted by the learner, the bytes received on the worker host's
eth0 (interface counters: everything the learner sends it, with TCP/IP headers) are read over a
window of updates, and divided by the updates the learner made meanwhile and by a raw float32 θ
(4·d bytes). Beside them, the TCP payload the worker host's connections to the learner received
(the kernel's socket counters, `ss -ti`: Zenoh's bytes without TCP/IP headers and bare ACKs,
i.e. θ messages, query replies, declarations and keep-alives), and the bytes sent (results,
statistics, status).

    sudo python bench/host_link_bytes.py                      # P = 1, 2, 8; router and direct
    sudo python bench/host_link_bytes.py --workers 2 --window-s 30 --env Hopper-v5
    sudo python bench/host_link_bytes.py --host-links router --window-s 60 \
        --learner-args "--keyframe-every 500 --theta-delta replay"   # θ as exact replays

`--learner-args` is passed to `dfd-learner serve` as is (θ deltas, the batch size, ...). The
window starts `--warmup-s` after the learner counts every process, so the first keyframe or
replay state each process fetches falls before it; with deltas, the window's bytes per update
are then the steady state's plus whatever a process fetched again (a gap, a restart).

The learner runs the env's defaults (the paper's policy and N = 40) with a small noise table
(`--noise-size`, it does not change θ's size). Needs root (namespaces, mounts).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))  # the namespace lab lives in tests/

from tests.netns import NetnsLab, netns_unavailable_reason, own_shm  # noqa: E402

PORT = 7447  # inside the lab's own namespaces


def _cli(module: str, *args: str) -> list[str]:
    return [sys.executable, "-m", module, *args]


def _rows(run_dir: Path) -> list[dict]:
    path = run_dir / "metrics.jsonl"
    if not path.exists():
        return []
    text = path.read_text()
    text = text[: text.rfind("\n") + 1]
    return [m for m in map(json.loads, filter(str.strip, text.splitlines())) if "workers" in m]


def _wait(pred, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise RuntimeError(f"timed out waiting for {what}")
        time.sleep(0.2)


def param_count(env: str) -> int:
    import gymnasium as gym

    from dfd.learner.options import LearnerOptions
    from dfd.protocol.policy import PolicySpec

    o = LearnerOptions(env=env)
    e = gym.make(env)
    try:
        spaces = (e.observation_space, e.action_space)
        spec = PolicySpec.from_spaces(o.resolved_policy, *spaces, tuple(o.hidden))
    finally:
        e.close()
    return spec.num_params


def measure(
    procs: int,
    host_link: str,
    *,
    env: str,
    noise_size: int,
    window_s: float,
    work: Path,
    learner_args: list[str] = (),
    warmup_s: float = 3.0,
) -> dict:
    """One learner host, one worker host with --workers `procs`; the link's bytes per update."""
    run_dir = work / f"run-{procs}-{host_link}"
    with NetnsLab() as lab:
        server, host = lab.add_host("learner"), lab.add_host("whost")
        endpoint = f"tcp/{server.ip}:{PORT}"
        with (work / "learner.log").open("a") as log:
            server.popen(
                _cli("dfd.learner", "serve", "--env", env, "--run-id", "bytes",
                     "--run-dir", str(run_dir), "--listen", endpoint,
                     "--noise-size", str(noise_size), "--total-timesteps", "1e12",
                     "--progress", "log", *learner_args),
                stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            )  # fmt: skip
        with (work / f"worker-{procs}-{host_link}.log").open("w") as log:
            worker = host.popen(
                own_shm(
                    _cli("dfd.worker", "--connect", endpoint, "--run-id", "bytes",
                         "--workers", str(procs), "--host-link", host_link),
                    hostname="whost",
                ),
                stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            )  # fmt: skip
        _wait(
            lambda: (
                worker.poll() is None and any(m["workers"] == procs for m in _rows(run_dir)[-3:])
            ),
            timeout=300,
            what=f"the learner to count {procs} workers",
        )
        time.sleep(warmup_s)  # past the first θ fetches and the noise table build
        rows0, (rx0, tx0), t0 = _rows(run_dir), host.link_bytes(), time.monotonic()
        tcp0 = host.tcp_bytes(PORT)
        time.sleep(window_s)
        rows1, (rx1, tx1), t1 = _rows(run_dir), host.link_bytes(), time.monotonic()
        tcp1 = host.tcp_bytes(PORT)
        if worker.poll() is not None:
            raise RuntimeError(f"the worker host's dfd-worker exited {worker.returncode}")
        os.killpg(worker.pid, signal.SIGINT)  # its processes log what following θ took
        try:
            worker.wait(timeout=60)
        except subprocess.TimeoutExpired:
            pass  # the lab's close kills it
    followed = _followed(work / f"worker-{procs}-{host_link}.log")
    updates = rows1[-1]["update"] - rows0[-1]["update"]
    return {
        "procs": procs,
        "host_link": host_link if procs > 1 else "(one process)",
        "updates": updates,
        "updates_per_s": updates / (t1 - t0),
        "rx_per_update": (rx1 - rx0) / max(1, updates),
        "tx_per_update": (tx1 - tx0) / max(1, updates),
        "payload_per_update": (tcp1[0] - tcp0[0]) / max(1, updates),
        "segments_per_update": (tcp1[1] - tcp0[1]) / max(1, updates),
        "data_segments_per_update": (tcp1[2] - tcp0[2]) / max(1, updates),
        "workers": rows1[-1]["workers"],
        "followed": followed,
    }


def _followed(log: Path) -> dict[str, int]:
    """The worker processes' "followed θ" exit lines, summed (the whole run, not the window)."""
    total: dict[str, int] = {}
    for line in log.read_text(errors="replace").splitlines():
        if "followed θ:" not in line:
            continue
        for part in line.split("followed θ:", 1)[1].split(","):
            n, _, name = part.strip().partition(" ")
            if n.isdigit():
                total[name] = total.get(name, 0) + int(n)
    return total


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--workers", default="1,2,8", help="comma-separated P values")
    ap.add_argument("--host-links", default="direct,router", help="comma-separated modes")
    ap.add_argument("--env", default="Hopper-v5")
    ap.add_argument("--noise-size", type=int, default=2**22)
    ap.add_argument("--window-s", type=float, default=20.0)
    ap.add_argument("--warmup-s", type=float, default=3.0)
    ap.add_argument("--learner-args", default="", help="extra `dfd-learner serve` options")
    args = ap.parse_args()
    learner_args = shlex.split(args.learner_args)
    reason = netns_unavailable_reason()
    if reason is not None:
        sys.exit(f"cannot build network-namespace test hosts: {reason}")
    d = param_count(args.env)
    raw = 4 * d
    print(f"{args.env}: d = {d}, raw float32 θ = {raw} B; load average {os.getloadavg()}")
    print(f"learner options: {' '.join(learner_args) or '(defaults)'}")
    print(
        f"window {args.window_s:g} s per row after {args.warmup_s:g} s; rx = bytes into the "
        "worker host's eth0, payload = TCP payload its connections to the learner received, "
        "tx = out of eth0"
    )
    print()
    print(
        "| P | host link | updates | updates/s | rx B/update | ÷ raw θ | payload B/update "
        "| ÷ raw θ | segments in / update (with data) | tx B/update |"
    )
    print("| ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    with tempfile.TemporaryDirectory(prefix="dfd-bytes-") as tmp:
        for p in (int(x) for x in args.workers.split(",")):
            links = ["direct"] if p == 1 else args.host_links.split(",")
            for link in links:
                r = measure(
                    p, link, env=args.env, noise_size=args.noise_size, window_s=args.window_s,
                    work=Path(tmp), learner_args=learner_args, warmup_s=args.warmup_s,
                )  # fmt: skip
                print(
                    f"| {p} | {r['host_link']} | {r['updates']} | {r['updates_per_s']:.1f} "
                    f"| {r['rx_per_update']:,.0f} | {r['rx_per_update'] / raw:.3f} "
                    f"| {r['payload_per_update']:,.0f} | {r['payload_per_update'] / raw:.3f} "
                    f"| {r['segments_per_update']:.1f} ({r['data_segments_per_update']:.1f}) "
                    f"| {r['tx_per_update']:,.0f} |",
                    flush=True,
                )
                f = r["followed"]
                if f:
                    print(
                        f"<!-- P = {p}, whole run, all processes: "
                        + ", ".join(f"{n} {k}" for k, n in f.items())
                        + " -->",
                        flush=True,
                    )
    print(f"\nload average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
