"""The real command lines: `dfd-learner serve --local-workers 2`, a late worker, bad options."""

from __future__ import annotations

import re
import signal
import socket
import subprocess
import sys

import pytest
import tomllib

from dfd.protocol.keys import Keys
from dfd.worker.engine import DEFAULT_ENVS_PER_PROC
from tests.integration.helpers import (
    SMALL_NOISE,
    Observer,
    checkpoint_counter,
    cli,
    free_port,
    read_metrics,
    read_summary,
    terminate,
    wait_for,
)

WAIT_S = 300.0
"""Bound on each wait for an event: only a hang reaches it, however busy the machine is."""
METRIC_FIELDS = {
    "update",
    "timesteps",
    "wall_s",
    "eval_return",
    "lr",
    "batch_return_mean",
    "delayed_fraction",
    "mean_staleness",
    "discarded",
    "rejected",
    "workers",
    "worker_busy_fraction",
    "worker_peak_rss_mib",
}
SUMMARY_FIELDS = {
    "env",
    "method",
    "seed",
    "timesteps",
    "updates",
    "wall_s",
    "env_steps_per_s",
    "final_eval_return",
    "final_eval_count",
    "final_eval_from_timesteps",
    "final_eval_to_timesteps",
    "final_eval_too_few",
    "reward_shift",
    "discarded",
    "rejected",
    "worker_status",
}


