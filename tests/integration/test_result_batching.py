"""Workers send several results per message, and none is lost on the way out.

A real learner and one real worker over Zenoh/TCP on 127.0.0.1, InvertedPendulum-v5 at its initial
policy (episodes of a handful of steps, so many end every millisecond). The worker is stopped
while the run goes on: what it had not sent yet is sent on its way out, and every result it sent
reached the learner, taken in or rejected with a reason.
"""

from __future__ import annotations

import logging
import re
import subprocess

from dfd.learner.service import Learner
from dfd.worker.service import RESULTS_PER_UPDATE
from tests.integration.helpers import (
    LearnerThread,
    WorkerThread,
    cli,
    free_port,
    learner_options,
    read_summary,
    terminate,
    wait_for,
    worker_options,
)

WAIT_S = 300.0
"""Bound on each wait for an event: only a hang reaches it, however busy the machine is."""
EXIT_LINE = re.compile(r"exits: (\d+) episodes, (\d+) results sent in (\d+) messages")


def _received(learner: Learner) -> int:
    """Results the learner has taken in or rejected (read from another thread: a snapshot)."""
    return sum(dict(learner.results_by_worker).values()) + sum(dict(learner.rejected).values())


def keep_learners(monkeypatch) -> list[Learner]:
    """Every Learner `serve` creates from now on, kept so that a test can read its counters."""
    created: list[Learner] = []
    create = Learner.create

    def create_and_keep(*args, **kwargs) -> Learner:
        created.append(create(*args, **kwargs))
        return created[-1]

    monkeypatch.setattr(Learner, "create", create_and_keep)
    return created


def test_results_are_batched_and_all_reach_the_learner(tmp_path, caplog, monkeypatch):
    caplog.set_level(logging.INFO, logger="dfd.worker.service")
    batch_size = 20
    created = keep_learners(monkeypatch)  # the learner `serve` runs here, for its counters
    port = free_port()
    opts = learner_options(
        tmp_path,
        port,
        total_timesteps=10**9,
        batch_size=batch_size,
        policy="linear",
        eval_every=10**6,
    )
    learner = LearnerThread(opts).start()
    worker = WorkerThread(worker_options(port, envs_per_worker=4, seed=1)).start()
    try:
        metrics = tmp_path / "run" / "metrics.jsonl"
        assert wait_for(lambda: metrics.exists() and len(metrics.read_text().splitlines()) > 30,
                        timeout=WAIT_S), "no updates"  # fmt: skip
        worker.stop()
        lines = [m for r in caplog.records if (m := EXIT_LINE.search(r.getMessage()))]
        assert len(lines) == 1, "the worker logged no exit line"
        episodes, sent, messages = (int(g) for g in lines[0].groups())
        # the worker is gone; the learner stops once it has taken in as many results as were sent
        # (on a busy machine its last messages can take a while to be drained)
        (running,) = created
        wait_for(lambda: _received(running) >= sent, timeout=WAIT_S)
    finally:
        learner.stop_event.set()
        assert learner.join(timeout=WAIT_S) == 0
    assert sent == episodes > 100
    # several episodes per message: sends wait for a tenth of the learner's time per update
    # (RESULTS_PER_UPDATE), which holds about batch_size / 10 = 2 results whatever the machine's
    # speed (more when the 25 ms cap binds: an idle machine gets 3 or more); at least 4 per 3
    # messages allows for the smoothing of that time
    assert batch_size / RESULTS_PER_UPDATE == 2
    assert messages < 0.75 * sent, (messages, sent)
    summary = read_summary(tmp_path / "run")
    received = sum(summary["results_by_worker"].values()) + sum(
        summary["rejected_by_reason"].values()
    )
    assert received == sent, (summary["results_by_worker"], summary["rejected_by_reason"], sent)


RELAY_LINE = re.compile(
    r"host relay: (\d+) results in (\d+) messages from this host's processes, sent in (\d+) "
    r"messages; (\d+) observation deltas merged into (\d+)(.*)"
)


def test_a_hosts_relay_loses_nothing_on_the_way_out(tmp_path, monkeypatch):
    """`dfd-worker --workers 2` (a host router relaying its processes' results) is stopped while
    the run goes on: every result its processes sent went through the relay and reached the
    learner, each under the process that sent it."""
    created = keep_learners(monkeypatch)
    port = free_port()
    opts = learner_options(
        tmp_path, port, total_timesteps=10**9, batch_size=20, policy="linear", eval_every=10**6
    )
    learner = LearnerThread(opts).start()
    log = tmp_path / "worker.log"
    proc = subprocess.Popen(
        cli("dfd-worker", "--connect", f"tcp/127.0.0.1:{port}", "--run-id", "test",
            "--workers", "2", "--envs-per-worker", "4", "--wait-s", "60"),
        stdout=log.open("w"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )  # fmt: skip
    try:
        metrics = tmp_path / "run" / "metrics.jsonl"
        assert wait_for(lambda: metrics.exists() and len(metrics.read_text().splitlines()) > 30,
                        timeout=WAIT_S), log.read_text()  # fmt: skip
        assert terminate(proc, timeout=60) == 0, log.read_text()
        text = log.read_text()
        sent = sum(int(m.group(2)) for m in EXIT_LINE.finditer(text))
        (relay,) = RELAY_LINE.findall(text)
        (running,) = created
        wait_for(lambda: _received(running) >= sent, timeout=WAIT_S)
    finally:
        learner.stop_event.set()
        assert learner.join(timeout=WAIT_S) == 0
        if proc.poll() is None:
            terminate(proc)
    assert len(EXIT_LINE.findall(text)) == 2, text
    results_in, messages_in, messages_out, obs_in, obs_out, trouble = relay
    assert int(results_in) == sent > 100 and trouble == "", relay
    assert int(messages_out) <= int(messages_in)
    assert 1 <= int(obs_out) <= int(obs_in), relay
    summary = read_summary(tmp_path / "run")
    by_worker = summary["results_by_worker"]
    assert sorted(w.rsplit(".", 1)[1] for w in by_worker) == ["0", "1"], by_worker
    assert sum(by_worker.values()) + sum(summary["rejected_by_reason"].values()) == sent, (
        by_worker,
        summary["rejected_by_reason"],
        sent,
    )
