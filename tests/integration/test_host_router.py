"""`dfd-worker --workers N`: one Zenoh link upstream per host, through the router in its parent.

Real learner, real `dfd-worker` processes, real TCP on 127.0.0.1. The count of the host's links is
read from the kernel: established TCP connections whose remote port is the learner's
(/proc/net/tcp). With --host-link router the N rollout processes are clients of the parent's
router over a unix socket, so there is one; with --host-link direct there are N. Either way the
learner sees N workers (their liveliness tokens), N status reports and results from each.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import time
from pathlib import Path

import pytest

from dfd.worker.service import STATUS_EVERY_S
from tests.conftest import generate_certs
from tests.integration.helpers import (
    SMALL_NOISE,
    LearnerThread,
    cli,
    free_port,
    learner_options,
    read_metrics,
    read_summary,
    terminate,
    wait_for,
)

pytestmark = pytest.mark.slow

DEPLOY = Path(__file__).resolve().parents[2] / "deploy" / "zenoh"


def links_to(port: int) -> int:
    """Established TCP connections on this network namespace whose remote port is `port`."""
    n = 0
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            if fields[3] == "01" and int(fields[2].rsplit(":", 1)[1], 16) == port:
                n += 1
    return n


def worker(tmp_path: Path, connect: str, *extra: str, name: str = "worker") -> subprocess.Popen:
    return subprocess.Popen(
        cli("dfd-worker", "--connect", connect, "--run-id", "test", "--envs-per-worker", "2",
            "--wait-s", "60", *extra),
        stdout=(tmp_path / f"{name}.log").open("w"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )  # fmt: skip


def log_text(tmp_path: Path) -> str:
    return (tmp_path / "worker.log").read_text()


def children(pid: int) -> list[int]:
    text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    return [int(p) for p in text.split()]


def gone(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return True
    return state in ("Z", "X")


def run_on(run_dir: Path, updates: int = 5) -> None:
    """Wait for `updates` more updates and three status periods (every process reports)."""
    until = time.monotonic() + 3 * STATUS_EVERY_S
    n = len(rows(run_dir))
    assert wait_for(lambda: len(rows(run_dir)) >= n + updates, timeout=60)
    assert wait_for(lambda: time.monotonic() >= until, timeout=60)


def rows(run_dir: Path) -> list[dict]:
    if not (run_dir / "metrics.jsonl").exists():
        return []
    return [m for m in read_metrics(run_dir) if "workers" in m]


@pytest.mark.parametrize(
    ("host_link", "relay_ms", "links"), [("router", "1", 1), ("router", "0", 1), ("direct", "1", 3)]
)
def test_procs_of_a_host_share_one_link_through_its_router(tmp_path, host_link, relay_ms, links):
    """... and with --relay-ms > 0 (the default) their results go through the router's relay:
    the learner still counts each process's results under the id it reports its status with."""
    port = free_port()
    opts = learner_options(tmp_path, port, total_timesteps=10**9, policy="linear")
    learner = LearnerThread(opts).start()
    proc = worker(tmp_path, f"tcp/127.0.0.1:{port}", "--workers", "3", "--host-link", host_link,
                  "--relay-ms", relay_ms)  # fmt: skip
    log = tmp_path / "worker.log"
    try:
        assert wait_for(
            lambda: any(m["workers"] == 3 for m in rows(opts.resolved_run_dir)), timeout=120
        ), log.read_text()
        assert wait_for(lambda: links_to(port) == links, timeout=10), links_to(port)
        run_on(opts.resolved_run_dir)
        assert links_to(port) == links
    finally:
        learner.stop_event.set()
        assert learner.join(timeout=60) == 0
        code = terminate(proc, timeout=30)
    assert code == 0, log.read_text()
    summary = read_summary(opts.resolved_run_dir)
    used = summary["results_by_worker"]
    assert len(used) == 3 and all(v > 0 for v in used.values()), used
    assert set(summary["worker_status"]) == set(used)
    assert wait_for(lambda: links_to(port) == 0, timeout=10)
    text = log.read_text()
    assert ("host router: connected to tcp/127.0.0.1" in text) == (host_link == "router"), text
    relayed = host_link == "router" and relay_ms != "0"
    assert ("host relay:" in text) == relayed, text
    # a relayed process is <relay>.<slot>, the relay being the parent (<host>-<its pid>)
    assert {w.rsplit(".", 1)[-1] for w in used} == ({"0", "1", "2"} if relayed else set(used))
    if relayed:
        assert {w.rsplit(".", 1)[0] for w in used} == {f"{socket.gethostname()}-{proc.pid}"}


