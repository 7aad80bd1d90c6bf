"""`dfd-learner`: the command line of the learner service.

Thin by design: parse, merge `--config FILE.toml` under the command line and `DFD_*` variables,
build one frozen `LearnerOptions`, validate it (one-line error, exit code 2, before any process is
spawned) and hand it to `service.serve`.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from dfd.learner.options import (
    LearnerOptions,
    OptionError,
    default_sigma,
    option_help,
    parse_batch_size,
    parse_count,
    parse_endpoints,
    parse_int_list,
    parse_reward_shift,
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
    batch_size: Annotated[str, _opt("batch_size")] = str(_D.batch_size),
    batch_per_env: Annotated[float, _opt("batch_per_env")] = _D.batch_per_env,
    batch_min: Annotated[int, _opt("batch_min")] = _D.batch_min,
    sigma: Annotated[float | None, _opt("sigma")] = None,
    reference: Annotated[str, _opt("reference")] = _D.reference,
    reward_shift: Annotated[str, _opt("reward_shift")] = str(_D.reward_shift),
    lr: Annotated[float, _opt("lr")] = _D.lr,
    lr_scale: Annotated[str, _opt("lr_scale")] = _D.lr_scale,
    optimizer: Annotated[str, _opt("optimizer")] = _D.optimizer,
    ars_top_b: Annotated[int, _opt("ars_top_b")] = _D.ars_top_b,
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
    keyframe_every: Annotated[int, _opt("keyframe_every")] = _D.keyframe_every,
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


_SIM_ONLY = ("workers", "speed_spread", "latency_ms", "cost", "calibrate", "max_virtual_s")
"""`simulate`'s own options; every other one of its options is a LearnerOptions field."""


