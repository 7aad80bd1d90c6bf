"""Real training runs over a grid of configurations × seeds, one after another, and their table.

    python bench/real_grid.py --out runs/grid --env Hopper-v5 --timesteps 3e6 \
        --config base= --config k4="--envs-per-worker 4" --seeds 124,125,126

Each cell is `dfd-learner serve --local-workers W` (the one-command default plus the config's extra
options) in OUT/<config>/s<seed>/; a cell whose summary.json exists is skipped, so a killed grid
resumes where it stopped. The table gives, per configuration, the median and range over seeds of
the final evaluation (summary.json `final_eval_return`), the mean evaluation over the last 10 % of
timesteps, updates, env steps/s and the batch diagnostics averaged over the run (delayed fraction,
staleness, current vs delayed returns, cosine of the estimate with the last step). `--table-only`
prints the table of what exists. Timing figures (env steps/s) are only comparable between cells run
on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import json
import shlex
import statistics
import subprocess
import sys
import time
from pathlib import Path

DIAG = (
    "delayed_fraction",
    "mean_staleness",
    "current_return_mean",
    "delayed_return_mean",
    "staleness_return_corr",
    "grad_cos_last_step",
)


def run_cell(
    out: Path, env: str, timesteps: str, workers: int, seed: int, extra: str, port: int
) -> None:
    run_dir = out / f"s{seed}"
    if (run_dir / "summary.json").exists():
        return
    if run_dir.exists():
        for f in run_dir.iterdir():
            f.unlink()
    run_dir.mkdir(parents=True, exist_ok=True)
    cmd = [
        sys.executable,
        "-m",
        "dfd.learner",
        "serve",
        "--env",
        env,
        "--total-timesteps",
        timesteps,
        "--local-workers",
        str(workers),
        "--seed",
        str(seed),
        "--run-dir",
        str(run_dir),
        "--listen",
        f"tcp/127.0.0.1:{port}",
        "--progress",
        "log",
        *shlex.split(extra),
    ]
    t0 = time.monotonic()
    with open(run_dir.parent / f"s{seed}.log", "w") as log:
        code = subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT)
    print(f"  {out.name} seed {seed}: exit {code} in {time.monotonic() - t0:.0f} s", flush=True)


def cell_figures(run_dir: Path) -> dict | None:
    try:
        summary = json.loads((run_dir / "summary.json").read_text())
    except FileNotFoundError:
        return None
    rows = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines() if x]
    rows = [r for r in rows if "timesteps" in r]
    total = summary["timesteps"]
    evals = [(r["timesteps"], r["eval_return"]) for r in rows if r.get("eval_return") is not None]
    tail = [e for t, e in evals if t >= 0.9 * total] or [e for _, e in evals[-1:]]
    fig = {
        "final_eval": summary["final_eval_return"],
        "tail10_eval": statistics.fmean(tail) if tail else None,
        "updates": summary["updates"],
        "steps_per_s": summary["env_steps_per_s"],
    }
    for k in DIAG:
        vals = [r[k] for r in rows if r.get(k) is not None]
        fig[k] = statistics.fmean(vals) if vals else None
    return fig


def fmt(values: list, digits: int = 0) -> str:
    values = [v for v in values if v is not None]
    if not values:
        return "-"
    med = statistics.median(values)
    return f"{med:.{digits}f} ({min(values):.{digits}f}–{max(values):.{digits}f})"


def table(out: Path, configs: list[str]) -> str:
    head = [
        "config",
        "seeds",
        "final eval",
        "last-10% eval",
        "updates",
        "env steps/s",
        "delayed",
        "staleness",
        "ret cur/delayed",
        "corr(stale,R)",
        "cos(g, last step)",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name in configs:
        figs = [
            f for d in sorted((out / name).glob("s*")) if d.is_dir() for f in [cell_figures(d)] if f
        ]
        if not figs:
            continue
        def col(k: str, figs: list[dict] = figs) -> list:
            return [f[k] for f in figs]

        cur, dl = col("current_return_mean"), col("delayed_return_mean")
        lines.append(
            "| "
            + " | ".join(
                [
                    name,
                    str(len(figs)),
                    fmt(col("final_eval")),
                    fmt(col("tail10_eval")),
                    fmt(col("updates")),
                    fmt(col("steps_per_s")),
                    fmt(col("delayed_fraction"), 2),
                    fmt(col("mean_staleness"), 2),
                    f"{fmt(cur)} / {fmt(dl)}",
                    fmt(col("staleness_return_corr"), 2),
                    fmt(col("grad_cos_last_step"), 3),
                ]
            )
            + " |"
        )
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--env", default="Hopper-v5")
    ap.add_argument("--timesteps", default="3e6")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seeds", default="124,125,126")
    ap.add_argument("--config", action="append", default=[], help="NAME=EXTRA OPTIONS")
    ap.add_argument("--port", type=int, default=17547)
    ap.add_argument("--table-only", action="store_true")
    args = ap.parse_args()
    configs = [c.partition("=") for c in args.config]
    names = [n for n, _, _ in configs]
    if not args.table_only:
        seeds = [int(s) for s in args.seeds.split(",")]
        for seed in seeds:  # seeds outermost: a stopped grid has every config at equal depth
            for name, _, extra in configs:
                run_cell(
                    args.out / name, args.env, args.timesteps, args.workers, seed, extra, args.port
                )
    print(f"\n{args.env}, {args.timesteps} timesteps, {args.workers} local workers")
    print(table(args.out, names or sorted(p.name for p in args.out.iterdir() if p.is_dir())))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
