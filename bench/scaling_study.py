"""The scaling study on the virtual-time cluster: learning against workers, per batch policy.

    python bench/scaling_study.py --out runs/scaling --env Hopper-v5 --timesteps 3e6 \
        --workers 1,4,16,64,256,1024 --k 16 --seeds 124,125,126 \
        --policy paper="--batch-size 40" --policy auto="--batch-size auto" \
        --cell paper-regime:4:1="--batch-size 40" --jobs 2 --thresholds 1500,2500

Every cell is one `dfd-learner simulate` run (the real learner and engine in virtual time, one
core each, `--jobs` at once) in OUT/<policy>/W<w>-K<k>/s<seed>/; a cell whose summary.json exists
is skipped, so the study resumes where it was stopped. The cost model is the JSON file
bench/sim_costs/<env>.json (measured on an idle 2-vCPU machine, docs/scaling.md) unless --cost is
given, and is the same for every cell, so cells differ only in what they vary.

The table (also written to OUT/table.md) gives per policy and W, as median (min–max) over seeds:
timesteps and virtual seconds until the first evaluation at or above each threshold ("-" when a
seed never got there within the budget: the median counts it as infinite; an evaluation counts
at the timesteps and time of the update that made the θ it evaluated, as `dfd-learner table`
and `plot` place it, not of the later row it was reported on), the speed-up of the
median virtual time against the policy's smallest W (or `--baseline POLICY`'s), the updates
that made the first θ evaluated at or above it, the final
evaluation (summary.json), the last and the best evaluation of the run, and the run means of
delayed fraction and staleness. With --plot
FILE.png (needs matplotlib) it draws virtual time and steps to the first threshold against W.
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import statistics
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

HERE = Path(__file__).resolve().parent


def cell_dir(out: Path, policy: str, w: int, k: int, seed: int) -> Path:
    return out / policy / f"W{w}-K{k}" / f"s{seed}"


def run_cell(args, policy: str, extra: str, w: int, k: int, seed: int) -> None:
    d = cell_dir(args.out, policy, w, k, seed)
    if (d / "summary.json").exists():
        return
    if d.exists():
        for f in d.iterdir():
            f.unlink()
    d.mkdir(parents=True, exist_ok=True)
    cmd = [
        sys.executable,
        "-m",
        "dfd.learner",
        "simulate",
        "--env",
        args.env,
        "--total-timesteps",
        args.timesteps,
        "--seed",
        str(seed),
        "--run-dir",
        str(d),
        "--workers",
        str(w),
        "--envs-per-worker",
        str(k),
        "--cost",
        str(args.cost),
        *shlex.split(extra),
    ]
    t0 = time.monotonic()
    with open(d.parent / f"s{seed}.log", "w") as log:
        code = subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT)
    print(
        f"  {policy} W={w} K={k} seed {seed}: exit {code} in {time.monotonic() - t0:.0f} s",
        flush=True,
    )


def figures(d: Path, thresholds: list[float]) -> dict | None:
    try:
        summary = json.loads((d / "summary.json").read_text())
    except FileNotFoundError:
        return None
    every = [json.loads(x) for x in (d / "metrics.jsonl").read_text().splitlines() if x]
    rows = [r for r in every if "timesteps" in r]
    made = {0: (0, 0.0)} | {r["update"]: (r["timesteps"], r["wall_s"]) for r in rows}
    evals = sorted(
        (made[r["eval_update"]], r["eval_return"], r["eval_update"])
        for r in every
        if r.get("eval_return") is not None and r.get("eval_update") in made
    )
    out = {"final": summary["final_eval_return"], "updates": summary["updates"]}
    by_update = [ret for _at, ret, _u in evals]  # in the order of the θ they evaluated
    out["last"] = by_update[-1] if by_update else None
    out["best"] = max(by_update) if by_update else None
    for thr in thresholds:
        hit = next(((at, u) for at, ret, u in evals if ret >= thr), None)
        out[f"steps@{thr:g}"] = hit[0][0] if hit else math.inf
        out[f"wall@{thr:g}"] = hit[0][1] if hit else math.inf
        out[f"updates@{thr:g}"] = hit[1] if hit else math.inf
    for k in ("delayed_fraction", "mean_staleness"):
        vals = [r[k] for r in rows if r.get(k) is not None]
        out[k] = statistics.fmean(vals) if vals else None
    out["batch_size"] = statistics.median([r.get("batch_size", 0) or 0 for r in rows] or [0])
    return out


def med(values: list[float]) -> float:
    return statistics.median(values) if values else math.nan


def fmt(values: list, digits: int = 0, scale: float = 1.0, sig: int = 0) -> str:
    """median (min–max); `sig` > 0: that many significant digits instead of `digits` decimals."""
    values = [v for v in values if v is not None]
    if not values:
        return "-"

    def one(v: float) -> str:
        if math.isinf(v):
            return "-"
        return f"{v / scale:.{sig}g}" if sig else f"{v / scale:.{digits}f}"

    return f"{one(med(values))} ({one(min(values))}–{one(max(values))})"


def table(args, cells: list[tuple[str, int, int]]) -> tuple[str, dict]:
    thr = args.thresholds
    head = ["policy", "W", "K", "N (median)", "seeds"]
    for t in thr:
        head += [
            f"Msteps to {t:g}",
            f"virtual s to {t:g}",
            f"speed-up to {t:g}",
            f"updates to {t:g}",
        ]
    head += ["final eval", "last eval", "best eval", "delayed", "staleness"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    data: dict = {}
    base_wall: dict[tuple[str, float], float] = {}
    for policy, w, k in cells:
        figs = [
            f for s in args.seeds for f in [figures(cell_dir(args.out, policy, w, k, s), thr)] if f
        ]
        if not figs:
            continue
        data[(policy, w, k)] = figs
        row = [
            policy,
            str(w),
            str(k),
            f"{med([f['batch_size'] for f in figs]):.0f}",
            str(len(figs)),
        ]
        for t in thr:
            steps = [f[f"steps@{t:g}"] for f in figs]
            wall = [f[f"wall@{t:g}"] for f in figs]
            m = med(wall)
            base_wall.setdefault((policy, t), m)
            base = base_wall.get((args.baseline or policy, t), m)
            speed = base / m if m and not math.isinf(m) else math.nan
            row += [
                fmt(steps, 2, 1e6),
                fmt(wall, sig=3),
                "-" if math.isnan(speed) or math.isinf(speed) else f"{speed:.1f}×",
                fmt([f[f"updates@{t:g}"] for f in figs]),
            ]
        row += [
            fmt([f["final"] for f in figs]),
            fmt([f["last"] for f in figs]),
            fmt([f["best"] for f in figs]),
            fmt([f["delayed_fraction"] for f in figs], 2),
            fmt([f["mean_staleness"] for f in figs], 2),
        ]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines), data


def plot(path: Path, args, data: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = args.thresholds[0]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for policy in dict.fromkeys(p for p, _, _ in data):
        pts = sorted((w, figs) for (p, w, _k), figs in data.items() if p == policy)
        ws = [w for w, _ in pts]
        for ax, key in zip(axes, (f"wall@{t:g}", f"steps@{t:g}"), strict=True):
            meds = [med([f[key] for f in figs]) for _, figs in pts]
            ax.plot(ws, [m if not math.isinf(m) else math.nan for m in meds], "o-", label=policy)
    axes[0].set_ylabel(f"virtual seconds to eval ≥ {t:g}")
    axes[1].set_ylabel(f"timesteps to eval ≥ {t:g}")
    for ax in axes:
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xlabel("workers W")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.suptitle(f"{args.env}: median over seeds {','.join(map(str, args.seeds))}")
    fig.tight_layout()
    fig.savefig(path, dpi=80)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--env", default="Hopper-v5")
    ap.add_argument("--timesteps", default="3e6")
    ap.add_argument("--workers", default="1,4,16,64,256,1024")
    ap.add_argument("--k", type=int, default=16)
    ap.add_argument("--seeds", default="124,125,126")
    ap.add_argument("--policy", action="append", default=[], help="NAME=simulate options")
    ap.add_argument(
        "--cell",
        action="append",
        default=[],
        help="NAME:W:K=options, a single extra cell (e.g. the paper's 4 × 1)",
    )
    ap.add_argument("--thresholds", default="1500,2500")
    ap.add_argument("--cost", type=Path, default=None)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--plot", type=Path, default=None)
    ap.add_argument("--table-only", action="store_true")
    ap.add_argument(
        "--baseline",
        default="",
        help="speed-ups against this policy's smallest W (list it first); default: each "
        "policy's own smallest W",
    )
    args = ap.parse_args()
    args.seeds = [int(s) for s in args.seeds.split(",")]
    args.thresholds = [float(t) for t in args.thresholds.split(",")]
    args.cost = args.cost or HERE / "sim_costs" / f"{args.env}.json"
    policies = [p.partition("=") for p in args.policy] or [("default", "", "")]
    cells: list[tuple[str, int, int, str]] = []
    for name, _, extra in policies:
        for w in (int(x) for x in args.workers.split(",") if x):
            cells.append((name, w, args.k, extra))
    for spec in args.cell:
        head, _, extra = spec.partition("=")
        name, w, k = head.split(":")
        cells.append((name, int(w), int(k), extra))
    if not args.table_only:
        # seeds outermost, small W first: a stopped study has every cell at equal depth
        jobs = [
            (name, extra, w, k, s)
            for s in args.seeds
            for (name, w, k, extra) in sorted(cells, key=lambda c: c[1])
        ]
        with ThreadPoolExecutor(args.jobs) as pool:
            list(pool.map(lambda j: run_cell(args, *j), jobs))
    text, data = table(args, [(n, w, k) for n, w, k, _ in cells])
    header = (
        f"{args.env}, budget {args.timesteps} timesteps per run, thresholds "
        f"{', '.join(f'{t:g}' for t in args.thresholds)}, cost model {args.cost.name}"
    )
    print(header)
    print(text)
    (args.out / "table.md").write_text(header + "\n\n" + text + "\n")
    if args.plot:
        plot(args.plot, args, data)
        print(f"plot: {args.plot}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
