"""`dfd-learner sweep`: a grid of training runs (env × method × seed × any option), resumable.

Every cell is one ordinary `dfd-learner serve` run with local workers (or `dfd-learner simulate`
with `simulate`), started as its own process in OUT/<env>/<method>/[<option>=<value>/...]s<seed>,
so each cell is a normal run directory. Its output goes to sweep.log in that directory.

Cells run seeds outermost (a stopped sweep has every configuration at about the same depth), at
most `jobs` at once. Before a cell starts, its directory says what to do:

- summary.json with a normal stop reason (`budget`, `max_virtual_s`): finished, skipped;
- a checkpoint: `serve --resume` continues it (a simulation starts over: the simulator has no
  resume, and the same options give the same run);
- files but no checkpoint: removed, the cell starts over;
- nothing: a new run.

SIGINT or SIGTERM to the sweep stops its running cells like a user would stop `serve` (they write
their checkpoint and summary) and starts no more. A cell process also gets SIGTERM when the sweep
process dies any other way (Linux's parent-death signal), so a sweep killed with SIGKILL leaves
no learner behind, and its cells resume from their checkpoints when the same sweep runs again.
"""

from __future__ import annotations

import ctypes
import itertools
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dfd.lab.runs import CHECKPOINT, NORMAL_STOPS, SUMMARY

LOG = "sweep.log"
RESERVED = frozenset({"run-dir", "run-id", "listen", "resume", "config", "progress", "calibrate"})
"""Options the sweep sets itself for every cell."""
LEVELS = ("env", "method")
"""Options that always name a directory level (with their defaults when not given)."""
_SLUG = re.compile(r"[^A-Za-z0-9._=,+-]+")


class SweepError(ValueError):
    """A sweep description a user must fix; the message names the option or file."""


@dataclass(frozen=True)
class SweepOptions:
    out: Path
    """Directory of the sweep: one run directory per cell under it."""
    grid: tuple[tuple[str, tuple[Any, ...]], ...] = ()
    """Varied options, in order: (option name as a flag without --, its values)."""
    fixed: tuple[tuple[str, Any], ...] = ()
    """Options every cell gets: (option name, value)."""
    jobs: int = 1
    """Cells run at once."""
    simulate: bool = False
    """Run each cell with `dfd-learner simulate` instead of `serve` with local workers."""
    local_workers: int = 2
    """Local worker processes of a serve cell, unless the options give --local-workers."""

    @property
    def command(self) -> str:
        return "simulate" if self.simulate else "serve"


@dataclass(frozen=True)
class Cell:
    index: int
    values: dict[str, Any]
    """Every option the sweep gives the cell (fixed and varied), by option name."""
    rel: Path
    """The run directory, relative to the sweep's OUT."""


