"""Router topology: the learner and the workers are all Zenoh clients of a router.

This is how docker-compose and Kubernetes wire dfd. No zenohd binary is available here, so the
router is a Python Zenoh session in router mode, loaded from the shipped deploy/zenoh/router.json5
with only its listen endpoint moved to a free loopback port.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import zenoh

from tests.integration.helpers import (
    LearnerThread,
    WorkerThread,
    free_port,
    learner_options,
    read_metrics,
    read_summary,
    worker_options,
)

ROUTER_CONFIG = Path(__file__).resolve().parents[2] / "deploy" / "zenoh" / "router.json5"


@pytest.mark.slow
def test_learner_and_workers_as_clients_of_a_router(tmp_path):
    port = free_port()
    cfg = zenoh.Config.from_file(str(ROUTER_CONFIG))
    cfg.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    router = zenoh.open(cfg)
    try:
        endpoint = (f"tcp/127.0.0.1:{port}",)
        opts = learner_options(
            tmp_path,
            port,
            mode="client",
            listen=(),
            connect=endpoint,
            total_timesteps=20_000,
            batch_size=20,
            policy="linear",
            eval_episodes=2,
            eval_every=2,
        )
        learner = LearnerThread(opts).start()
        workers = [
            WorkerThread(worker_options(port, envs_per_worker=2, seed=i), i).start()
            for i in range(2)
        ]
        try:
            assert learner.join(timeout=600) == 0  # only a hang: about 5 s on an idle machine
        finally:
            for w in workers:
                w.stop()
    finally:
        router.close()
    summary = read_summary(opts.resolved_run_dir)
    assert summary["completed"] and summary["timesteps"] >= 20_000
    assert len(summary["results_by_worker"]) == 2
    assert all(n > 0 for n in summary["results_by_worker"].values())
    rows = [m for m in read_metrics(opts.resolved_run_dir) if "workers" in m]
    assert max(m["workers"] for m in rows) == 2
