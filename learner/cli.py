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

from dfd.learner.figures import fmt_count, fmt_sig
from dfd.learner.options import (
    LearnerOptions,
    OptionError,
    PlayOptions,
    StatusOptions,
    default_sigma,
    option_help,
    parse_batch_size,
    parse_count,
    parse_endpoints,
    parse_int_list,
    parse_lookahead,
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
    batch_order: Annotated[str, _opt("batch_order")] = _D.batch_order,
    behind_batches: Annotated[int, _opt("behind_batches")] = _D.behind_batches,
    sigma: Annotated[float | None, _opt("sigma")] = None,
    reference: Annotated[str, _opt("reference")] = _D.reference,
    reward_shift: Annotated[str, _opt("reward_shift")] = str(_D.reward_shift),
    delayed_direction: Annotated[str, _opt("delayed_direction")] = _D.delayed_direction,
    cohort_scale: Annotated[str, _opt("cohort_scale")] = _D.cohort_scale,
    running_scale: Annotated[str, _opt("running_scale")] = _D.running_scale,
    lr: Annotated[float, _opt("lr")] = _D.lr,
    lr_scale: Annotated[str, _opt("lr_scale")] = _D.lr_scale,
    lr_warmup: Annotated[int, _opt("lr_warmup")] = _D.lr_warmup,
    adam_beta1: Annotated[float, _opt("adam_beta1")] = _D.adam_beta1,
    lookahead: Annotated[str, _opt("lookahead")] = str(_D.lookahead),
    optimizer: Annotated[str, _opt("optimizer")] = _D.optimizer,
    ars_top_b: Annotated[int, _opt("ars_top_b")] = _D.ars_top_b,
    max_staleness: Annotated[int, _opt("max_staleness")] = _D.max_staleness,
    study_delay: Annotated[int, _opt("study_delay")] = _D.study_delay,
    study_delayed_fraction: Annotated[
        float, _opt("study_delayed_fraction")
    ] = _D.study_delayed_fraction,
    split_diagnostics: Annotated[bool, _opt("split_diagnostics")] = _D.split_diagnostics,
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
    theta_delta: Annotated[str, _opt("theta_delta")] = _D.theta_delta,
    progress: Annotated[str, _opt("progress")] = _D.progress,
    tensorboard: Annotated[Path | None, _opt("tensorboard")] = None,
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


_SIM_ONLY = (
    "workers",
    "speed_spread",
    "latency_ms",
    "relay_ms",
    "results_every_ms",
    "workers_per_host",
    "cost",
    "calibrate",
    "max_virtual_s",
    "start_from",
)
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
    batch_order: Annotated[str, _opt("batch_order")] = _D.batch_order,
    behind_batches: Annotated[int, _opt("behind_batches")] = _D.behind_batches,
    sigma: Annotated[float | None, _opt("sigma")] = None,
    reference: Annotated[str, _opt("reference")] = _D.reference,
    reward_shift: Annotated[str, _opt("reward_shift")] = str(_D.reward_shift),
    delayed_direction: Annotated[str, _opt("delayed_direction")] = _D.delayed_direction,
    cohort_scale: Annotated[str, _opt("cohort_scale")] = _D.cohort_scale,
    running_scale: Annotated[str, _opt("running_scale")] = _D.running_scale,
    lr: Annotated[float, _opt("lr")] = _D.lr,
    lr_scale: Annotated[str, _opt("lr_scale")] = _D.lr_scale,
    lr_warmup: Annotated[int, _opt("lr_warmup")] = _D.lr_warmup,
    adam_beta1: Annotated[float, _opt("adam_beta1")] = _D.adam_beta1,
    lookahead: Annotated[str, _opt("lookahead")] = str(_D.lookahead),
    optimizer: Annotated[str, _opt("optimizer")] = _D.optimizer,
    ars_top_b: Annotated[int, _opt("ars_top_b")] = _D.ars_top_b,
    max_staleness: Annotated[int, _opt("max_staleness")] = _D.max_staleness,
    study_delay: Annotated[int, _opt("study_delay")] = _D.study_delay,
    study_delayed_fraction: Annotated[
        float, _opt("study_delayed_fraction")
    ] = _D.study_delayed_fraction,
    split_diagnostics: Annotated[bool, _opt("split_diagnostics")] = _D.split_diagnostics,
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
    theta_delta: Annotated[str, _opt("theta_delta")] = _D.theta_delta,
    tensorboard: Annotated[Path | None, _opt("tensorboard")] = None,
    progress: Annotated[str, _opt("progress")] = _D.progress,
    workers: Annotated[int, typer.Option("--workers", help="Simulated worker processes W.")] = 2,
    envs_per_worker: Annotated[int, _opt("envs_per_worker")] = _D.envs_per_worker,
    speed_spread: Annotated[
        float,
        typer.Option(help="σ of log worker speed (lognormal spread of the workers' step times)."),
    ] = 0.1,
    latency_ms: Annotated[
        float, typer.Option(help="One-way message latency learner ↔ worker, ms.")
    ] = 1.0,
    workers_per_host: Annotated[
        int,
        typer.Option(
            help="Simulated workers whose results leave in one message, as a relay on their "
            "host would send them (1: each worker sends its own)."
        ),
    ] = 1,
    relay_ms: Annotated[
        float,
        typer.Option(
            help="With --workers-per-host, the host relay's interval (dfd-worker --relay-ms), ms."
        ),
    ] = 1.0,
    results_every_ms: Annotated[
        float,
        typer.Option(
            help="The least time between two results messages of a simulated worker, ms, on top "
            "of the worker's own rule (0: its rule alone)."
        ),
    ] = 0.0,
    cost: Annotated[
        Path | None,
        typer.Option(
            help="JSON cost model (step_s_by_k, update_base_s, update_per_result_s, "
            "ingest_per_message_s, ingest_per_result_s, ingest_per_sender_s), e.g. from "
            "--calibrate; default: "
            "measured on this machine before the run."
        ),
    ] = None,
    calibrate: Annotated[
        bool, typer.Option(help="Only measure the cost model on this machine and print it (JSON).")
    ] = False,
    max_virtual_s: Annotated[
        float, typer.Option(help="Stop at this virtual time even if budget remains.")
    ] = float("inf"),
    start_from: Annotated[
        Path | None,
        typer.Option(
            help="Continue from this checkpoint (a run directory's checkpoint.npz): its θ, "
            "optimizer, normalizer and budget spent, on this cluster of fresh workers."
        ),
    ] = None,
) -> None:
    """Train on a virtual-time cluster: W simulated workers × K envs, the real learner and envs.

    Runs on one core; results reach the learner in the order a cluster with the given step costs,
    worker speed spread and latency would deliver them. Writes the usual run directory, with
    wall_s in virtual seconds (summary.json's "sim" says how long it really took).
    """
    import json

    try:
        values = {k: v for k, v in ctx.params.items() if k not in _SIM_ONLY}
        opts = build_options(values)
        opts.validate()
        opts.check_env()
        if workers < 1:
            raise OptionError(f"--workers must be >= 1, got {workers}")
        if workers_per_host < 1:
            raise OptionError(f"--workers-per-host must be >= 1, got {workers_per_host}")
        if not relay_ms > 0:
            raise OptionError(f"--relay-ms must be > 0, got {relay_ms}")
        if speed_spread < 0 or latency_ms < 0 or results_every_ms < 0:
            raise OptionError("--speed-spread, --latency-ms and --results-every-ms must be >= 0")
    except OptionError as exc:
        typer.echo(f"dfd-learner: error: {exc}", err=True)
        raise typer.Exit(2) from None

    from dfd.lab.sim import CostModel, SimOptions
    from dfd.lab.sim import calibrate as measure
    from dfd.lab.sim import simulate as run_sim

    sim = SimOptions(
        learner=opts,
        workers=workers,
        envs_per_worker=envs_per_worker,
        results_every_s=results_every_ms / 1e3,
        workers_per_host=workers_per_host,
        relay_every_s=relay_ms / 1e3,
        start_from=start_from,
    )
    if start_from is not None and not start_from.is_file():
        typer.echo(f"dfd-learner: error: --start-from {start_from}: no such file", err=True)
        raise typer.Exit(2)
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
    from dfd.learner.service import describe_final_eval, log_final_eval
    from dfd.learner.state import StateError

    try:
        summary = run_sim(dataclasses.replace(sim, cost=model))
    except StateError as exc:
        typer.echo(f"dfd-learner: error: --start-from {start_from}: {exc}", err=True)
        raise typer.Exit(2) from None
    log_final_eval(summary)
    typer.echo(
        f"{fmt_count(summary['updates'])} updates, {fmt_count(summary['timesteps'])} timesteps "
        f"in {fmt_sig(summary['wall_s'])} virtual s ({fmt_sig(summary['sim']['physical_s'])} s "
        f"real), final eval {describe_final_eval(summary)}"
    )
    if opts.tensorboard is not None:
        typer.echo(
            f"TensorBoard scalars in {opts.resolved_tensorboard_dir} "
            f"(view: tensorboard --logdir {opts.tensorboard})"
        )


