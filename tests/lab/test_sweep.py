"""`dfd-learner sweep`: its grid, its cell directories, its errors, and a real simulated grid.

The simulated grid runs `dfd-learner sweep --simulate --jobs 2` as a user would (real learner,
real InvertedPendulum-v5 envs, virtual time), then the same command again, which must skip
every finished cell without touching its files. The kill-and-resume test with real Zenoh
learners and workers is tests/integration/test_sweep.py.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from dfd.lab.sweep import SweepOptions, cell_state, cells, parse_values, run_id_of

COST = {"step_s_by_k": {"4": 0.004}, "update_base_s": 0.001, "update_per_result_s": 0.0}
SWEEP = """
out = "{out}"
[grid]
method = ["dfd", "fd"]
seed = [3, 4]
[options]
env = "InvertedPendulum-v5"
total-timesteps = 4000
batch-size = 8
eval-episodes = 2
eval-every = 2
noise-size = 1048576
hidden = [8]
cost = "{cost}"
workers = 2
envs-per-worker = 4
"""


def _sweep(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "dfd.learner", "sweep", *args],
        capture_output=True,
        text=True,
        timeout=900,
        cwd=cwd,
    )


def test_cells_name_env_method_other_options_and_seed_with_seeds_outermost() -> None:
    opts = SweepOptions(
        out=Path("o"),
        grid=(("method", ("dfd", "fd")), ("lr", (0.01, 0.02)), ("seed", (1, 2))),
        fixed=(("env", "Hopper-v5"),),
    )
    got = [str(c.rel) for c in cells(opts)]
    assert got[:4] == [
        "Hopper-v5/dfd/lr=0.01/s1",
        "Hopper-v5/dfd/lr=0.02/s1",
        "Hopper-v5/fd/lr=0.01/s1",
        "Hopper-v5/fd/lr=0.02/s1",
    ]
    assert len(got) == 8 and len(set(got)) == 8 and got[4].endswith("/s2")
    # defaults name the levels nothing set
    assert [str(c.rel) for c in cells(SweepOptions(out=Path("o")))] == ["Hopper-v5/dfd/s0"]
    assert parse_values("seed", "124-126,130") == ("124", "125", "126", "130")
    assert run_id_of(Path("Hopper-v5/dfd/s124")) == "Hopper-v5-dfd-s124"
    long = run_id_of(Path("Hopper-v5/dfd/" + "hidden=256,256,256/" * 5 + "s1"))
    assert len(long) == 64


def test_cell_state_follows_the_run_directory(tmp_path: Path) -> None:
    d = tmp_path / "c"
    assert cell_state(d, can_resume=True) == "new"
    d.mkdir()
    (d / "sweep.log").write_text("x\n")
    assert cell_state(d, can_resume=True) == "new"
    (d / "metrics.jsonl").write_text("")
    assert cell_state(d, can_resume=True) == "restart"
    (d / "checkpoint.npz").write_bytes(b"")
    assert cell_state(d, can_resume=True) == "resume"
    assert cell_state(d, can_resume=False) == "restart"  # a simulation starts over
    (d / "summary.json").write_text(json.dumps({"stop_reason": "SIGTERM"}))
    assert cell_state(d, can_resume=True) == "resume"
    (d / "summary.json").write_text(json.dumps({"stop_reason": "budget"}))
    assert cell_state(d, can_resume=True) == "done"


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--grid", "nosuch=1,2"], "option 'nosuch': no option of serve"),
        (["--set", "run-dir=x"], "option 'run-dir': set by the sweep"),
        (["--method", "dfd,sgd"], "--method must be one of dfd, fd, es, ars, not 'sgd'"),
        (["--grid", "sigma=0.1,-1"], "--sigma must be > 0"),
        (["--set", "sigma=abc"], "cell Hopper-v5/dfd/s1: Invalid value for '--sigma'"),
        (["--env", "NoSuchEnv-v9"], "--env 'NoSuchEnv-v9'"),
        (["--grid", "lr=0.1", "--set", "lr=0.2", "--set", "lr"], "expected NAME=VALUE"),
        (["--set", "local-workers=0"], "needs --local-workers >= 1"),
        (["--jobs", "0"], "jobs must be a whole number >= 1"),
    ],
)
def test_bad_sweeps_are_one_line_errors_before_any_cell_runs(tmp_path, args, message) -> None:
    out = _sweep("--out", str(tmp_path / "o"), "--seed", "1", *args, cwd=tmp_path)
    assert out.returncode == 2, out.stdout + out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("dfd-learner: error: "), out.stderr
    assert message in lines[0]
    assert not (tmp_path / "o").exists()


def test_a_sweep_needs_no_click_package(tmp_path: Path) -> None:
    """typer parses with its own copy of click; `import click` failing (a clean virtualenv has
    no click package) changes nothing: a dry run lists its cells, a bad value is one line."""
    blocked = (
        "import sys, runpy; sys.modules['click'] = None; "
        "sys.argv = ['dfd-learner', *sys.argv[1:]]; "
        "runpy.run_module('dfd.learner', run_name='__main__')"
    )

    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, "-c", blocked, "sweep", "--out", str(tmp_path / "o"), *args],
            capture_output=True,
            text=True,
            timeout=300,
            cwd=tmp_path,
        )

    dry = run("--seed", "1,2", "--method", "dfd,fd", "--dry-run")
    assert dry.returncode == 0, dry.stderr
    assert dry.stdout.count("new") == 4, dry.stdout
    bad = run("--seed", "1", "--set", "sigma=abc")
    assert bad.returncode == 2, bad.stdout + bad.stderr
    lines = bad.stderr.strip().splitlines()
    assert len(lines) == 1, bad.stderr
    assert lines[0].startswith("dfd-learner: error: cell Hopper-v5/dfd/s1: "), bad.stderr


def test_a_sweep_file_that_is_not_toml_or_has_unknown_keys(tmp_path: Path) -> None:
    (tmp_path / "a.toml").write_text("[grid\n")
    (tmp_path / "b.toml").write_text('out = "o"\nseeds = [1]\n')
    for name, message in (("a.toml", "not valid TOML"), ("b.toml", "unknown key 'seeds'")):
        out = _sweep(name, cwd=tmp_path)
        assert out.returncode == 2 and message in out.stderr, out.stderr
    assert _sweep("--seed", "1", cwd=tmp_path).stderr.startswith("dfd-learner: error: no output")


@pytest.mark.slow
def test_a_simulated_grid_runs_every_cell_and_skips_them_the_second_time(tmp_path: Path) -> None:
    (tmp_path / "cost.json").write_text(json.dumps(COST))
    (tmp_path / "sweep.toml").write_text(SWEEP.format(out="out", cost="cost.json"))
    first = _sweep("sweep.toml", "--simulate", "--jobs", "2", cwd=tmp_path)
    assert first.returncode == 0, first.stdout + first.stderr
    names = [f"InvertedPendulum-v5/{m}/s{s}" for s in (3, 4) for m in ("dfd", "fd")]
    for i, name in enumerate(names, 1):
        d = tmp_path / "out" / name
        summary = json.loads((d / "summary.json").read_text())
        assert summary["stop_reason"] == "budget" and summary["timesteps"] >= 4000
        assert (summary["method"], summary["seed"]) == (d.parent.name, int(d.name[1:]))
        assert (d / "metrics.jsonl").stat().st_size > 0 and (d / "config.toml").exists()
        assert f"[{i}/4] start  {name} (new run)" in first.stdout
        done = [x for x in first.stdout.splitlines() if x.startswith(f"[{i}/4] done   {name}:")]
        assert len(done) == 1 and "final eval" in done[0] and " updates in " in done[0], done
    assert first.stdout.rstrip().endswith("sweep: 4 of 4 cells finished")
    stamps = {p: p.stat().st_mtime_ns for p in (tmp_path / "out").rglob("*") if p.is_file()}

    again = _sweep("sweep.toml", "--simulate", cwd=tmp_path)
    assert again.returncode == 0, again.stdout + again.stderr
    assert [x.split(":")[0] for x in again.stdout.splitlines()[:4]] == [
        f"[{i}/4] skip   {name}" for i, name in enumerate(names, 1)
    ]
    assert "start" not in again.stdout
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps

    # the table of the sweep: one row, both methods, two seeds each
    table = subprocess.run(
        [sys.executable, "-m", "dfd.learner", "table", "out", "--final-steps", "2000"],
        capture_output=True, text=True, timeout=300, cwd=tmp_path,
    )  # fmt: skip
    assert table.returncode == 0, table.stderr
    row = [x for x in table.stdout.splitlines() if x.startswith("| InvertedPendulum-v5 |")]
    assert len(row) == 2 and all(x.count("(2)") == 2 for x in row), table.stdout
