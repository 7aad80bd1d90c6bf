"""The learner's record of worker status reports: fresh ones in the metrics, all in the summary."""

from __future__ import annotations

import pytest

from dfd.learner import service
from dfd.learner.options import LearnerOptions
from dfd.learner.service import STATUS_FRESH_S, Learner
from dfd.protocol.keys import Keys
from dfd.protocol.status import WorkerStatus, encode_status


@pytest.fixture
def learner() -> Learner:
    opts = LearnerOptions(
        env="InvertedPendulum-v5", run_id="st", policy="linear", noise_size=2**20, batch_size=20
    ).validate()
    return Learner.create(opts, 4, 1, 1000)


def status(busy: float, rss_mib: float, envs: int = 16) -> bytes:
    return encode_status(
        WorkerStatus(busy=busy, env_steps=1000, rss=int(rss_mib * 2**20), envs=envs, episodes=7)
    )


def test_only_recent_reports_count_and_all_are_summarised(learner):
    keys = Keys("st")
    assert learner.worker_figures(0.0) == {
        "worker_busy_fraction": None, "worker_peak_rss_mib": None,
    }  # fmt: skip
    learner.ingest_status(keys.status("a"), status(0.99, 100.0), now=100.0)
    learner.ingest_status(keys.status("b"), status(0.97, 300.0, envs=32), now=104.0)
    assert learner.worker_figures(105.0) == {
        "worker_busy_fraction": pytest.approx(0.98), "worker_peak_rss_mib": 300.0,
    }  # fmt: skip
    # "a" has been silent for longer than STATUS_FRESH_S: only "b" counts
    later = 100.0 + STATUS_FRESH_S + 1.0
    assert learner.worker_figures(later)["worker_busy_fraction"] == pytest.approx(0.97)
    table = learner.worker_table()
    assert set(table) == {"a", "b"}
    assert table["b"] == {
        "busy": 0.97, "env_steps": 1000, "episodes": 7, "envs": 32, "peak_rss_mib": 300.0,
    }  # fmt: skip


def test_reports_from_too_many_workers_are_dropped_and_counted(learner, monkeypatch):
    monkeypatch.setattr(service, "MAX_TRACKED_WORKERS", 3)
    keys = Keys("st")
    for i in range(3):
        learner.ingest_status(keys.status(f"w{i}"), status(0.9, 50.0), now=0.0)
    learner.ingest_status(keys.status("w3"), status(0.9, 50.0), now=1.0)
    assert learner.rejected["status_overflow"] == 1 and "w3" not in learner.worker_table()
    learner.ingest_status(keys.status("w0"), status(0.5, 50.0), now=1.0)  # known: kept
    assert learner.worker_table()["w0"]["busy"] == 0.5
    # once the others are stale, a new worker takes a stale one's place
    learner.ingest_status(keys.status("w4"), status(0.9, 50.0), now=STATUS_FRESH_S + 0.5)
    assert "w4" in learner.worker_table() and learner.rejected["status_overflow"] == 1


def test_mean_staleness_by_worker_counts_accepted_results_at_arrival(learner):
    """Per worker: the learner's update on arrival minus each accepted result's θ update."""
    from dfd.protocol.records import Result, encode_results

    keys = Keys("st")
    inc = learner.incarnation
    learner.update = 5
    fresh = [Result(1.0, 2 * i, 10, 5) for i in range(3)]
    late = [Result(1.0, 2 * i, 10, u) for i, u in enumerate((2, 3))]
    future = [Result(1.0, 0, 10, 9)]  # rejected: not counted
    learner.ingest_results(keys.results_for(inc, "near"), encode_results(fresh))
    learner.ingest_results(keys.results_for(inc, "far"), encode_results(late + future))
    assert learner.rejected["future_update"] == 1
    assert learner.results_by_worker == {"near": 3, "far": 2}
    assert learner.mean_staleness_by_worker() == {"near": 0.0, "far": 2.5}
