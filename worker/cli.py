"""`dfd-worker`: the command line of a worker (thin: parse, validate, hand over to the service).

Options share their names with `dfd-learner`'s where they mean the same thing (`--envs-per-worker`,
and `--workers` here for what the learner spawns with `--local-workers`). The names they had
before, `--procs` and `--envs-per-proc` (`DFD_PROCS`, `DFD_ENVS_PER_PROC`), are still accepted but
not listed in `--help`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from dfd.worker.options import WorkerOptionError, WorkerOptions

app = typer.Typer(
    add_completion=False,
    help="Run episodes for a dfd learner; one record per episode goes back to it.",
)
_D = WorkerOptions()


def _doc(name: str) -> str:
    import ast
    import inspect

    tree = ast.parse(inspect.getsource(WorkerOptions))
    body = tree.body[0].body  # type: ignore[attr-defined]
    for node, nxt in zip(body, body[1:], strict=False):
        if isinstance(node, ast.AnnAssign) and getattr(node.target, "id", None) == name:
            return nxt.value.value  # type: ignore[attr-defined]
    raise KeyError(name)


def _opt(name: str, **kw: Any) -> Any:
    return typer.Option(
        "--" + name.replace("_", "-"), help=_doc(name), envvar="DFD_" + name.upper(), **kw
    )


FORMER_NAMES = {"workers": "procs", "envs_per_worker": "envs_per_proc"}
"""Option → the name it had before; that flag and its DFD_* variable still work, hidden."""


def _former(name: str) -> Any:
    new = FORMER_NAMES[name]
    return typer.Option(
        "--" + new.replace("_", "-"),
        help=f"Former name of --{name.replace('_', '-')}.",
        envvar="DFD_" + new.upper(),
        hidden=True,
        show_default=False,
    )


_RANK = {"COMMANDLINE": 3, "ENVIRONMENT": 2, "DEFAULT_MAP": 1, "DEFAULT": 0}
"""Where a value came from (click's ParameterSource names), what wins first."""


def _rank(ctx: typer.Context, name: str) -> int:
    src = ctx.get_parameter_source(name)
    return 0 if src is None else _RANK.get(src.name, 0)


def _resolve_former(ctx: typer.Context, name: str, value: Any, former_value: Any) -> Any:
    """The value of option `name` given under its name or its former one: the command line over
    DFD_* variables over the default, as for any option; both at the same level must agree."""
    if former_value is None:
        return value
    former = FORMER_NAMES[name]
    rank, former_rank = _rank(ctx, name), _rank(ctx, former)
    if former_rank > rank:
        return former_value
    if former_rank == rank and former_value != value:
        how = "on the command line" if rank == 3 else "as DFD_* variables"
        raise WorkerOptionError(
            f"--{name.replace('_', '-')} {value} and --{former.replace('_', '-')} "
            f"{former_value} (its former name) disagree {how}"
        )
    return value


@app.command()
def work(
    ctx: typer.Context,
    connect: Annotated[str, _opt("connect")] = ",".join(_D.connect),
    run_id: Annotated[str, _opt("run_id")] = _D.run_id,
    workers: Annotated[int, _opt("workers")] = _D.workers,
    envs_per_worker: Annotated[int, _opt("envs_per_worker")] = _D.envs_per_worker,
    mode: Annotated[str, _opt("mode")] = _D.mode,
    zenoh_config: Annotated[Path | None, _opt("zenoh_config")] = None,
    host_link: Annotated[str, _opt("host_link")] = _D.host_link,
    relay_ms: Annotated[float, _opt("relay_ms")] = _D.relay_ms,
    seed: Annotated[int | None, _opt("seed")] = None,
    wait_s: Annotated[float, _opt("wait_s")] = _D.wait_s,
    pause_after_s: Annotated[float, _opt("pause_after_s")] = _D.pause_after_s,
    log_level: Annotated[str, _opt("log_level")] = _D.log_level,
    procs: Annotated[int | None, _former("workers")] = None,
    envs_per_proc: Annotated[int | None, _former("envs_per_worker")] = None,
) -> None:
    """Run episodes for a dfd learner; one record per episode goes back to it."""
    try:
        opts = WorkerOptions(
            connect=tuple(e.strip() for e in connect.split(",") if e.strip()),
            run_id=run_id,
            workers=_resolve_former(ctx, "workers", workers, procs),
            envs_per_worker=_resolve_former(ctx, "envs_per_worker", envs_per_worker, envs_per_proc),
            mode=mode,
            zenoh_config=zenoh_config,
            host_link=host_link,
            relay_ms=relay_ms,
            seed=seed,
            wait_s=wait_s,
            pause_after_s=pause_after_s,
            log_level=log_level,
        ).validate()
    except WorkerOptionError as exc:
        typer.echo(f"dfd-worker: error: {exc}", err=True)
        raise typer.Exit(2) from None
    from dfd.worker.service import run

    raise typer.Exit(run(opts))


def main() -> None:
    app()


if __name__ == "__main__":
    main()