def test_the_host_router_goes_on_sigterm_and_its_processes_when_it_is_killed(tmp_path):
    """SIGTERM: everyone exits 0 and the socket's directory is removed. SIGKILL of the parent:
    its rollout processes notice and exit by themselves (nothing left to route their traffic)."""
    port = free_port()
    log = tmp_path / "worker.log"
    for sig in (signal.SIGTERM, signal.SIGKILL):
        proc = worker(tmp_path, f"tcp/127.0.0.1:{port}", "--workers", "2")
        try:
            assert wait_for(lambda: log.read_text().count("waiting for the learner") >= 2, 60), (
                log.read_text()
            )
            kids = children(proc.pid)
            assert len(kids) >= 2, kids
            sock = re.search(r"rollout processes on unixsock-stream/(\S+)", log.read_text())
            assert sock is not None and Path(sock.group(1)).exists()
            t0 = time.monotonic()
            os.kill(proc.pid, sig)
            code = proc.wait(timeout=20)
            assert wait_for(lambda kids=kids: all(gone(k) for k in kids), timeout=20), kids
            if sig == signal.SIGTERM:
                assert code == 0, log.read_text()
                assert time.monotonic() - t0 < 15
                assert not Path(sock.group(1)).parent.exists()
        finally:
            if proc.poll() is None:
                terminate(proc)
    assert "the dfd-worker parent process is gone" in log.read_text()


def _with_tls_dir(src: Path, tls_dir: Path, dst: Path) -> Path:
    dst.write_text(src.read_text().replace("/etc/dfd/tls", str(tls_dir)))
    return dst


@pytest.mark.parametrize("security", ["mtls-acl", "user-password"])
def test_the_host_router_connects_with_the_shipped_secure_configs(tmp_path, security):
    """deploy/zenoh/learner-acl.json5 (mTLS, default deny) with worker-tls.json5, and
    learner-auth.json5 with worker-auth.json5, as shipped but for file paths: the router's one
    link carries both processes' liveliness, status and results. With a user and password the
    processes authenticate to the router with a pair of its own (Zenoh asks every link of a
    session that has usrpwd set)."""
    if security == "mtls-acl":
        tls_dir = generate_certs(tmp_path / "tls")
        learner_cfg = _with_tls_dir(DEPLOY / "learner-acl.json5", tls_dir, tmp_path / "l.json5")
        worker_cfg = _with_tls_dir(DEPLOY / "worker-tls.json5", tls_dir, tmp_path / "w.json5")
        proto = "tls"
    else:
        learner_cfg = tmp_path / "l.json5"
        learner_cfg.write_text(
            (DEPLOY / "learner-auth.json5")
            .read_text()
            .replace("/etc/dfd/zenoh/credentials.txt", str(DEPLOY / "credentials.example.txt"))
        )
        worker_cfg = DEPLOY / "worker-auth.json5"
        proto = "tcp"
    port = free_port()
    endpoint = f"{proto}/127.0.0.1:{port}"
    run_dir = tmp_path / "run"
    learner = subprocess.Popen(
        cli("dfd-learner", "serve", "--env", "InvertedPendulum-v5", "--run-id", "test",
            "--run-dir", str(run_dir), "--listen", endpoint, "--zenoh-config", str(learner_cfg),
            "--noise-size", str(SMALL_NOISE), "--total-timesteps", "1e9", "--policy", "linear",
            "--progress", "log"),
        stdout=(tmp_path / "learner.log").open("w"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )  # fmt: skip
    proc = worker(tmp_path, endpoint, "--workers", "2", "--zenoh-config", str(worker_cfg))
    try:
        assert wait_for(lambda: any(m["workers"] == 2 for m in rows(run_dir)), timeout=120), (
            tmp_path / "worker.log"
        ).read_text()
        run_on(run_dir)
        assert links_to(port) == 1
    finally:
        assert terminate(learner, timeout=60) == 0
        code = terminate(proc, timeout=30)
    assert code == 0, (tmp_path / "worker.log").read_text()
    summary = read_summary(run_dir)
    used = summary["results_by_worker"]
    assert len(used) == 2 and all(v > 0 for v in used.values()), used
    assert len(summary["worker_status"]) == 2
    # nothing the router carried was turned away, but results of a θ older than the window,
    # which a busy machine makes by starving the workers while the learner updates
    reasons = {k for k, v in summary["rejected_by_reason"].items() if v}
    assert reasons <= {"too_stale"}, summary["rejected_by_reason"]
    sock = re.search(r"rollout processes on unixsock-stream/(\S+)", log_text(tmp_path))
    assert sock is not None and not Path(sock.group(1)).parent.exists()
