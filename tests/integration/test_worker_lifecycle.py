"""A worker's life outside the happy path: no learner yet, a learner that comes later, signals."""

from __future__ import annotations

import signal
import subprocess
import time

import pytest

from tests.integration.helpers import (
    LearnerThread,
    cli,
    free_port,
    learner_options,
    read_summary,
    terminate,
    wait_for,
)


def _worker(tmp_path, port: int, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        cli("dfd-worker", "--connect", f"tcp/127.0.0.1:{port}", "--run-id", "test", *extra),
        stdout=(tmp_path / "worker.log").open("w"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
@pytest.mark.parametrize("procs", ["1", "2"])
def test_worker_without_learner_waits_and_exits_on_signal(tmp_path, sig, procs):
    port = free_port()
    proc = _worker(tmp_path, port, "--procs", procs)
    try:
        assert wait_for(
            lambda: "waiting for the learner" in (tmp_path / "worker.log").read_text(), timeout=30
        ), (tmp_path / "worker.log").read_text()
        t0 = time.monotonic()
        proc.send_signal(sig)
        code = proc.wait(timeout=15)
        assert code == 0, (tmp_path / "worker.log").read_text()
        assert time.monotonic() - t0 < 15
    finally:
        if proc.poll() is None:
            terminate(proc)


def test_worker_gives_up_after_wait_s(tmp_path):
    port = free_port()
    proc = _worker(tmp_path, port, "--wait-s", "3")
    try:
        assert proc.wait(timeout=30) == 1
    finally:
        if proc.poll() is None:
            terminate(proc)
    assert "could not connect" in (tmp_path / "worker.log").read_text()


@pytest.mark.slow
def test_worker_started_before_the_learner_joins_when_it_comes(tmp_path):
    port = free_port()
    proc = _worker(tmp_path, port, "--envs-per-proc", "2")
    try:
        assert wait_for(
            lambda: "waiting for the learner" in (tmp_path / "worker.log").read_text(), timeout=30
        )
        opts = learner_options(tmp_path, port, total_timesteps=10_000, policy="linear")
        learner = LearnerThread(opts).start()
        assert learner.join(timeout=120) == 0
        assert proc.wait(timeout=30) == 0  # the end-of-run message
    finally:
        if proc.poll() is None:
            terminate(proc)
    summary = read_summary(opts.resolved_run_dir)
    assert summary["completed"] and len(summary["results_by_worker"]) == 1