_SHELP = option_help(StatusOptions)
_S = StatusOptions()


def _sopt(name: str, flag: str | None = None, **kw: Any) -> Any:
    flag = flag or "--" + name.replace("_", "-")
    return typer.Option(flag, help=_SHELP[name], envvar="DFD_" + name.upper(), **kw)


@app.command()
def status(
    connect: Annotated[str, _sopt("connect")] = ",".join(_S.connect),
    run: Annotated[str, _sopt("run", metavar="RUN_ID")] = _S.run,
    watch: Annotated[bool, _sopt("watch", "--watch/--no-watch")] = _S.watch,
    every_s: Annotated[float, _sopt("every_s")] = _S.every_s,
    window_s: Annotated[float, _sopt("window_s")] = _S.window_s,
    timeout_s: Annotated[float, _sopt("timeout_s")] = _S.timeout_s,
    mode: Annotated[str, _sopt("mode")] = _S.mode,
    zenoh_config: Annotated[Path | None, _sopt("zenoh_config")] = None,
) -> None:
    """Show the runs a Zenoh node reaches: each learner's progress and each worker's figures.

    Read-only: puts nothing, serves nothing. Exit code 0 when a run was shown (or on Ctrl-C
    with --watch), 1 when none was found or nothing could be reached, 2 for invalid options.
    """
    try:
        opts = StatusOptions(
            connect=parse_endpoints(connect),
            run=run.strip(),
            watch=watch,
            every_s=every_s,
            window_s=window_s,
            timeout_s=timeout_s,
            mode=mode,
            zenoh_config=zenoh_config,
        ).validate()
    except OptionError as exc:
        typer.echo(f"dfd-learner: error: {exc}", err=True)
        raise typer.Exit(2) from None

    from dfd.learner.status_client import run_status

    raise typer.Exit(run_status(opts=opts))


