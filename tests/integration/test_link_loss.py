"""Link loss across hosts: a worker host's cable is pulled for 15 s while the run goes on.

Three test hosts (network namespaces on one bridge, tests/netns.py): the learner on one, a worker
on each of the two others, over TCP as on real machines. Once both workers' results are in, one
worker host's link goes down for 15 s (longer than Zenoh's 10 s lease, so both ends give the
connection up), and until the learner has made an update without that worker, and comes back.
The learner must go on updating from the other worker meanwhile (paper, section "DFD
Implementation": no update waits for a particular worker), and the cut worker must reconnect on
its own and have its results used again, without being restarted.

A small recorder process on the learner's host subscribes to the results keys and writes one
line per message (wall time, worker, records), so the test can tell results sent before the cut
from results sent after it.
"""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.integration.helpers import learner_cmd, read_metrics, read_summary, wait_for, worker_cmd
from tests.netns import Host, NetnsLab, netns_unavailable_reason

pytestmark = [pytest.mark.netns, pytest.mark.slow]

ENV = "InvertedPendulum-v5"
RUN_ID = "linkloss"
PORT = 7447  # inside the lab's own namespaces
CUT_S = 15.0
WAIT_S = 300.0
"""Bound on each wait for an event: only a hang reaches it, however busy the machine is."""

RECORDER = r"""
import json, signal, sys, threading, time
import zenoh
from dfd.protocol.keys import Keys, parse_results_key_worker
from dfd.protocol.records import decode_results
from dfd.protocol.zenoh_config import build_config

endpoint, run_id, path = sys.argv[1:4]
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda s, f: stop.set())
signal.signal(signal.SIGINT, lambda s, f: stop.set())
out = open(path, "a", buffering=1)
lock = threading.Lock()

def on_result(sample):
    inc, worker = parse_results_key_worker(str(sample.key_expr))
    n = len(decode_results(sample.payload.to_bytes()))
    with lock:
        out.write(json.dumps({"t": time.time(), "worker": worker, "n": n}) + "\n")

while not stop.is_set():
    try:
        session = zenoh.open(build_config(mode="client", connect=(endpoint,), connect_timeout_s=2))
        break
    except zenoh.ZError:
        time.sleep(0.2)
else:
    sys.exit(0)
sub = session.declare_subscriber(Keys(run_id).results_all, on_result)
print("ready", flush=True)
stop.wait()
sub.undeclare()
session.close()
"""


@pytest.fixture
def lab() -> Iterator[NetnsLab]:
    reason = netns_unavailable_reason()
    if reason is not None:
        pytest.skip(f"cannot build network-namespace test hosts: {reason}")
    with NetnsLab() as lab:
        yield lab


def _learner_cmd(run_dir: Path, listen: str) -> list[str]:
    return learner_cmd(run_dir, listen=listen, budget="1e9", run_id=RUN_ID, env=ENV)


def _worker_cmd(connect: str) -> list[str]:
    return worker_cmd(connect, RUN_ID, envs=2)


def _read_lines(path: Path) -> list[dict]:
    if not path.exists():
        return []
    return [json.loads(ln) for ln in path.read_text().splitlines() if ln.strip()]


def _rows(run_dir: Path) -> list[dict]:
    if not (run_dir / "metrics.jsonl").exists():
        return []
    return [m for m in read_metrics(run_dir) if "timesteps" in m]