def read_sweep_file(path: Path) -> dict[str, Any]:
    """A sweep file: `[grid]` (option → list of values), `[options]` (option → value) and
    optionally `out`, `jobs`, `simulate` at the top."""
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover
        import tomli as tomllib
    try:
        data = tomllib.loads(Path(path).read_text())
    except OSError as exc:
        raise SweepError(f"{path}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SweepError(f"{path}: not valid TOML: {exc}") from None
    unknown = sorted(set(data) - {"grid", "options", "out", "jobs", "simulate"})
    if unknown:
        raise SweepError(f"{path}: unknown key {unknown[0]!r} (grid, options, out, jobs, simulate)")
    for table in ("grid", "options"):
        if not isinstance(data.get(table, {}), dict):
            raise SweepError(f"{path}: {table} must be a table ([{table}])")
    grid = {
        _name(k): tuple(v) if isinstance(v, list) else (v,) for k, v in data.get("grid", {}).items()
    }
    return {
        **data,
        "grid": grid,
        "options": {_name(k): v for k, v in data["options"].items()} if "options" in data else {},
    }


def _name(key: str) -> str:
    return key.strip().replace("_", "-")


def parse_assignment(text: str, *, many: bool) -> tuple[str, Any]:
    """`NAME=VALUE` (or `NAME=V1,V2,...` with many) from the command line."""
    name, eq, value = text.partition("=")
    if not eq or not name.strip():
        raise SweepError(f"{text!r}: expected NAME=VALUE")
    if not many:
        return _name(name), value
    return _name(name), parse_values(_name(name), value)


def parse_values(name: str, text: str) -> tuple[str, ...]:
    """A comma-separated list; for seed, `124-133` is the range 124..133 too."""
    out: list[str] = []
    for item in (v.strip() for v in text.split(",")):
        if not item:
            continue
        lo, dash, hi = item.partition("-")
        if name == "seed" and dash and lo.isdigit() and hi.isdigit():
            if int(hi) < int(lo):
                raise SweepError(f"seed range {item!r} is empty")
            out += [str(v) for v in range(int(lo), int(hi) + 1)]
        else:
            out.append(item)
    if not out:
        raise SweepError(f"{name}: no values in {text!r}")
    return tuple(out)


def sweep_options(
    *,
    file: Path | None,
    out: Path | None,
    grid: Sequence[tuple[str, tuple[Any, ...]]],
    fixed: Sequence[tuple[str, Any]],
    jobs: int | None,
    simulate: bool | None,
) -> SweepOptions:
    """The sweep from a file and the command line; the command line wins, option by option (a
    name it varies or fixes is taken out of the file's grid and options)."""
    data: dict[str, Any] = read_sweep_file(file) if file is not None else {}
    g = dict(data.get("grid", {}))
    f = dict(data.get("options", {}))
    for name, values in grid:
        f.pop(name, None)
        g[name] = values
    for name, value in fixed:
        g.pop(name, None)
        f[name] = value
    out = out if out is not None else data.get("out")
    if out is None:
        raise SweepError('no output directory: give --out (or out = "..." in the sweep file)')
    j = jobs if jobs is not None else data.get("jobs", 1)
    sim = simulate if simulate is not None else data.get("simulate", False)
    if not isinstance(j, int) or isinstance(j, bool) or j < 1:
        raise SweepError(f"jobs must be a whole number >= 1, got {j!r}")
    if not isinstance(sim, bool):
        raise SweepError(f"simulate must be true or false, got {sim!r}")
    return SweepOptions(
        out=Path(out), grid=tuple(g.items()), fixed=tuple(f.items()), jobs=j, simulate=sim
    )


def cells(opts: SweepOptions) -> list[Cell]:
    """The grid's cells: seeds outermost, then env, method and the other varied options."""
    fixed = dict(opts.fixed)
    grid = dict(opts.grid)
    both = sorted(set(fixed) & set(grid))
    if both:
        raise SweepError(f"{', '.join(both)}: given both as varied and as fixed")
    for name, values in grid.items():
        if not values:
            raise SweepError(f"grid {name}: no values")
    from dfd.learner.options import LearnerOptions

    default = {"env": LearnerOptions.env, "method": LearnerOptions.method, "seed": 0}
    first = ["seed", *LEVELS]
    names = [k for k in first if k in grid] + [k for k in grid if k not in first]
    out = []
    for combo in itertools.product(*(grid[k] for k in names)):
        values = {**fixed, **dict(zip(names, combo, strict=True))}
        parts = [_slug(values.get(k, default[k])) for k in LEVELS]
        parts += [f"{k}={_slug(values[k])}" for k, _ in opts.grid if k not in (*LEVELS, "seed")]
        parts.append(f"s{_slug(values.get('seed', default['seed']))}")
        out.append(Cell(len(out) + 1, values, Path(*parts)))
    seen: dict[Path, Cell] = {}
    for c in out:
        if c.rel in seen:
            raise SweepError(f"two cells would share the directory {c.rel}: repeated grid values")
        seen[c.rel] = c
    return out


def _slug(value: Any) -> str:
    text = _flag_value(value)
    return _SLUG.sub("-", text).strip("-") or "-"


def _flag_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return ",".join(map(_flag_value, value))
    return str(value)


def run_id_of(rel: Path) -> str:
    """The cell's run id (Zenoh keys): its path under OUT, within the run id's 64 characters."""
    import hashlib

    text = re.sub(r"[^A-Za-z0-9_-]+", "-", str(rel)).strip("-") or "cell"
    if len(text) <= 64:
        return text
    digest = hashlib.blake2b(text.encode(), digest_size=4).hexdigest()
    return f"{text[:55]}-{digest}"


def cell_args(
    opts: SweepOptions, cell: Cell, run_dir: Path, *, resume: bool, port: int
) -> list[str]:
    """The `dfd-learner` command line of a cell (after `dfd-learner`)."""
    args = [opts.command, "--run-dir", str(run_dir)]
    if not opts.simulate:
        args += ["--run-id", run_id_of(cell.rel), "--listen", f"tcp/127.0.0.1:{port}"]
        args += ["--progress", "log"]
        if "local-workers" not in cell.values:
            args += ["--local-workers", str(opts.local_workers)]
        if resume:
            args.append("--resume")
    for name, value in cell.values.items():
        if isinstance(value, bool):
            args.append(f"--{name}" if value else f"--no-{name}")
        else:
            args += [f"--{name}", _flag_value(value)]
    return args


def _click_exception() -> type[Exception]:
    """The ClickException class of the click that typer parses with: its own copy inside typer
    since 0.22, the click package before. Not `import click`: that package may be absent, or
    another copy whose exceptions typer never raises."""
    import typer

    return next(c for c in typer.BadParameter.__mro__ if c.__name__ == "ClickException")


def validate(opts: SweepOptions, grid_cells: Sequence[Cell]) -> None:
    """Parse every cell's command line as `dfd-learner` would and check its options (and each
    env once), so that a bad value stops the sweep before any cell starts."""
    import typer

    from dfd.learner.cli import _SIM_ONLY, app, build_options
    from dfd.learner.options import OptionError

    command = typer.main.get_command(app).commands[opts.command]  # type: ignore[attr-defined]
    known = {p.name.replace("_", "-") for p in command.params} - RESERVED
    for cell in grid_cells:
        for name in cell.values:
            if name not in known:
                why = "set by the sweep" if name in RESERVED else f"no option of {opts.command}"
                raise SweepError(f"option {name!r}: {why}")
    envs_checked: set[str] = set()
    for cell in grid_cells:
        args = cell_args(opts, cell, Path("run"), resume=False, port=7447)[1:]
        try:
            ctx = command.make_context(opts.command, list(args), resilient_parsing=False)
        except _click_exception() as exc:
            raise SweepError(f"cell {cell.rel}: {exc.format_message()}") from None
        values = {k: v for k, v in ctx.params.items() if k != "config" and k not in _SIM_ONLY}
        if opts.simulate:
            values["progress"] = "log"
        try:
            lo = build_options(values).validate()
            if lo.env not in envs_checked:
                lo.check_env()
                envs_checked.add(lo.env)
        except OptionError as exc:
            raise SweepError(f"cell {cell.rel}: {exc}") from None
        if not opts.simulate and lo.local_workers < 1:
            raise SweepError("a serve cell needs --local-workers >= 1")


def cell_state(run_dir: Path, *, can_resume: bool) -> str:
    """What a cell's directory asks for: done, resume, restart (start over) or new."""
    summary = _summary(run_dir)
    if summary is not None and summary.get("stop_reason") in NORMAL_STOPS:
        return "done"
    if can_resume and (run_dir / CHECKPOINT).is_file():
        return "resume"
    if run_dir.is_dir() and any(p.name != LOG for p in run_dir.iterdir()):
        return "restart"
    return "new"


def _summary(run_dir: Path) -> dict | None:
    try:
        data = json.loads((run_dir / SUMMARY).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _checkpoint_update(run_dir: Path) -> int | None:
    try:
        from dfd.learner.state import StateError, load_state

        return load_state(run_dir / CHECKPOINT).update
    except (OSError, StateError):
        return None


def _fmt_eval(summary: dict | None) -> str:
    value = None if summary is None else summary.get("final_eval_return")
    return "-" if value is None else f"{value:.1f}"


@dataclass
class _Running:
    cell: Cell
    proc: subprocess.Popen
    t0: float


def run_sweep(opts: SweepOptions, *, report: Callable[[str], None], dry_run: bool = False) -> int:
    """Run the sweep's unfinished cells; returns the exit code (0: all finished, 1: a cell
    failed, 130: stopped by a signal)."""
    grid_cells = cells(opts)
    validate(opts, grid_cells)
    n = len(grid_cells)
    todo: list[tuple[Cell, str]] = []
    for cell in grid_cells:
        run_dir = opts.out / cell.rel
        state = cell_state(run_dir, can_resume=not opts.simulate)
        if state == "done":
            report(
                f"[{cell.index}/{n}] skip   {cell.rel}: finished, final eval "
                f"{_fmt_eval(_summary(run_dir))}"
            )
        elif dry_run:
            report(
                f"[{cell.index}/{n}] {state:<6} {cell.rel}: dfd-learner "
                + " ".join(cell_args(opts, cell, run_dir, resume=state == "resume", port=0))
            )
        else:
            todo.append((cell, state))
    if dry_run:
        return 0

    stopping: list[str] = []

    def on_signal(signum: int, _frame: object) -> None:
        if not stopping:
            stopping.append(signal.Signals(signum).name)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    running: list[_Running] = []
    failed = 0
    signalled = False
    try:
        queue = list(todo)
        while queue or running:
            if stopping and not signalled:
                for r in running:
                    r.proc.send_signal(signal.SIGTERM)
                signalled = True
            while queue and not stopping and len(running) < opts.jobs:
                cell, state = queue.pop(0)
                running.append(_start(opts, cell, state, n, report))
            if stopping:
                queue.clear()
            for r in list(running):
                code = r.proc.poll()
                if code is None:
                    continue
                running.remove(r)
                failed += _finish(opts, r, code, n, report, stopped=bool(stopping))
            time.sleep(0.1)
    finally:
        for r in running:  # only reached by an exception of the sweep itself
            r.proc.send_signal(signal.SIGTERM)
            r.proc.wait()
        for s, h in old.items():
            signal.signal(s, h)
    done = sum(
        1
        for c in grid_cells
        if cell_state(opts.out / c.rel, can_resume=not opts.simulate) == "done"
    )
    report(
        f"sweep: {done} of {n} cells finished"
        + (f", {failed} failed" if failed else "")
        + (f"; stopped by {stopping[0]}: run the same sweep again to continue" if stopping else "")
    )
    if stopping:
        return 130
    return 1 if failed or done < n else 0


def _start(
    opts: SweepOptions, cell: Cell, state: str, n: int, report: Callable[[str], None]
) -> _Running:
    run_dir = opts.out / cell.rel
    if state == "restart":
        for p in run_dir.iterdir():
            if p.is_file() and p.name != LOG:
                p.unlink()
    run_dir.mkdir(parents=True, exist_ok=True)
    how = {"new": "new run", "restart": "starting over", "resume": "resuming"}[state]
    if state == "resume":
        how += f" from update {_checkpoint_update(run_dir)}"
    report(f"[{cell.index}/{n}] start  {cell.rel} ({how})")
    args = cell_args(opts, cell, run_dir, resume=state == "resume", port=_free_port())
    cmd = [sys.executable, "-m", "dfd.lab.sweep", "--parent", str(os.getpid()), *args]
    with open(run_dir / LOG, "a") as log:
        log.write(f"# dfd-learner {' '.join(args)}\n")
        log.flush()
        proc = subprocess.Popen(
            cmd,
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,  # a terminal's ^C reaches the sweep, which stops its cells
        )
    return _Running(cell, proc, time.monotonic())


def _finish(
    opts: SweepOptions, r: _Running, code: int, n: int, report: Callable[[str], None], stopped: bool
) -> int:
    """Report a cell that exited; 1 when it failed."""
    run_dir = opts.out / r.cell.rel
    took = time.monotonic() - r.t0
    summary = _summary(run_dir)
    tag = f"[{r.cell.index}/{n}]"
    if code == 0 and summary is not None and summary.get("stop_reason") in NORMAL_STOPS:
        report(
            f"{tag} done   {r.cell.rel}: final eval {_fmt_eval(summary)}, "
            f"{summary.get('timesteps', 0):,} timesteps, {summary.get('updates', 0)} updates "
            f"in {took:.0f} s"
        )
        return 0
    if stopped:
        then = "starts over" if opts.simulate else "resumes"
        report(f"{tag} stopped {r.cell.rel} after {took:.0f} s ({then} when the sweep runs again)")
        return 0
    report(f"{tag} failed {r.cell.rel}: exit {code} after {took:.0f} s (see {run_dir / LOG})")
    return 1


# ---------------------------------------------------------------------- a cell's process


def _die_with_parent(parent: int) -> None:
    """SIGTERM this process when the sweep's process dies (Linux prctl PR_SET_PDEATHSIG)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: the sweep's own signal handling remains
        return
    if os.getppid() != parent:  # the sweep died before the line above
        sys.exit(1)


def _cell_main(argv: list[str]) -> None:
    if len(argv) < 2 or argv[0] != "--parent":
        sys.exit("usage: python -m dfd.lab.sweep --parent PID serve|simulate OPTIONS...")
    _die_with_parent(int(argv[1]))
    from dfd.learner.cli import app

    app(argv[2:], prog_name="dfd-learner")


if __name__ == "__main__":
    _cell_main(sys.argv[1:])
