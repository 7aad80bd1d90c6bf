"""One name for one thing on both command lines, and the former names of dfd-worker's options.

`dfd-worker --workers N --envs-per-worker K` are the names `dfd-learner` uses for the same things
(`--local-workers N` spawns exactly `dfd-worker --workers N`); the former `--procs` and
`--envs-per-proc`, flags and DFD_* variables, still work and are not listed in --help.
"""

from __future__ import annotations

import pytest
import typer
from typer.testing import CliRunner

import dfd.worker.service as worker_service
from dfd.learner import cli as learner_cli
from dfd.worker import cli as worker_cli
from dfd.worker.options import WorkerOptions


@pytest.fixture
def parsed(monkeypatch):
    """Run `dfd-worker ARGS` with ENV up to the service; returns (exit code, options, output)."""
    seen: list[WorkerOptions] = []

    def fake_run(opts: WorkerOptions) -> int:
        seen.append(opts)
        return 0

    monkeypatch.setattr(worker_service, "run", fake_run)
    for name in ("DFD_WORKERS", "DFD_PROCS", "DFD_ENVS_PER_WORKER", "DFD_ENVS_PER_PROC"):
        monkeypatch.delenv(name, raising=False)

    def go(args: list[str], env: dict[str, str] | None = None):
        seen.clear()
        res = CliRunner().invoke(worker_cli.app, args, env=env or {})
        return res.exit_code, (seen[0] if seen else None), res.output

    return go


@pytest.mark.parametrize(
    ("new", "old"),
    [
        (
            (["--workers", "3", "--envs-per-worker", "2"], {}),
            (["--procs", "3", "--envs-per-proc", "2"], {}),
        ),
        (
            ([], {"DFD_WORKERS": "3", "DFD_ENVS_PER_WORKER": "2"}),
            ([], {"DFD_PROCS": "3", "DFD_ENVS_PER_PROC": "2"}),
        ),
    ],
    ids=["flags", "env-vars"],
)
def test_both_spellings_give_the_same_options(parsed, new, old):
    code_new, opts_new, out_new = parsed(*new)
    code_old, opts_old, out_old = parsed(*old)
    assert code_new == 0 and code_old == 0, (out_new, out_old)
    assert (opts_new.workers, opts_new.envs_per_worker) == (3, 2)
    assert opts_new == opts_old


def test_the_command_line_wins_over_variables_whichever_the_name(parsed):
    code, opts, out = parsed(["--envs-per-proc", "2"], {"DFD_ENVS_PER_WORKER": "8"})
    assert code == 0 and opts.envs_per_worker == 2, out
    code, opts, out = parsed(["--envs-per-worker", "2"], {"DFD_ENVS_PER_PROC": "8"})
    assert code == 0 and opts.envs_per_worker == 2, out
    code, opts, out = parsed([], {"DFD_PROCS": "5"})
    assert code == 0 and opts.workers == 5, out
    # unset, both are the default
    code, opts, out = parsed([])
    assert code == 0 and (opts.workers, opts.envs_per_worker) == (0, 0), out


def test_agreeing_names_are_fine_and_disagreeing_ones_a_one_line_error(parsed):
    code, opts, out = parsed(["--workers", "2", "--procs", "2"])
    assert code == 0 and opts.workers == 2, out
    code, opts, out = parsed(["--envs-per-worker", "2", "--envs-per-proc", "4"])
    assert code == 2 and opts is None
    lines = [ln for ln in out.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("dfd-worker: error: --envs-per-worker 2"), out
    assert "--envs-per-proc 4" in lines[0]
    code, opts, out = parsed([], {"DFD_WORKERS": "2", "DFD_PROCS": "3"})
    assert code == 2 and opts is None and "dfd-worker: error: --workers 2" in out, out


def test_a_former_name_is_validated_like_the_new_one(parsed):
    code, opts, out = parsed(["--envs-per-proc", "-1"])
    assert code == 2 and opts is None
    assert "dfd-worker: error: --envs-per-worker must be >= 0" in out, out


def test_former_names_are_hidden_from_help():
    res = CliRunner().invoke(worker_cli.app, ["--help"], env={"COLUMNS": "200"})
    assert res.exit_code == 0, res.output
    for shown in ("--workers", "--envs-per-worker", "DFD_WORKERS", "DFD_ENVS_PER_WORKER"):
        assert shown in res.output, shown
    for hidden in ("--procs", "--envs-per-proc", "DFD_PROCS", "DFD_ENVS_PER_PROC"):
        assert hidden not in res.output, hidden


def _options(app: typer.Typer, *path: str) -> dict:
    """A command's listed options by parameter name (typer's command objects, click-style)."""
    cmd = typer.main.get_command(app)
    for name in path:
        cmd = cmd.commands[name]
    return {p.name: p for p in cmd.params if p.param_type_name == "option" and not p.hidden}


@pytest.mark.parametrize("command", ["serve", "simulate"])
def test_an_option_of_both_commands_has_one_flag_and_one_variable(command):
    learner = _options(learner_cli.app, command)
    worker = _options(worker_cli.app)
    shared = set(learner) & set(worker)
    assert "envs_per_worker" in shared
    for name in shared:
        assert learner[name].opts == worker[name].opts, name
        if learner[name].envvar is not None:
            assert learner[name].envvar == worker[name].envvar, name
    # and what the learner's local workers are called on the worker's side
    assert "--local-workers" in _options(learner_cli.app, "serve")["local_workers"].opts
    assert worker["workers"].opts == ["--workers"]
    assert worker["workers"].envvar == "DFD_WORKERS"