@app.command()
def simulate(
    ctx: typer.Context,
    env: Annotated[str, _opt("env")] = _D.env,
    method: Annotated[str, _opt("method")] = _D.method,
    seed: Annotated[int, _opt("seed")] = _D.seed,
    total_timesteps: Annotated[str, _opt("total_timesteps")] = str(_D.total_timesteps),
    batch_size: Annotated[str, _opt("batch_size")] = str(_D.batch_size),
    batch_per_env: Annotated[float, _opt("batch_per_env")] = _D.batch_per_env,
    batch_min: Annotated[int, _opt("batch_min")] = _D.batch_min,
    sigma: Annotated[float | None, _opt("sigma")] = None,
    reference: Annotated[str, _opt("reference")] = _D.reference,
    reward_shift: Annotated[str, _opt("reward_shift")] = str(_D.reward_shift),
    lr: Annotated[float, _opt("lr")] = _D.lr,
    lr_scale: Annotated[str, _opt("lr_scale")] = _D.lr_scale,
    optimizer: Annotated[str, _opt("optimizer")] = _D.optimizer,
    ars_top_b: Annotated[int, _opt("ars_top_b")] = _D.ars_top_b,
    max_staleness: Annotated[int, _opt("max_staleness")] = _D.max_staleness,
    policy: Annotated[str, _opt("policy")] = _D.policy,
    hidden: Annotated[str, _opt("hidden")] = ",".join(map(str, _D.hidden)),
    init: Annotated[str, _opt("init")] = _D.init,
    eval_episodes: Annotated[int, _opt("eval_episodes")] = _D.eval_episodes,
    eval_every: Annotated[int, _opt("eval_every")] = _D.eval_every,
    run_dir: Annotated[Path | None, _opt("run_dir")] = None,
    noise_size: Annotated[str, _opt("noise_size")] = str(_D.noise_size),
    noise_seed: Annotated[int, _opt("noise_seed")] = _D.noise_seed,
    obs_clip: Annotated[float, _opt("obs_clip")] = _D.obs_clip,
    keyframe_every: Annotated[int, _opt("keyframe_every")] = _D.keyframe_every,
    workers: Annotated[int, typer.Option("--workers", help="Simulated worker processes W.")] = 2,
    envs_per_worker: Annotated[int, _opt("envs_per_worker")] = _D.envs_per_worker,
    speed_spread: Annotated[
        float,
        typer.Option(help="σ of log worker speed (lognormal spread of the workers' step times)."),
    ] = 0.1,
    latency_ms: Annotated[
        float, typer.Option(help="One-way message latency learner ↔ worker, ms.")
    ] = 1.0,
    cost: Annotated[
        Path | None,
        typer.Option(
            help="JSON cost model (step_s_by_k, update_base_s, update_per_result_s), e.g. from "
            "--calibrate; default: measured on this machine before the run."
        ),
    ] = None,
    calibrate: Annotated[
        bool, typer.Option(help="Only measure the cost model on this machine and print it (JSON).")
    ] = False,
    max_virtual_s: Annotated[
        float, typer.Option(help="Stop at this virtual time even if budget remains.")
    ] = float("inf"),
) -> None:
    """Train on a virtual-time cluster: W simulated workers × K envs, the real learner and envs.

    Runs on one core; results reach the learner in the order a cluster with the given step costs,
    worker speed spread and latency would deliver them. Writes the usual run directory, with
    wall_s in virtual seconds (summary.json's "sim" says how long it really took).
    """
    import json

    try:
        values = {k: v for k, v in ctx.params.items() if k not in _SIM_ONLY}
        opts = build_options({**values, "progress": "log"})
        opts.validate()
        opts.check_env()
        if workers < 1:
            raise OptionError(f"--workers must be >= 1, got {workers}")
        if speed_spread < 0 or latency_ms < 0:
            raise OptionError("--speed-spread and --latency-ms must be >= 0")
    except OptionError as exc:
        typer.echo(f"dfd-learner: error: {exc}", err=True)
        raise typer.Exit(2) from None

    from dfd.lab.sim import CostModel, SimOptions
    from dfd.lab.sim import calibrate as measure
    from dfd.lab.sim import simulate as run_sim

    sim = SimOptions(learner=opts, workers=workers, envs_per_worker=envs_per_worker)
    extra = {"latency_s": latency_ms / 1e3, "speed_spread": speed_spread}
    if calibrate:
        typer.echo(json.dumps(measure(sim, ks=(1, 2, 4, 8, 16, 32), **extra).to_dict(), indent=2))
        return
    if cost is not None:
        try:
            model = CostModel.from_file(cost, **extra)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            typer.echo(f"dfd-learner: error: --cost {cost}: {exc}", err=True)
            raise typer.Exit(2) from None
    else:
        model = measure(sim, **extra)
    summary = run_sim(dataclasses.replace(sim, cost=model))
    typer.echo(
        f"{summary['updates']} updates, {summary['timesteps']} timesteps in "
        f"{summary['wall_s']:.1f} virtual s ({summary['sim']['physical_s']:.0f} s real), "
        f"final eval {summary['final_eval_return']}"
    )


def _is_default(ctx: typer.Context, name: str) -> bool:
    """Whether an option kept its default (neither the command line nor a DFD_* variable set it)."""
    src = ctx.get_parameter_source(name)
    return src is None or src.name in ("DEFAULT", "DEFAULT_MAP")


def build_options(values: dict[str, Any]) -> LearnerOptions:
    """Turn raw option values (strings from flags/env/TOML, or typed) into LearnerOptions."""
    v = dict(values)
    conv = {
        "total_timesteps": parse_count,
        "batch_size": parse_batch_size,
        "reward_shift": parse_reward_shift,
        "noise_size": parse_count,
        "hidden": parse_int_list,
        "listen": parse_endpoints,
        "connect": parse_endpoints,
    }
    for key, fn in conv.items():
        if key in v and v[key] is not None:
            v[key] = fn(v[key])
    if v.get("sigma") is None:  # the method's own default: ARS's ν for ars
        v["sigma"] = default_sigma(str(v.get("method", _D.method)))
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
