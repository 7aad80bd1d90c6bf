"""`dfd-learner status` against real learners and workers over Zenoh TCP (and mTLS) on 127.0.0.1."""

from __future__ import annotations

import re
import signal
import subprocess
import time
from pathlib import Path

import pytest

from tests.conftest import generate_certs
from tests.integration.helpers import (
    SMALL_NOISE,
    cli,
    free_port,
    read_metrics,
    read_summary,
    spawn,
    terminate,
    wait_for,
    worker_cmd,
)

WAIT_S = 300.0
"""Bound on each wait for an event: only a hang reaches it, however busy the machine is."""
DEPLOY = Path(__file__).resolve().parents[2] / "deploy" / "zenoh"
TRAIN = (
    "--env", "InvertedPendulum-v5", "--noise-size", str(SMALL_NOISE), "--total-timesteps", "1e9",
    "--batch-size", "20", "--eval-every", "2", "--eval-episodes", "2", "--hidden", "16,16",
    "--seed", "5", "--progress", "log",
)  # fmt: skip


def parse(out: str) -> dict[str, dict]:
    """The plain-text view (stdout not a terminal): run id → its figures and worker rows."""
    runs: dict[str, dict] = {}
    run = None
    for line in out.splitlines():
        if m := re.fullmatch(r"run (\S+)  env (\S+)  method (\S+)", line):
            run = runs[m[1]] = {"env": m[2], "method": m[3], "workers": {}}
        elif m := re.fullmatch(r"  updates/s +([\d.]+) \(last (\d+) s\)", line):
            run["updates_per_s"] = float(m[1])
        elif m := re.fullmatch(r"  updates +(\d+)", line):
            run["updates"] = int(m[1])
        elif m := re.fullmatch(r"  timesteps +(\d+) of (\d+) .*", line):
            run["timesteps"], run["total"] = int(m[1]), int(m[2])
        elif m := re.fullmatch(
            r"  last eval +(-?[\d.]+) at (\d+) timesteps \(update (\d+)\)", line
        ):
            run["eval"] = (float(m[1]), int(m[2]), int(m[3]))
        elif m := re.fullmatch(r"  workers +(\d+) alive, (\d+) reporting", line):
            run["alive"] = int(m[1])
        elif m := re.fullmatch(r"  (\S+) +([\d.]+) +(\d+) +([\d.]+|-) +([\d.]+)", line):
            if m[1] != "worker":
                steps = None if m[4] == "-" else float(m[4])
                run["workers"][m[1]] = (float(m[2]), int(m[3]), steps, float(m[5]))
    return runs


def status(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        cli("dfd-learner", "status", *args), capture_output=True, text=True, timeout=WAIT_S
    )


def status_with_all_alive(run: str, workers: int, *args: str) -> dict:
    """The run's view once every worker is listed as alive: on a busy machine a worker's status
    report may be older than the learner's freshness window at any one query, so ask again."""
    seen: list[subprocess.CompletedProcess] = []

    def ready() -> bool:
        out = status(*args)
        seen.append(out)
        view = parse(out.stdout).get(run) if out.returncode == 0 else None
        return view is not None and view.get("alive") == workers and len(view["workers"]) == workers

    assert wait_for(ready, WAIT_S), seen[-1].stdout + seen[-1].stderr if seen else "no query"
    out = seen[-1]
    views = parse(out.stdout)
    assert set(views) == {run}, out.stdout  # the run id: the run dir's name
    return views[run]


def check_against_run(view: dict, run_dir: Path, envs: int, workers: int) -> None:
    """What status printed agrees with the run directory the learner wrote afterwards."""
    rows = [m for m in read_metrics(run_dir) if "timesteps" in m]
    summary = read_summary(run_dir)
    assert 0 < view["updates"] <= summary["updates"]
    assert 0 < view["timesteps"] <= summary["timesteps"]
    # the update's own metrics line: the same timesteps, to the step
    assert [m["timesteps"] for m in rows if m["update"] == view["updates"]] == [view["timesteps"]]
    assert view["total"] == 10**9 and view["updates_per_s"] > 0
    ret, ts, upd = view["eval"]
    evals = [m for m in rows if m.get("eval_update") == upd]
    assert evals and evals[0]["eval_return"] == pytest.approx(ret, abs=0.006)
    assert [m["timesteps"] for m in rows if m["update"] == upd] == [ts]
    assert view["alive"] == workers
    # every worker process, with its envs, a busy fraction and a rate, reported and was listed
    assert set(view["workers"]) == set(summary["worker_status"]), view["workers"]
    for busy, n_envs, steps_per_s, seen_s in view["workers"].values():
        assert 0.0 <= busy <= 1.0 and n_envs == envs and seen_s >= 0.0
        assert steps_per_s is not None and steps_per_s > 0
    # read-only: the learner never counted the status client as a worker
    assert max(m["workers"] for m in rows) == workers
    # and nothing it sent reached the results path: results too stale for the window are the
    # only rejections a busy machine may cause (workers starved while the learner updates)
    reasons = {k for k, v in summary["rejected_by_reason"].items() if v}
    assert reasons <= {"too_stale"}, summary["rejected_by_reason"]