@pytest.mark.slow
def test_serve_with_local_workers_and_a_late_worker(tmp_path):
    port = free_port()
    run_dir = tmp_path / "run"
    learner = subprocess.Popen(
        cli(
            "dfd-learner",
            "serve",
            "--env",
            "InvertedPendulum-v5",
            "--local-workers",
            "2",
            "--total-timesteps",
            "5e7",
            "--run-dir",
            str(run_dir),
            "--listen",
            f"tcp/127.0.0.1:{port}",
            "--noise-size",
            str(SMALL_NOISE),
            "--batch-size",
            "20",
            "--eval-every",
            "2",
            "--eval-episodes",
            "2",
            "--hidden",
            "16,16",
            "--seed",
            "5",
        ),
        stdout=(tmp_path / "learner.log").open("w"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    late = None
    observer = None
    try:
        assert wait_for(
            lambda: (run_dir / "metrics.jsonl").exists() and len(read_metrics(run_dir)) >= 3,
            timeout=WAIT_S,
        ), "no updates"
        observer = Observer(port, Keys("run"))  # the run id: the run dir's name
        incarnation = observer.wait_incarnation(timeout=WAIT_S)
        assert incarnation is not None, "the learner's config queryable never answered"
        # a worker that joins later needs nothing but the address (run id discovered)
        late = subprocess.Popen(
            cli(
                "dfd-worker",
                "--connect",
                f"tcp/127.0.0.1:{port}",
                "--workers",
                "1",
                "--envs-per-worker",
                "2",
            ),
            stdout=(tmp_path / "late.log").open("w"),
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        late_id = f"{socket.gethostname()}-{late.pid}-0"

        # once the learner has seen the third worker for a few updates, stop it like a user would
        def joined() -> bool:
            rows = [m for m in read_metrics(run_dir) if "workers" in m]
            return sum(1 for m in rows if m["workers"] == 3) >= 5 and " on run " in _log(
                tmp_path, "late"
            )

        if not wait_for(joined, timeout=WAIT_S):
            terminate(late)
            raise AssertionError(f"the late worker never showed up: {_log(tmp_path, 'late')}")
        # its engine runs: a few more updates, its results, and a status report of each local
        # worker; a malformed message of the test, counted in a checkpoint, was drained from the
        # learner's inbox after all of them
        n = len(read_metrics(run_dir))
        assert wait_for(
            lambda: (
                len(read_metrics(run_dir)) >= n + 30
                and observer.of_worker(late_id) > 0
                and len(observer.status_reporters() - {late_id}) >= 2
            ),
            timeout=WAIT_S,
        ), f"no results of the late worker, or no status reports: {observer.status_reporters()}"
        observer.send_sentinel(incarnation)
        assert wait_for(
            lambda: checkpoint_counter(run_dir, "rejected_malformed") >= 1, timeout=WAIT_S
        ), "the learner did not count the test's malformed message"
        learner.send_signal(signal.SIGINT)
        assert learner.wait(timeout=WAIT_S) == 0, _log(tmp_path, "learner")
        # the late worker exits on the learner's end-of-run message
        assert late.wait(timeout=WAIT_S) == 0, _log(tmp_path, "late")
        late_out = _log(tmp_path, "late")
    finally:
        if observer is not None:
            observer.close()
        for p in (learner, late):
            if p is not None and p.poll() is None:
                terminate(p)
    metrics = read_metrics(run_dir)
    rows = [m for m in metrics if "timesteps" in m]
    assert rows and all(METRIC_FIELDS <= set(m) for m in rows)
    summary = read_summary(run_dir)
    assert SUMMARY_FIELDS <= set(summary)
    assert summary["env"] == "InvertedPendulum-v5" and summary["method"] == "dfd"
    assert summary["stop_reason"] == "SIGINT" and summary["completed"] is False
    assert summary["updates"] == rows[-1]["update"]
    # the final eval averages the evaluations of the run's final span (here all of it: < 1M)
    assert summary["final_eval_from_timesteps"] == 0
    assert summary["final_eval_to_timesteps"] == summary["timesteps"]
    # (metrics.jsonl names at most one evaluation per update: the count can be larger)
    evals = [m["eval_return"] for m in metrics if m.get("eval_return") is not None]
    assert summary["final_eval_count"] >= len(evals) > 0
    assert summary["final_eval_return"] is not None
    assert summary["final_eval_too_few"] is (summary["final_eval_count"] < 3)
    assert max(m["workers"] for m in rows) == 3, "the late worker never joined"
    # its records were used: it reports results sent, and the learner counted them
    sent = re.findall(r"exits: \d+ episodes, (\d+) results sent", late_out)
    assert sent and int(sent[-1]) > 0, late_out
    assert summary["results_by_worker"] and len(summary["results_by_worker"]) == 3
    assert all(n > 0 for n in summary["results_by_worker"].values())
    # the local worker processes reported their busy fraction and resident memory (the test
    # waited for their reports; the late one's may not have been sent yet)
    status = summary["worker_status"]
    assert set(status) <= set(summary["results_by_worker"]), status
    # the local ones run the worker's default; the late one: --envs-per-worker 2
    local = [w for w in status.values() if w["envs"] == DEFAULT_ENVS_PER_PROC]
    assert len(local) == 2, status
    assert all(0.0 <= w["busy"] <= 1.0 and w["peak_rss_mib"] > 20 for w in status.values())
    assert all(w["env_steps"] > 0 and w["episodes"] > 0 for w in status.values())
    late_rows = [m for m in rows if m["worker_busy_fraction"] is not None]
    assert late_rows and all(m["worker_peak_rss_mib"] > 20 for m in late_rows)
    config = tomllib.loads((run_dir / "config.toml").read_text())
    assert config["env"] == "InvertedPendulum-v5" and config["local-workers"] == 2
    assert (run_dir / "checkpoint.npz").exists()


def _log(tmp_path, name: str) -> str:
    return (tmp_path / f"{name}.log").read_text()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--env", "NoSuchEnv-v9"], "--env"),
        (["--sigma", "-0.1"], "--sigma"),
        (["--batch-size", "0"], "--batch-size"),
        (["--env", "CartPole-v1"], "Box"),
        (["--method", "ppo"], "--method"),
        (["--method", "ars", "--ars-top-b", "9"], "--ars-top-b"),
        (["--total-timesteps", "lots"], "count"),
    ],
)
def test_invalid_options_exit_2_with_one_line(tmp_path, args, message):
    # the timeout only bounds a hang (workers spawned, a learner serving)
    out = subprocess.run(
        cli(
            "dfd-learner", "serve", "--run-dir", str(tmp_path / "r"), "--local-workers", "2", *args
        ),
        capture_output=True,
        text=True,
        timeout=WAIT_S,
    )
    assert out.returncode == 2, out.stderr
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and message in lines[0], out.stderr
    assert not (tmp_path / "r").exists(), "nothing may be created for invalid options"


def test_options_from_toml_env_and_flags(tmp_path):
    """Precedence: command line > DFD_* variable > --config file > default."""
    from typer.testing import CliRunner

    from dfd.learner import cli as learner_cli

    seen = {}

    def fake_serve(opts):
        seen["opts"] = opts
        return 0

    cfg = tmp_path / "c.toml"
    cfg.write_text('sigma = 0.05\nbatch-size = 8\nenv = "InvertedPendulum-v5"\nlr = 0.5\n')
    import dfd.learner.service as service

    orig = service.serve
    service.serve = fake_serve
    try:
        res = CliRunner().invoke(
            learner_cli.app,
            ["serve", "--config", str(cfg), "--batch-size", "12", "--total-timesteps", "3_000_000"],
            env={"DFD_LR": "0.2"},
        )
    finally:
        service.serve = orig
    assert res.exit_code == 0, res.output
    o = seen["opts"]
    assert (o.sigma, o.batch_size, o.lr, o.env) == (0.05, 12, 0.2, "InvertedPendulum-v5")
    assert o.total_timesteps == 3_000_000


def test_help_explains_every_option():
    out = subprocess.run(
        cli("dfd-learner", "serve", "--help"),
        capture_output=True,
        text=True,
        timeout=60,
        env={"COLUMNS": "200", "PATH": "/usr/bin:/bin", "PYTHONPATH": ":".join(sys.path)},
    )
    assert out.returncode == 0
    for flag in (
        "--env",
        "--method",
        "--total-timesteps",
        "--batch-size",
        "--sigma",
        "--lr",
        "--optimizer",
        "--max-staleness",
        "--policy",
        "--hidden",
        "--eval-episodes",
        "--eval-every",
        "--run-dir",
        "--listen",
        "--local-workers",
        "--resume",
        "--config",
        "--zenoh-config",
        "--seed",
    ):
        assert flag in out.stdout, flag
