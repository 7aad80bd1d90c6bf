"""A worker host behind a thin link trains beside a worker host on the LAN.

Three test hosts (network namespaces on one bridge, tests/netns.py): the learner, a LAN worker
host (`dfd-worker --workers 1`) and a thin worker host (`dfd-worker --workers 2`, so its processes
share the host router's one link) whose link is shaped both ways by tc: tbf at 1 Mbit/s and a
50 ms one-way delay (netem below the tbf; on a kernel without sch_netem, a relay on the thin host
that holds each direction 50 ms, `tests.netns.DELAY_PROXY`, and the figures say which). Both
worker hosts run with a /dev/shm of their own, so θ really crosses their links (namespaces share
the machine's /dev/shm otherwise, and Zenoh's shared-memory transport goes around the veth), and
with their own host names, so the learner's per-worker figures tell the hosts apart.

Hopper-v5 with the paper's policy (d = 5,318, a θ message ~18.5 KB, ~150 ms at 1 Mbit/s).
Figures: the thin host's busy fraction (its processes' last status reports), the mean staleness
of each host's results on arrival (summary.json's mean_staleness_by_worker), each host's share of
the results, and the bytes received on the thin host's eth0 per update (interface counters) ÷ a
raw float32 θ. The test prints them and checks them loosely; bench/thin_link.py runs the same
scenario for longer and prints the same figures.
"""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from tests.integration.helpers import SMALL_NOISE, cli, read_metrics, read_summary, wait_for
from tests.netns import (
    DELAY_PROXY,
    Host,
    NetnsLab,
    netns_unavailable_reason,
    own_shm,
    tc_unavailable_reason,
)

pytestmark = [pytest.mark.netns, pytest.mark.slow]

ENV = "Hopper-v5"
RUN_ID = "thin"
PORT = 7447  # inside the lab's own namespaces
PROXY_PORT = 7448
RATE = "1mbit"
DELAY_MS = 50.0
KEYFRAME_EVERY = 500
"""θ as sign deltas between keyframes, what a thin link is run with (every θ in full, the default,
is ~18.5 KB per update: at 1 Mbit/s the link then queues θ behind θ, and the end-of-run message
behind them)."""


@pytest.fixture
def lab() -> Iterator[NetnsLab]:
    reason = netns_unavailable_reason() or tc_unavailable_reason("tbf")
    if reason is None and shutil.which("unshare") is None:
        reason = "unshare (util-linux) is not installed"
    if reason is not None:
        pytest.skip(f"cannot build a thin-link test host: {reason}")
    with NetnsLab() as lab:
        yield lab


def _rows(run_dir: Path) -> list[dict]:
    if not (run_dir / "metrics.jsonl").exists():
        return []
    return [m for m in read_metrics(run_dir) if "workers" in m]


def _by_host(values: dict[str, float], host: str) -> dict[str, float]:
    return {w: v for w, v in values.items() if w.startswith(host + "-")}