_PLAY_HELP = option_help(PlayOptions)
_P = PlayOptions()


def _play_opt(name: str, **kw: Any) -> Any:
    return typer.Option("--" + name.replace("_", "-"), help=_PLAY_HELP[name], **kw)


@app.command()
def play(
    source: Annotated[
        Path, typer.Argument(help=_PLAY_HELP["source"], metavar="RUN_DIR|CHECKPOINT")
    ],
    episodes: Annotated[int, _play_opt("episodes")] = _P.episodes,
    seed: Annotated[int, _play_opt("seed")] = _P.seed,
    max_steps: Annotated[int, _play_opt("max_steps")] = _P.max_steps,
    video: Annotated[Path | None, _play_opt("video")] = None,
    fps: Annotated[float, _play_opt("fps")] = _P.fps,
    width: Annotated[int, _play_opt("width")] = _P.width,
    height: Annotated[int, _play_opt("height")] = _P.height,
) -> None:
    """Run a run's policy (mean action, its observation statistics) and print each episode.

    One line per episode with its return and length, then their mean; --video records them.
    """
    try:
        opts = PlayOptions(
            source=source,
            episodes=episodes,
            seed=seed,
            max_steps=max_steps,
            video=video,
            fps=fps,
            width=width,
            height=height,
        ).validate()
    except OptionError as exc:
        typer.echo(f"dfd-learner: error: {exc}", err=True)
        raise typer.Exit(2) from None

    from dfd.lab.play import PlayError
    from dfd.lab.play import play as run_play

    try:
        run_play(opts, echo=typer.echo)
    except PlayError as exc:
        typer.echo(f"dfd-learner: error: {exc}", err=True)
        raise typer.Exit(2) from None