def run_link_loss(lab: NetnsLab, tmp_path: Path, cut_s: float = CUT_S) -> dict:
    """The scenario; returns its figures (checked by the test, printed by bench/fault_matrix)."""
    server = lab.add_host("learner")
    kept, cut = lab.add_host("wkept"), lab.add_host("wcut")
    endpoint = f"tcp/{server.ip}:{PORT}"
    run_dir = tmp_path / "run"
    record = tmp_path / "results.jsonl"

    def start(host: Host, argv: list[str], name: str) -> subprocess.Popen:
        with (tmp_path / f"{name}.log").open("w") as log:
            return host.popen(argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)

    learner = start(server, _learner_cmd(run_dir, endpoint), "learner")
    recorder = start(server, [sys.executable, "-c", RECORDER, endpoint, RUN_ID, str(record)], "rec")
    assert wait_for(lambda: "ready" in (tmp_path / "rec.log").read_text(), timeout=WAIT_S), (
        "the recorder did not start"
    )
    assert recorder.poll() is None
    workers = {
        "kept": start(kept, _worker_cmd(endpoint), "worker-kept"),
        "cut": start(cut, _worker_cmd(endpoint), "worker-cut"),
    }
    host = socket.gethostname()
    ids = {name: f"{host}-{p.pid}-0" for name, p in workers.items()}

    def seen(name: str, after: float = 0.0) -> int:
        return sum(
            m["n"] for m in _read_lines(record) if m["worker"] == ids[name] and m["t"] > after
        )

    assert wait_for(lambda: seen("kept") > 0 and seen("cut") > 0, timeout=WAIT_S), (
        "the workers' results never arrived"
    )
    assert wait_for(lambda: len(_rows(run_dir)) >= 3, timeout=WAIT_S)
    rows_at_cut = len(_rows(run_dir))
    with cut.link_down():
        t_cut = time.time()
        time.sleep(cut_s)
        # down until the learner has made an update without the cut worker (its lease ran out
        # after 10 s; the next update may come later on a busy machine)
        gone = wait_for(
            lambda: 1 in [m["workers"] for m in _rows(run_dir)[rows_at_cut:]], timeout=WAIT_S
        )
        rows_at_restore = len(_rows(run_dir))
    assert gone, _diagnosis(tmp_path, run_dir, workers["cut"], "the cut worker was never missed")
    t_restore = time.time()
    # the cut worker's first results after the link came back
    back = wait_for(lambda: seen("cut", after=t_restore) > 0, timeout=WAIT_S, interval=0.2)
    t_back = time.time()
    assert back, _diagnosis(
        tmp_path, run_dir, workers["cut"], "the cut worker's results never came back"
    )
    rows_at_back = len(_rows(run_dir))
    assert wait_for(lambda: len(_rows(run_dir)) >= rows_at_back + 5, timeout=WAIT_S)
    learner.send_signal(signal.SIGINT)
    code = learner.wait(timeout=WAIT_S)
    worker_codes = {name: p.wait(timeout=60) for name, p in workers.items()}
    rows = _rows(run_dir)
    return {
        "code": code,
        "worker_codes": worker_codes,
        "summary": read_summary(run_dir),
        "rows": rows,
        "rows_at_cut": rows_at_cut,
        "rows_at_restore": rows_at_restore,
        "ids": ids,
        "cut_before": seen("cut") - seen("cut", after=t_cut),
        # what crossed the link while it was down (0.5 s for packets already on the wire)
        "cut_during": seen("cut", after=t_cut + 0.5) - seen("cut", after=t_restore),
        "cut_after": seen("cut", after=t_restore),
        "kept_during": seen("kept", after=t_cut) - seen("kept", after=t_restore),
        "reconnect_s": t_back - t_restore,
        "worker_logs": {n: (tmp_path / f"worker-{n}.log").read_text() for n in workers},
    }


def _diagnosis(tmp_path: Path, run_dir: Path, worker: subprocess.Popen, what: str) -> str:
    rows = _rows(run_dir)
    tail = "\n".join((tmp_path / "worker-cut.log").read_text().splitlines()[-20:])
    return (
        f"{what}; cut worker {'alive' if worker.poll() is None else f'exited {worker.returncode}'}"
        f"; workers count in the last rows: {[m['workers'] for m in rows[-10:]]}; its log:\n{tail}"
    )


def check_link_loss(out: dict) -> None:
    """The scenario's claims about `out`; raises AssertionError naming the first that fails."""
    summary, rows = out["summary"], out["rows"]
    assert out["code"] == 0 and summary["stop_reason"] == "SIGINT", summary
    # the learner kept updating from the other host while the link was down ...
    assert out["rows_at_restore"] > out["rows_at_cut"]
    assert out["kept_during"] > 0
    assert out["cut_during"] == 0, "results crossed a link that was down"
    # ... and after the link came back
    assert len(rows) > out["rows_at_restore"]
    # it saw the cut worker go (its lease ran out) and come back, without a restart
    counts = [m["workers"] for m in rows]
    during = counts[out["rows_at_cut"] : out["rows_at_restore"]]
    assert 1 in during, "the learner never noticed the cut worker was gone"
    assert counts[-1] == 2
    # the cut worker's results were used again: the learner took in more of them than it
    # could have received before the link came back
    used = summary["results_by_worker"]
    assert set(used) == set(out["ids"].values())
    assert out["cut_after"] > 0
    assert used[out["ids"]["cut"]] > out["cut_before"], (used, out["cut_before"])
    assert out["worker_codes"] == {"kept": 0, "cut": 0}, out["worker_logs"]


def test_a_worker_host_loses_its_link_for_15_s(lab, tmp_path):
    check_link_loss(run_link_loss(lab, tmp_path))
