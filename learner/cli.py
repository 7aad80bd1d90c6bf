"""`dfd-learner`: the command line of the learner service.

Thin by design: parse, merge `--config FILE.toml` under the command line and `DFD_*` variables,
build one frozen `LearnerOptions`, validate it (one-line error, exit code 2, before any process is
spawned) and hand it to `service.serve`.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from dfd.learner.options import (
    LearnerOptions,
    OptionError,
    option_help,
    parse_count,
    parse_endpoints,
    parse_int_list,
)

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="dfd learner: holds θ, publishes it over Zenoh and updates it from workers' results.",
)
_HELP = option_help()


@app.callback()
def _root() -> None:
    """dfd learner: holds θ, publishes it over Zenoh and updates it from workers' results."""


def _opt(name: str, **kw: Any) -> Any:
    flag = "--" + name.replace("_", "-")
    return typer.Option(flag, help=_HELP[name], envvar="DFD_" + name.upper(), **kw)


_D = LearnerOptions()


@app.command()
def serve(
    ctx: typer.Context,
    env: Annotated[str, _opt("env")] = _D.env,
    method: Annotated[str, _opt("method")] = _D.method,
    seed: Annotated[int, _opt("seed")] = _D.seed,
    total_timesteps: Annotated[str, _opt("total_timesteps")] = str(_D.total_timesteps),
    batch_size: Annotated[int, _opt("batch_size")] = _D.batch_size,
    sigma: Annotated[float, _opt("sigma")] = _D.sigma,
    reference: Annotated[str, _opt("reference")] = _D.reference,
    lr: Annotated[float, _opt("lr")] = _D.lr,
    optimizer: Annotated[str, _opt("optimizer")] = _D.optimizer,
    max_staleness: Annotated[int, _opt("max_staleness")] = _D.max_staleness,
    policy: Annotated[str, _opt("policy")] = _D.policy,
    hidden: Annotated[str, _opt("hidden")] = ",".join(map(str, _D.hidden)),
    init: Annotated[str, _opt("init")] = _D.init,
    eval_episodes: Annotated[int, _opt("eval_episodes")] = _D.eval_episodes,
    eval_every: Annotated[int, _opt("eval_every")] = _D.eval_every,
    run_id: Annotated[str, _opt("run_id")] = _D.run_id,
    run_dir: Annotated[Path | None, _opt("run_dir")] = None,
    listen: Annotated[str, _opt("listen")] = ",".join(_D.listen),
    connect: Annotated[str, _opt("connect")] = "",
    mode: Annotated[str, _opt("mode")] = _D.mode,
    multicast: Annotated[bool, _opt("multicast")] = _D.multicast,
    local_workers: Annotated[int, _opt("local_workers")] = _D.local_workers,
    envs_per_worker: Annotated[int, _opt("envs_per_worker")] = _D.envs_per_worker,
    resume: Annotated[bool, _opt("resume")] = _D.resume,
    zenoh_config: Annotated[Path | None, _opt("zenoh_config")] = None,
    noise_size: Annotated[str, _opt("noise_size")] = str(_D.noise_size),
    noise_seed: Annotated[int, _opt("noise_seed")] = _D.noise_seed,
    checkpoint_every: Annotated[int, _opt("checkpoint_every")] = _D.checkpoint_every,
    obs_clip: Annotated[float, _opt("obs_clip")] = _D.obs_clip,
    progress: Annotated[str, _opt("progress")] = _D.progress,
    config: Annotated[
        Path | None,
        typer.Option(
            "--config",
            help="TOML file with any of these options (names as flags, without --); "
            "the command line and DFD_* variables win.",
            envvar="DFD_CONFIG",
        ),
    ] = None,
) -> None:
    """Run the learner: train a policy with workers that connect over Zenoh."""
    values = {k: v for k, v in ctx.params.items() if k != "config"}
    try:
        if config is not None:
            from_file = _read_config(config)
            for key, value in from_file.items():
                if _is_default(ctx, key):
                    values[key] = value
        if values.get("zenoh_config") and _is_default(ctx, "listen"):
            values["listen"] = ""  # the config file's endpoints, unless --listen is given
        opts = build_options(values)
        opts.validate()
        opts.check_env()
    except OptionError as exc:
        typer.echo(f"dfd-learner: error: {exc}", err=True)
        raise typer.Exit(2) from None

    from dfd.learner.service import serve as run_service

    raise typer.Exit(run_service(opts))


def _is_default(ctx: typer.Context, name: str) -> bool:
    """Whether an option kept its default (neither the command line nor a DFD_* variable set it)."""
    src = ctx.get_parameter_source(name)
    return src is None or src.name in ("DEFAULT", "DEFAULT_MAP")


def build_options(values: dict[str, Any]) -> LearnerOptions:
    """Turn raw option values (strings from flags/env/TOML, or typed) into LearnerOptions."""
    v = dict(values)
    conv = {
        "total_timesteps": parse_count,
        "noise_size": parse_count,
        "hidden": parse_int_list,
        "listen": parse_endpoints,
        "connect": parse_endpoints,
    }
    for key, fn in conv.items():
        if key in v and v[key] is not None:
            v[key] = fn(v[key])
    for key in ("run_dir", "zenoh_config"):
        if v.get(key) in ("", None):
            v[key] = None
        else:
            v[key] = Path(v[key])
    return LearnerOptions(**v)


def _read_config(path: Path) -> dict[str, Any]:
    try:
        data = tomllib.loads(Path(path).read_text())
    except OSError as exc:
        raise OptionError(f"--config {path}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise OptionError(f"--config {path}: not valid TOML: {exc}") from None
    known = set(_HELP)
    out: dict[str, Any] = {}
    for raw_key, value in data.items():
        key = raw_key.replace("-", "_")
        if key not in known or key == "started_at":
            raise OptionError(f"--config {path}: unknown option {raw_key!r}")
        out[key] = value
    return out


def main() -> None:
    app()


if __name__ == "__main__":
    main()
