"""A learner that stops draining: SIGSTOP for 8 s while workers keep sending, then SIGCONT.

Paper, section "DFD Implementation": workers evaluate perturbations continually and never wait
for the learner, so when the learner falls behind, results pile up in front of it. Zenoh publishes
results with BLOCK congestion control (nothing is lost in transit), and a BLOCK publisher whose
messages cannot be sent for `wait_before_close` (Zenoh's default: 5 s) has its transport closed.
A stopped learner process does not even run its Zenoh threads, so only the kernel's socket buffers
(a few MB per connection) absorb what workers send.

Three worker processes and a learner process run over TCP; next to them, this process opens the
shipped worker transport (`dfd.worker.transport`) and publishes 1 KB result messages as fast as
it can, so that its socket buffers fill within the stop (real workers send a few KB/s and would
need minutes). Then the learner is stopped for 8 s and continued. Every worker's TCP connection
to the learner must be the same socket before and after (read from /proc: no transport was closed
and reopened), the fast publisher's transport must report no closure, the run must continue and
go on with the same worker processes, the learner's memory (VmRSS, VmHWM from /proc) must stay
within a bound, and the learner must catch up: its results come back to fresh θ.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import threading
import time
from contextlib import ExitStack
from pathlib import Path

import pytest

from dfd.protocol.keys import Keys
from dfd.worker.transport import open_worker_transport
from tests.integration.helpers import (
    TRAIN_ARGS,
    free_port,
    learner_cmd,
    read_metrics,
    read_summary,
    spawn,
    wait_for,
    worker_cmd,
)

ENV = "InvertedPendulum-v5"
RUN_ID = "slow"
STOP_S = 8.0
WAIT_S = 300.0
"""Bound on each wait for an event: only a hang reaches it, however busy the machine is."""
RSS_GROWTH_LIMIT = 64 * 2**20
"""The learner's peak RSS may exceed its RSS before the stop by at most this much: the backlog is
a few MB of results, and the inbox and the batcher's pending queue are bounded."""


def _learner_cmd(run_dir: Path, port: int, budget: int, *policy: str) -> list[str]:
    train = (*(policy or ("--policy", "linear")), *TRAIN_ARGS[2:])
    return learner_cmd(
        run_dir, listen=f"tcp/127.0.0.1:{port}", budget=budget, run_id=RUN_ID, env=ENV, train=train
    )


def _worker_cmd(port: int, seed: int) -> list[str]:
    return worker_cmd(f"tcp/127.0.0.1:{port}", RUN_ID, envs=2, seed=seed)


def _rows(run_dir: Path) -> list[dict]:
    if not (run_dir / "metrics.jsonl").exists():
        return []
    return [m for m in read_metrics(run_dir) if "timesteps" in m]