@app.command()
def sweep(
    file: Annotated[
        Path | None,
        typer.Argument(
            help="TOML file: \\[grid] (option = list of values), \\[options] (option = value), "
            "optionally out, jobs, simulate; the command line wins."
        ),
    ] = None,
    out: Annotated[
        Path | None, typer.Option(help="Sweep directory: OUT/<env>/<method>/.../s<seed> per cell.")
    ] = None,
    env: Annotated[str | None, typer.Option(help="Envs to vary, comma separated.")] = None,
    method: Annotated[
        str | None, typer.Option(help="Methods to vary, comma separated (dfd,fd,es).")
    ] = None,
    seed: Annotated[
        str | None, typer.Option(help="Seeds to vary, comma separated; 124-133 is a range.")
    ] = None,
    grid: Annotated[
        list[str] | None,
        typer.Option(
            "--grid", help="Vary any option: NAME=V1,V2,... (repeatable; NAME as its flag)."
        ),
    ] = None,
    set_: Annotated[
        list[str] | None,
        typer.Option("--set", help="Fix an option for every cell: NAME=VALUE (repeatable)."),
    ] = None,
    jobs: Annotated[int | None, typer.Option(help="Cells run at once (default 1).")] = None,
    simulate: Annotated[
        bool | None,
        typer.Option(
            "--simulate/--serve",
            help="Run cells with `simulate` (virtual time) instead of `serve` with 2 local "
            "workers (default --serve; --set local-workers=N).",
        ),
    ] = None,
    dry_run: Annotated[
        bool, typer.Option(help="Print each cell's state and command line; run nothing.")
    ] = False,
) -> None:
    """Run a grid of training runs (env × method × seed × options), a run directory per cell.

    Finished cells are skipped and interrupted ones resume from their checkpoints, so the same
    command continues a stopped sweep.
    """
    from dfd.lab.sweep import SweepError, parse_assignment, parse_values, run_sweep, sweep_options

    try:
        given = (("env", env), ("method", method), ("seed", seed))
        varied = [(k, parse_values(k, v)) for k, v in given if v is not None]
        varied += [parse_assignment(g, many=True) for g in grid or []]
        fixed = [parse_assignment(x, many=False) for x in set_ or []]
        opts = sweep_options(
            file=file, out=out, grid=varied, fixed=fixed, jobs=jobs, simulate=simulate
        )
        code = run_sweep(opts, report=lambda line: typer.echo(line, err=False), dry_run=dry_run)
    except SweepError as exc:
        typer.echo(f"dfd-learner: error: {exc}", err=True)
        raise typer.Exit(2) from None
    raise typer.Exit(code)


_RUN_DIRS = typer.Argument(
    help="Run directories, or directories holding them (e.g. a sweep's OUT).", show_default=False
)


@app.command()
def table(
    runs: Annotated[list[Path], _RUN_DIRS],
    final_steps: Annotated[
        str, typer.Option(help="Table 1 averages the evaluations of the final this many timesteps.")
    ] = "1e6",
) -> None:
    """Print the paper's Table 1 (final evaluation return) and Table 2 (updates) as Markdown."""
    from dfd.lab.report import tables
    from dfd.lab.runs import RunError, find_runs

    try:
        window = parse_count(final_steps)
        typer.echo(tables(find_runs(runs), final_steps=window), nl=False)
    except (RunError, OptionError) as exc:
        typer.echo(f"dfd-learner: error: {exc}", err=True)
        raise typer.Exit(2) from None


@app.command()
def plot(
    runs: Annotated[list[Path], _RUN_DIRS],
    out: Annotated[
        Path, typer.Option(help="File stem: writes STEM.png and STEM.svg.", show_default=False)
    ],
    first_steps: Annotated[
        str, typer.Option(help="Score 0 per env: the lowest run average over the first this many.")
    ] = "1e6",
    final_steps: Annotated[
        str, typer.Option(help="Score 1 per env: the highest run average over the final this many.")
    ] = "1e6",
    points: Annotated[int, typer.Option(help="Points per curve (timesteps grid).")] = 100,
    reps: Annotated[int, typer.Option(help="Bootstrap replications per interval.")] = 2000,
) -> None:
    """Draw the paper's Fig. 1 and the raw return curves as PNG and SVG (the plots extra).

    Fig. 1: per env and aggregated, the IQM over seeds of min-max normalized scores with 95%
    stratified bootstrap confidence intervals (rliable).
    """
    missing = [m for m in ("matplotlib", "rliable") if not _importable(m)]
    if missing:
        typer.echo(
            f"dfd-learner: error: plot needs {' and '.join(missing)}: "
            "pip install 'dfd[plots]' (the plots extra)",
            err=True,
        )
        raise typer.Exit(2)
    from dfd.lab.report import plot as draw
    from dfd.lab.runs import RunError, find_runs

    try:
        if points < 2 or reps < 1:
            raise OptionError("--points must be >= 2 and --reps >= 1")
        paths = draw(
            find_runs(runs),
            out,
            first_steps=parse_count(first_steps),
            final_steps=parse_count(final_steps),
            points=points,
            reps=reps,
        )
    except (RunError, OptionError, ValueError) as exc:
        typer.echo(f"dfd-learner: error: {exc}", err=True)
        raise typer.Exit(2) from None
    for p in paths:
        typer.echo(f"wrote {p} ({p.stat().st_size:,} bytes)")


def _importable(module: str) -> bool:
    try:
        __import__(module)
    except ImportError:
        return False
    return True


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
        "lookahead": parse_lookahead,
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
    for key in ("run_dir", "zenoh_config", "tensorboard"):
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
