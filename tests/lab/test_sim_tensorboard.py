"""`dfd-learner simulate --tensorboard DIR`: the virtual-time cluster's rows as TensorBoard scalars.

The same MetricsLog as the service writes them; here a real simulated run (real Learner, real
Engines on InvertedPendulum-v5) is read back from its event file and compared with its
metrics.jsonl, field by field, once in this process and once through the command line with the
option set only by its environment variable.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from dfd.lab.sim import CostModel, SimOptions, VirtualCluster
from dfd.learner.options import LearnerOptions
from tests.tb_events import event_files, session_starts
from tests.tensorboard_check import assert_run_matches

ENV = "InvertedPendulum-v5"
NOISE = 2**20


def _cost() -> CostModel:
    return CostModel(step_s_by_k={4: 4e-3}, update_base_s=1e-3, update_per_result_s=0.0)


def test_a_simulated_run_writes_its_rows_as_scalars(tmp_path: Path) -> None:
    lo = LearnerOptions(
        env=ENV,
        seed=3,
        total_timesteps=6000,
        batch_size=8,
        eval_episodes=2,
        eval_every=2,
        noise_size=NOISE,
        hidden=(8,),
        run_dir=tmp_path / "sim",
        tensorboard=tmp_path / "tb",
    ).validate()
    VirtualCluster(SimOptions(learner=lo, workers=2, envs_per_worker=4), _cost()).run(
        tmp_path / "sim"
    )
    rows = assert_run_matches(tmp_path / "tb" / "sim", tmp_path / "sim")
    assert len(rows) > 20
    assert any(r["eval_return"] is not None for r in rows), "no evaluation to compare"
    (path,) = event_files(tmp_path / "tb" / "sim")
    assert session_starts(path) == [0]


def test_simulate_takes_the_directory_from_its_environment_variable(tmp_path: Path) -> None:
    cost = tmp_path / "cost.json"
    cost.write_text(json.dumps(_cost().to_dict()))
    run = tmp_path / "cli"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "dfd.learner",
            "simulate",
            "--env",
            ENV,
            "--workers",
            "3",
            "--envs-per-worker",
            "4",
            "--total-timesteps",
            "3000",
            "--batch-size",
            "8",
            "--eval-every",
            "2",
            "--eval-episodes",
            "3",
            "--hidden",
            "8",
            "--noise-size",
            str(NOISE),
            "--cost",
            str(cost),
            "--run-dir",
            str(run),
        ],  # fmt: skip
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "DFD_TENSORBOARD": str(tmp_path / "tb")},
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert f"TensorBoard scalars in {tmp_path / 'tb' / 'cli'} " in proc.stdout
    rows = assert_run_matches(tmp_path / "tb" / "cli", run)
    assert len(rows) > 10 and any(r["eval_return"] is not None for r in rows)
    assert 'tensorboard = "' in (run / "config.toml").read_text()