def tcp_connections(pid: int, remote_port: int) -> set[tuple[int, int]]:
    """(local port, socket inode) of each established TCP connection of `pid` to `remote_port`."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(int(target[8:-1]))
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(table) as f:
            for line in f.read().splitlines()[1:]:
                fields = line.split()
                local, remote, state, inode = fields[1], fields[2], fields[3], int(fields[9])
                if (
                    inode in inodes
                    and state == "01"
                    and int(remote.rsplit(":", 1)[1], 16) == (remote_port)
                ):
                    found.add((int(local.rsplit(":", 1)[1], 16), inode))
    return found


def memory(pid: int) -> dict[str, int]:
    """VmRSS and VmHWM (peak RSS) of `pid`, bytes."""
    out = {}
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            key, _, value = line.partition(":")
            if key in ("VmRSS", "VmHWM"):
                out[key] = int(value.split()[0]) * 1024
    return out


class FastPublisher:
    """The shipped worker transport, putting 1 KB result messages as fast as it can."""

    def __init__(self, port: int, keys: Keys) -> None:
        self._stack = ExitStack()
        self.t = self._stack.enter_context(
            open_worker_transport(
                mode="client",
                connect=(f"tcp/127.0.0.1:{port}",),
                config_file=None,
                wait_s=30.0,
            )
        )
        self.t.attach(keys, "fast")
        cfg = self.t.fetch_config(keys, timeout=5.0)
        assert cfg is not None
        self.incarnation = cfg.incarnation
        self.events: list[tuple[float, str]] = []
        self._listener = self.t.session.info.declare_transport_events_listener(
            lambda e: self.events.append((time.monotonic(), str(e.kind))), history=False
        )
        self.stop = threading.Event()
        self.sent = 0
        self.longest_put = (0.0, 0.0)  # (seconds blocked, when it started)
        self.thread = threading.Thread(target=self._run, name="fast-publisher", daemon=True)

    def _run(self) -> None:
        payload = os.urandom(1024)  # junk: the learner rejects it as malformed
        while not self.stop.is_set():
            t0 = time.monotonic()
            self.t.put_results(self.incarnation, payload)
            dt = time.monotonic() - t0
            if dt > self.longest_put[0]:
                self.longest_put = (dt, t0)
            self.sent += 1

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=30)
        self._listener.undeclare()
        self._stack.close()


def run_slow_learner(tmp_path: Path, stop_s: float = STOP_S) -> dict:
    """The scenario; returns its figures (checked by the test, printed by bench/fault_matrix).

    The run has no budget to spend: the test ends it with SIGINT once the learner has caught up.
    """
    port = free_port()
    run_dir = tmp_path / "run"
    keys = Keys(RUN_ID)
    learner = spawn(_learner_cmd(run_dir, port, 10**9), tmp_path / "learner.log")
    workers = [spawn(_worker_cmd(port, 10 * i), tmp_path / f"worker{i}.log") for i in range(3)]
    fast = None
    rss: list[dict[str, int]] = []
    try:
        assert wait_for(
            lambda: len(_rows(run_dir)) >= 5 and all(tcp_connections(w.pid, port) for w in workers),
            timeout=WAIT_S,
        ), "the run did not start"
        fast = FastPublisher(port, keys)
        conns_before = {w.pid: tcp_connections(w.pid, port) for w in workers}
        fast_before = tcp_connections(os.getpid(), port)
        mem_before = memory(learner.pid)
        fast.thread.start()
        time.sleep(0.5)
        rows_at_stop = len(_rows(run_dir))
        update_at_stop = _rows(run_dir)[-1]["update"]
        learner.send_signal(signal.SIGSTOP)
        t_stop = time.monotonic()
        try:
            time.sleep(stop_s)
        finally:
            learner.send_signal(signal.SIGCONT)
        t_cont = time.monotonic()
        sent_at_cont = fast.sent
        # the fast publisher goes on until its blocked put is through, then stops
        assert wait_for(lambda: fast.sent > sent_at_cont, timeout=30), "the publisher is stuck"
        fast.stop.set()
        fast.thread.join(timeout=30)
        fast_after = tcp_connections(os.getpid(), port)
        fast_events = [(t - t_stop, kind) for t, kind in fast.events]
        longest_put = fast.longest_put
        sent = fast.sent
        fast.close()
        fast = None
        time.sleep(2.0)
        conns_after = {w.pid: tcp_connections(w.pid, port) for w in workers}
        rows_before = _rows(run_dir)[:rows_at_stop]
        fresh = max(m["mean_staleness"] for m in rows_before)

        seen: list[int] = []  # rows when the learner had caught up

        def caught_up() -> bool:
            """Sample the learner's memory; True once its last 5 updates are as fresh as before
            the stop, more than 10 updates after it."""
            rss.append(memory(learner.pid))
            rows = _rows(run_dir)
            after = rows[rows_at_stop:]
            if len(after) > 10 and max(m["mean_staleness"] for m in after[-5:]) <= fresh:
                seen.append(len(rows))
            return bool(seen)

        assert wait_for(caught_up, timeout=WAIT_S, interval=0.2), "the learner never caught up"
        rows_caught_up = seen[0]
        learner.send_signal(signal.SIGINT)
        code = learner.wait(timeout=WAIT_S)
        worker_codes = [w.wait(timeout=60) for w in workers]
    finally:
        if fast is not None:
            fast.close()
        for p in [learner, *workers]:
            if p.poll() is None:
                if p is learner:
                    p.send_signal(signal.SIGCONT)
                p.kill()
                p.wait()
    rows = _rows(run_dir)
    return {
        "code": code,
        "worker_codes": worker_codes,
        "summary": read_summary(run_dir),
        "rows": rows,
        "rows_at_stop": rows_at_stop,
        "rows_caught_up": rows_caught_up,
        "update_at_stop": update_at_stop,
        "conns_before": conns_before,
        "conns_after": conns_after,
        "fast_before": fast_before,
        "fast_after": fast_after,
        "fast_events": fast_events,
        "fast_sent": sent,
        "fast_longest_put": (longest_put[0], longest_put[1] - t_stop),
        "stopped_s": t_cont - t_stop,
        "mem_before": mem_before,
        "rss_peak": max([m["VmRSS"] for m in rss] + [mem_before["VmRSS"]]),
        "hwm": max([m["VmHWM"] for m in rss] + [mem_before["VmHWM"]]),
        "worker_ids": {f"{socket.gethostname()}-{w.pid}-0" for w in workers},
    }


def check_slow_learner(out: dict) -> None:
    """The scenario's claims about `out`; raises AssertionError naming the first that fails."""
    summary, rows = out["summary"], out["rows"]
    assert out["code"] == 0 and summary["stop_reason"] == "SIGINT", summary
    # no worker's transport was closed: the very same TCP sockets before and after
    assert all(out["conns_before"][pid] for pid in out["conns_before"])
    assert out["conns_after"] == out["conns_before"]
    # the fast publisher filled its buffers and blocked for the whole stop, and its transport
    # survived it: same socket, no transport event
    assert out["fast_longest_put"][0] > 0.5 * out["stopped_s"], out["fast_longest_put"]
    assert out["fast_before"] and out["fast_after"] == out["fast_before"]
    assert out["fast_events"] == [], out["fast_events"]
    # the run went on with the same worker processes, which all stayed connected
    after = rows[out["rows_at_stop"] :]
    assert len(after) > 10, "too few updates after the stop"
    assert set(summary["results_by_worker"]) == out["worker_ids"]
    assert all(m["workers"] >= 3 for m in after)
    assert out["worker_codes"] == [0, 0, 0]
    # the learner caught up: the backlog of θ_u results was used or dropped as too stale, and
    # the last updates use results as fresh as before the stop
    before = rows[: out["rows_at_stop"]]
    assert max(m["mean_staleness"] for m in after) > max(m["mean_staleness"] for m in before)
    caught_up = rows[out["rows_at_stop"] : out["rows_caught_up"]][-5:]
    assert max(m["mean_staleness"] for m in caught_up) <= max(m["mean_staleness"] for m in before)
    assert "inbox_overflow" not in summary["rejected_by_reason"]
    # bounded memory
    assert out["rss_peak"] - out["mem_before"]["VmRSS"] < RSS_GROWTH_LIMIT, out
    assert out["hwm"] - out["mem_before"]["VmRSS"] < RSS_GROWTH_LIMIT, out


