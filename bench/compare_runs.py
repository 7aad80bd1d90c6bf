"""Compare groups of run directories (e.g. simulated against real) on the figures that matter.

    python bench/compare_runs.py --group real=runs/grid/base/s124,runs/grid/base/s125 \
        --group sim=runs/box/paper/W2-K16/s124,... --at 0.5e6,1e6,2e6,3e6

For each group: the median (min–max) over its runs of the run means of delayed fraction,
staleness, current-result and delayed-result returns and the cosine of the estimate with the last
step, and of the evaluation return near each timestep of --at (the mean of the evaluations within
±10 % of it). Only the run directory contract (metrics.jsonl, summary.json) is read.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

KEYS = (
    "delayed_fraction",
    "mean_staleness",
    "current_return_mean",
    "delayed_return_mean",
    "grad_cos_last_step",
)


def run_figures(d: Path, at: list[float]) -> dict:
    rows = [json.loads(x) for x in (d / "metrics.jsonl").read_text().splitlines() if x]
    rows = [r for r in rows if "timesteps" in r]
    out: dict = {}
    for k in KEYS:
        vals = [r[k] for r in rows if r.get(k) is not None]
        out[k] = statistics.fmean(vals) if vals else None
    evals = [(r["timesteps"], r["eval_return"]) for r in rows if r.get("eval_return") is not None]
    for t in at:
        near = [e for s, e in evals if abs(s - t) <= 0.1 * t]
        out[f"eval@{t:g}"] = statistics.fmean(near) if near else None
    out["updates"] = rows[-1]["update"] if rows else None
    out["updates_per_Mstep"] = (rows[-1]["update"] / rows[-1]["timesteps"] * 1e6) if rows else None
    return out


def fmt(values: list, digits: int) -> str:
    values = [v for v in values if v is not None]
    if not values:
        return "-"
    return (
        f"{statistics.median(values):.{digits}f} "
        f"({min(values):.{digits}f}–{max(values):.{digits}f})"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--group", action="append", required=True, help="NAME=DIR,DIR,...")
    ap.add_argument("--at", default="0.5e6,1e6,2e6,3e6")
    args = ap.parse_args()
    at = [float(x) for x in args.at.split(",")]
    cols = [
        "delayed_fraction",
        "mean_staleness",
        "current_return_mean",
        "delayed_return_mean",
        "grad_cos_last_step",
        "updates_per_Mstep",
    ] + [f"eval@{t:g}" for t in at]
    digits = {"delayed_fraction": 2, "mean_staleness": 2, "grad_cos_last_step": 3}
    print("| group | runs | " + " | ".join(cols) + " |")
    print("|" + "---|" * (len(cols) + 2))
    for spec in args.group:
        name, _, dirs = spec.partition("=")
        figs = [run_figures(Path(p), at) for p in dirs.split(",") if p]
        cells = [fmt([f[c] for f in figs], digits.get(c, 0)) for c in cols]
        print(f"| {name} | {len(figs)} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