def run_thin_link(
    lab: NetnsLab,
    tmp_path: Path,
    window_s: float = 15.0,
    host_link: str = "router",
    shaped: bool = True,
    theta_delta: str = "sign",
) -> dict:
    """The scenario; returns its figures (checked by the test, printed by bench/thin_link.py).

    `host_link` is the thin host's --host-link (direct: each of its processes has its own link);
    `shaped` False leaves its link as fast as the LAN's (the control for the figures);
    `theta_delta` the learner's --theta-delta between keyframes (sign or replay).
    """
    server, lan, thin = lab.add_host("learner"), lab.add_host("lan"), lab.add_host("thin")
    netem = tc_unavailable_reason("netem") is None
    if shaped:
        thin.shape(RATE, delay_ms=DELAY_MS if netem else 0.0)
    endpoint = f"tcp/{server.ip}:{PORT}"
    run_dir = tmp_path / "run"

    def start(host: Host, argv: list[str], name: str) -> subprocess.Popen:
        with (tmp_path / f"{name}.log").open("w") as log:
            return host.popen(argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)

    def worker(host: Host, connect: str, procs: int) -> subprocess.Popen:
        argv = cli("dfd-worker", "--connect", connect, "--run-id", RUN_ID, "--workers", str(procs),
                   "--host-link", host_link)  # fmt: skip
        return start(host, own_shm(argv, hostname=host.name), f"worker-{host.name}")

    learner = start(
        server,
        cli("dfd-learner", "serve", "--env", ENV, "--run-id", RUN_ID, "--run-dir", str(run_dir),
            "--listen", endpoint, "--noise-size", str(SMALL_NOISE), "--total-timesteps", "1e12",
            "--progress", "log", "--keyframe-every", str(KEYFRAME_EVERY),
            "--theta-delta", theta_delta),
        "learner",
    )  # fmt: skip
    thin_connect = endpoint
    if shaped and not netem:
        relay = [sys.executable, "-c", DELAY_PROXY, str(PROXY_PORT), server.ip, str(PORT)]
        proxy = start(thin, [*relay, str(DELAY_MS / 1000)], "proxy")
        assert wait_for(lambda: "ready" in (tmp_path / "proxy.log").read_text(), 30)
        assert proxy.poll() is None
        thin_connect = f"tcp/127.0.0.1:{PROXY_PORT}"
    workers = {"lan": worker(lan, endpoint, 1), "thin": worker(thin, thin_connect, 2)}
    assert wait_for(lambda: any(m["workers"] == 3 for m in _rows(run_dir)[-3:]), timeout=120), {
        n: (tmp_path / f"worker-{n}.log").read_text()[-2000:] for n in workers
    }
    time.sleep(2.0)  # the first θ fetches over the thin link
    rows0, (rx0, _), t0 = _rows(run_dir), thin.link_bytes(), time.monotonic()
    tcp0 = thin.tcp_bytes(PORT)  # the thin host's connections (or its relay's) to the learner
    time.sleep(window_s)
    rows1, (rx1, _), t1 = _rows(run_dir), thin.link_bytes(), time.monotonic()
    tcp1 = thin.tcp_bytes(PORT)
    learner.send_signal(signal.SIGINT)
    code = learner.wait(timeout=60)
    worker_codes = {name: p.wait(timeout=120) for name, p in workers.items()}
    summary = read_summary(run_dir)
    with np.load(run_dir / "checkpoint.npz") as ckpt:
        raw_theta = 4 * ckpt["theta"].size  # bytes of float32 θ
    updates = rows1[-1]["update"] - rows0[-1]["update"]
    used, stale = summary["results_by_worker"], summary["mean_staleness_by_worker"]
    status = summary["worker_status"]
    out: dict = {
        "code": code,
        "worker_codes": worker_codes,
        "delay": ("netem" if netem else "relay") if shaped else "none (unshaped)",
        "host_link": host_link,
        "updates": updates,
        "updates_per_s": updates / (t1 - t0),
        "thin_rx_per_update": (rx1 - rx0) / max(1, updates),
        "thin_payload_per_update": (tcp1[0] - tcp0[0]) / max(1, updates),
        "theta_delta": theta_delta,
        "raw_theta": raw_theta,
        "summary": summary,
    }
    for host in ("lan", "thin"):
        n = _by_host(used, host)
        total = sum(n.values())
        out[f"{host}_results"] = total
        out[f"{host}_workers"] = len(n)
        out[f"{host}_staleness"] = (
            sum(stale[w] * k for w, k in n.items()) / total if total else float("nan")
        )
        busy = [s["busy"] for w, s in status.items() if w.startswith(host + "-")]
        out[f"{host}_busy"] = sum(busy) / len(busy) if busy else float("nan")
    return out


def report(out: dict) -> str:
    return (
        f"thin link ({RATE}, {DELAY_MS:g} ms by {out['delay']}): {out['updates']} updates "
        f"({out['updates_per_s']:.1f}/s); thin host busy {out['thin_busy']:.3f}, "
        f"mean staleness {out['thin_staleness']:.2f}, {out['thin_results']} results; "
        f"LAN host busy {out['lan_busy']:.3f}, mean staleness {out['lan_staleness']:.2f}, "
        f"{out['lan_results']} results; θ on the thin link {out['thin_rx_per_update']:,.0f} B "
        f"per update = {out['thin_rx_per_update'] / out['raw_theta']:.2f} × raw θ "
        f"({out['thin_payload_per_update']:,.0f} B of TCP payload from the learner, "
        f"{out['thin_payload_per_update'] / out['raw_theta']:.3f} ×; {out['theta_delta']} deltas)"
    )


def check_thin_link(out: dict) -> None:
    """Loose claims: the thin host works and is used, its link carries about one θ per update."""
    assert out["code"] == 0 and out["summary"]["stop_reason"] == "SIGINT", out["summary"]
    assert out["worker_codes"] == {"lan": 0, "thin": 0}, out["worker_codes"]
    assert out["updates"] > 0
    assert out["lan_workers"] == 1 and out["thin_workers"] == 2, out["summary"]
    assert out["lan_results"] > 0 and out["thin_results"] > 0
    assert out["thin_busy"] >= 0.5, out["summary"]["worker_status"]
    # the router's one link: at most about a θ per update, never one per process
    assert out["thin_rx_per_update"] <= 1.5 * out["raw_theta"], report(out)


def test_a_thin_link_worker_host_trains_beside_a_lan_worker(lab, tmp_path):
    out = run_thin_link(lab, tmp_path)
    print("\n" + report(out))
    check_thin_link(out)