@pytest.mark.slow
def test_a_stopped_learner_drops_no_worker_and_catches_up(tmp_path):
    check_slow_learner(run_slow_learner(tmp_path))


# ====================================================================== a stopped worker

BIG_POLICY = ("--policy", "gaussian-mlp", "--hidden", "512,512", "--keyframe-every", "1")
"""d = 266,754: a θ message of about 1 MB (every θ in full, no deltas), so a stopped worker's
socket buffers fill in seconds."""
STOPPED_LEASE_S = 240.0
"""Zenoh lease of the stopped-worker run: Zenoh's 10 s would close the stopped worker's transport
on a machine so busy that the learner needs longer than the rest of it for 3 updates."""


def run_stopped_worker(tmp_path: Path, stop_s: float = STOP_S) -> dict:
    """Two workers; one is stopped with SIGSTOP while the learner keeps broadcasting θ (for
    `stop_s`, then until the learner has made 3 more updates); the learner is stopped with SIGINT
    a few updates after SIGCONT."""
    port = free_port()
    run_dir = tmp_path / "run"
    lease = tmp_path / "lease.json5"
    lease.write_text(
        json.dumps({"transport": {"link": {"tx": {"lease": int(STOPPED_LEASE_S * 1000)}}}})
    )
    zcfg = ("--zenoh-config", str(lease))
    learner = spawn(
        [*_learner_cmd(run_dir, port, 10**9, *BIG_POLICY), *zcfg], tmp_path / "learner.log"
    )
    workers = [
        spawn([*_worker_cmd(port, 10 * i), *zcfg], tmp_path / f"worker{i}.log") for i in range(2)
    ]
    stopped = workers[1]
    try:
        assert wait_for(
            lambda: len(_rows(run_dir)) >= 5 and all(tcp_connections(w.pid, port) for w in workers),
            timeout=WAIT_S,
        ), "the run did not start"
        conns_before = {w.pid: tcp_connections(w.pid, port) for w in workers}
        rows_at_stop = len(_rows(run_dir))
        stopped.send_signal(signal.SIGSTOP)
        t_stop = time.monotonic()
        try:
            time.sleep(stop_s)  # its socket buffers fill: θ messages to it cannot be sent now
            # the learner goes on with the other worker: 3 more updates, however long they take
            n = len(_rows(run_dir))
            assert wait_for(
                lambda: len(_rows(run_dir)) >= n + 3, timeout=STOPPED_LEASE_S - stop_s - 30
            ), "the learner stopped updating while a worker was stopped"
            rows_at_cont = len(_rows(run_dir))
        finally:
            stopped.send_signal(signal.SIGCONT)
        stopped_s = time.monotonic() - t_stop
        time.sleep(2.0)
        conns_after = {w.pid: tcp_connections(w.pid, port) for w in workers}
        n = len(_rows(run_dir))
        assert wait_for(lambda: len(_rows(run_dir)) >= n + 5, timeout=WAIT_S), "no updates after"
        learner.send_signal(signal.SIGINT)
        code = learner.wait(timeout=WAIT_S)
        worker_codes = [w.wait(timeout=60) for w in workers]
    finally:
        for p in [learner, *workers]:
            if p.poll() is None:
                p.send_signal(signal.SIGCONT)
                p.kill()
                p.wait()
    rows = _rows(run_dir)
    walls = [m["wall_s"] for m in rows[rows_at_stop - 1 : rows_at_cont + 1]]
    return {
        "code": code,
        "worker_codes": worker_codes,
        "summary": read_summary(run_dir),
        "rows": rows,
        "rows_at_stop": rows_at_stop,
        "rows_at_cont": rows_at_cont,
        "stopped_s": stopped_s,
        "conns_before": conns_before,
        "conns_after": conns_after,
        "longest_update_gap_s": max(b - a for a, b in zip(walls, walls[1:], strict=False)),
        "worker_ids": {f"{socket.gethostname()}-{w.pid}-0" for w in workers},
    }


def check_stopped_worker(out: dict) -> None:
    """The scenario's claims about `out`; raises AssertionError naming the first that fails."""
    summary, rows = out["summary"], out["rows"]
    assert out["code"] == 0 and summary["stop_reason"] == "SIGINT", summary
    # the learner went on updating from the other worker while one was stopped ...
    assert out["rows_at_cont"] > out["rows_at_stop"] + 2
    # ... and did not give the stopped one up: same sockets, always two workers
    assert all(out["conns_before"].values())
    assert out["conns_after"] == out["conns_before"]
    assert all(m["workers"] == 2 for m in rows[out["rows_at_stop"] :])
    # the stopped worker's results were used again after SIGCONT
    assert set(summary["results_by_worker"]) == out["worker_ids"]
    assert out["worker_codes"] == [0, 0]


@pytest.mark.slow
def test_a_stopped_worker_holds_up_nothing(tmp_path):
    check_stopped_worker(run_stopped_worker(tmp_path))
