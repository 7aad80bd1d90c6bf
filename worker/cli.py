"""`dfd-worker`: the command line of a worker (thin: parse, validate, hand over to the service)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from dfd.worker.options import WorkerOptionError, WorkerOptions

app = typer.Typer(add_completion=False, help=__doc__)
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


@app.command()
def work(
    connect: Annotated[str, _opt("connect")] = ",".join(_D.connect),
    run_id: Annotated[str, _opt("run_id")] = _D.run_id,
    procs: Annotated[int, _opt("procs")] = _D.procs,
    envs_per_proc: Annotated[int, _opt("envs_per_proc")] = _D.envs_per_proc,
    mode: Annotated[str, _opt("mode")] = _D.mode,
    zenoh_config: Annotated[Path | None, _opt("zenoh_config")] = None,
    host_link: Annotated[str, _opt("host_link")] = _D.host_link,
    seed: Annotated[int | None, _opt("seed")] = None,
    wait_s: Annotated[float, _opt("wait_s")] = _D.wait_s,
    pause_after_s: Annotated[float, _opt("pause_after_s")] = _D.pause_after_s,
    log_level: Annotated[str, _opt("log_level")] = _D.log_level,
) -> None:
    """Run episodes for a dfd learner; one record per episode goes back to it."""
    try:
        opts = WorkerOptions(
            connect=tuple(e.strip() for e in connect.split(",") if e.strip()),
            run_id=run_id,
            procs=procs,
            envs_per_proc=envs_per_proc,
            mode=mode,
            zenoh_config=zenoh_config,
            host_link=host_link,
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