@pytest.mark.slow
def test_status_of_a_run_with_local_workers_then_watch_and_ctrl_c(tmp_path):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    run_dir = tmp_path / "run"
    learner = spawn(
        cli("dfd-learner", "serve", *TRAIN, "--run-dir", str(run_dir), "--listen", endpoint,
            "--local-workers", "2", "--envs-per-worker", "3"),
        tmp_path / "learner.log",
    )  # fmt: skip
    watch = None
    try:
        assert wait_for(
            lambda: any((m.get("eval_update") or 0) >= 2 for m in _rows(run_dir)), WAIT_S
        ), (tmp_path / "learner.log").read_text()
        view = status_with_all_alive("run", 2, "--connect", endpoint, "--window-s", "20")
        assert (view["env"], view["method"]) == ("InvertedPendulum-v5", "dfd")

        # narrowed to the run, and to a run that does not exist
        only = status("--connect", endpoint, "--run", "run", "--window-s", "20")
        assert only.returncode == 0 and set(parse(only.stdout)) == {"run"}, only.stderr
        none = status("--connect", endpoint, "--run", "other", "--window-s", "1")
        assert none.returncode == 1 and none.stdout == ""
        assert none.stderr.strip().startswith("dfd-learner: no run 'other' found via"), none

        # --watch refreshes until Ctrl-C, then exits 0
        watch = subprocess.Popen(
            cli("dfd-learner", "status", "--connect", endpoint, "--watch", "--every-s", "0.5"),
            stdout=(tmp_path / "watch.log").open("w"),
            stderr=subprocess.STDOUT,
        )
        assert wait_for(lambda: _log(tmp_path, "watch").count("--- ") >= 3, WAIT_S)
        watch.send_signal(signal.SIGINT)
        assert watch.wait(timeout=60) == 0, _log(tmp_path, "watch")
        blocks = _log(tmp_path, "watch").split("--- ")[1:]
        updates = [parse(b.split("\n", 1)[1])["run"]["updates"] for b in blocks]
        assert updates == sorted(updates) and updates[-1] > 0

        # the run goes on past what status saw, so its eval line is written too
        assert wait_for(
            lambda: any(m.get("update", 0) > view["updates"] + 2 for m in _rows(run_dir)), WAIT_S
        )
    finally:
        if watch is not None and watch.poll() is None:
            terminate(watch)
        assert terminate(learner, timeout=60) == 0
    check_against_run(view, run_dir, envs=3, workers=2)


@pytest.mark.slow
def test_status_over_mtls_with_the_shipped_configs(tmp_path):
    """deploy/zenoh/learner-tls.json5 for the learner, worker-tls.json5 for the worker and for
    status (the worker's certificate), as shipped but for file paths."""
    tls_dir = generate_certs(tmp_path / "tls")
    learner_cfg = _with_tls_dir(DEPLOY / "learner-tls.json5", tls_dir, tmp_path / "l.json5")
    client_cfg = _with_tls_dir(DEPLOY / "worker-tls.json5", tls_dir, tmp_path / "w.json5")
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    run_dir = tmp_path / "run"
    learner = spawn(
        cli("dfd-learner", "serve", *TRAIN, "--run-id", "secure", "--run-dir", str(run_dir),
            "--listen", endpoint, "--zenoh-config", str(learner_cfg)),
        tmp_path / "learner.log",
    )  # fmt: skip
    worker = spawn(
        [*worker_cmd(endpoint, "secure", envs=2), "--zenoh-config", str(client_cfg)],
        tmp_path / "worker.log",
    )
    try:
        assert wait_for(
            lambda: any((m.get("eval_update") or 0) >= 2 for m in _rows(run_dir)), WAIT_S
        ), (tmp_path / "worker.log").read_text()
        # plain TCP reaches nothing: the learner accepts TLS only
        plain = status("--connect", f"tcp/127.0.0.1:{port}", "--timeout-s", "2")
        assert plain.returncode == 1 and "dfd-learner: cannot reach" in plain.stderr, plain
        views = {
            "secure": status_with_all_alive(
                "secure", 1, "--connect", endpoint, "--zenoh-config", str(client_cfg),
                "--window-s", "20",
            )
        }  # fmt: skip
        assert wait_for(
            lambda: any(
                m.get("update", 0) > views["secure"]["updates"] + 2 for m in _rows(run_dir)
            ),
            WAIT_S,
        )
    finally:
        assert terminate(learner, timeout=60) == 0
        assert worker.wait(timeout=60) == 0, (tmp_path / "worker.log").read_text()
    check_against_run(views["secure"], run_dir, envs=2, workers=1)


def test_no_run_found_is_exit_1_with_one_line(tmp_path):
    """A Zenoh peer that serves no run: status says so on stderr and exits 1."""
    import zenoh

    from dfd.protocol.zenoh_config import build_config

    port = free_port()
    session = zenoh.open(build_config(listen=(f"tcp/127.0.0.1:{port}",)))
    try:
        t0 = time.monotonic()
        out = status("--connect", f"tcp/127.0.0.1:{port}", "--window-s", "1")
        waited = time.monotonic() - t0
    finally:
        session.close()
    assert out.returncode == 1 and out.stdout == "", out
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("dfd-learner: no run found via tcp/"), lines
    assert waited < WAIT_S  # it returned: no hang


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--connect", "localhost"], "--connect"),
        (["--run", "a/b"], "--run"),
        (["--window-s", "0"], "--window-s"),
        (["--every-s", "-1"], "--every-s"),
        (["--mode", "router"], "--mode"),
        (["--zenoh-config", "/nonexistent.json5"], "--zenoh-config"),
    ],
)
def test_invalid_options_exit_2_with_one_line(args, message):
    out = status(*args)
    assert out.returncode == 2, out
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("dfd-learner: error: ") and message in lines[0]


def _rows(run_dir: Path) -> list[dict]:
    return read_metrics(run_dir) if (run_dir / "metrics.jsonl").exists() else []


def _log(tmp_path: Path, name: str) -> str:
    return (tmp_path / f"{name}.log").read_text()


def _with_tls_dir(src: Path, tls_dir: Path, dst: Path) -> Path:
    dst.write_text(src.read_text().replace("/etc/dfd/tls", str(tls_dir)))
    return dst
