"""Where a run's updates go: the early phase, the plateau, the climb (Hopper-like tasks).

    python bench/learning_phases.py runs/w64/default/W64-K1 runs/w1/default/W1-K1 \
        --plateau 150,400 --leave 800

Each argument is a cell directory (its s*/ run directories are the seeds) or one run directory.
From metrics.jsonl alone, with the batch's mean return smoothed over the last 5 updates: the
updates and timesteps until it first reaches the plateau's low edge (the early phase), the updates
and timesteps spent with it inside [low, high) (the plateau; Hopper-v5's "dive forward" policies
score ~200-300 there), the update and timesteps where it first reaches --leave, and the run
medians over the plateau's updates of the diagnostics that tell its mechanism apart: staleness,
‖ν‖ / ‖σε‖, cos(g, last step), and as plateau means cos(g, last g) and the cosines of
--split-diagnostics (two random halves of the batch; its current and delayed parts), the
centred rewards' RMS, the running scale factor, the batch's mean episode length; and the
gradient noise scale B = tr Σ / ‖G‖² on the plateau and from --leave on (from
--split-diagnostics' estimates, summed over the updates).
A cell's line is the median over its seeds; --runs prints each seed too.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

DIAGNOSTICS = (
    ("mean_staleness", "staleness"),
    ("nu_over_sigma_eps", "nu/sig"),
    ("grad_cos_last_step", "cos"),
    ("grad_cos_prev", "cos_prev"),
    ("split_half_cos", "split"),
    ("current_delayed_cos", "cur_del"),
    ("centered_rms", "c_rms"),
    ("running_scale_factor", "scale_f"),
    ("batch_length_mean", "length"),
)
MEANS = ("grad_cos_prev", "split_half_cos", "current_delayed_cos")
"""Cosines of a few thousandths, symmetric noise around them: the plateau's mean, not median,
printed to three decimals."""
SMOOTH = 5


def phases(run: Path, low: float, high: float, leave: float) -> dict | None:
    path = run / "metrics.jsonl"
    if not path.exists():
        return None
    rows = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
    rows = [r for r in rows if "batch_return_mean" in r]
    if not rows:
        return None
    smooth = []
    for i in range(len(rows)):
        w = [r["batch_return_mean"] for r in rows[max(0, i - SMOOTH + 1) : i + 1]]
        smooth.append(sum(w) / len(w))
    enter = next((i for i, b in enumerate(smooth) if b >= low), None)
    out_i = next((i for i, b in enumerate(smooth) if b >= leave), None)
    plateau = [i for i, b in enumerate(smooth) if low <= b < high and i >= (enter or 0)]
    fig: dict = {
        "early_updates": rows[enter]["update"] if enter is not None else None,
        "early_msteps": rows[enter]["timesteps"] / 1e6 if enter is not None else None,
        "plateau_updates": len(plateau),
        "plateau_msteps": sum(
            rows[i]["timesteps"] - (rows[i - 1]["timesteps"] if i else 0) for i in plateau
        )
        / 1e6,
        "leave_update": rows[out_i]["update"] if out_i is not None else None,
        "leave_msteps": rows[out_i]["timesteps"] / 1e6 if out_i is not None else None,
        "last_msteps": rows[-1]["timesteps"] / 1e6,
    }
    for key, _ in DIAGNOSTICS:
        vals = [rows[i][key] for i in plateau if rows[i].get(key) is not None]
        average = statistics.fmean if key in MEANS else statistics.median
        fig[key] = average(vals) if vals else None
    climb = [i for i, b in enumerate(smooth) if out_i is not None and i >= out_i]
    fig["noise_scale_plateau"] = noise_scale([rows[i] for i in plateau])
    fig["noise_scale_climb"] = noise_scale([rows[i] for i in climb])
    return fig


def noise_scale(rows: list[dict]) -> float | None:
    """B = Σ tr Σ / Σ ‖G‖² over the rows (--split-diagnostics' estimates; sums before the ratio,
    as one batch's ‖G‖² estimate can be near 0 or below); None without them or a sum ≤ 0."""
    have = [r for r in rows if r.get("grad_sq_est") is not None]
    g2 = sum(r["grad_sq_est"] for r in have)
    return sum(r["grad_noise_trace"] for r in have) / g2 if have and g2 > 0 else None


def fmt(x: object, nd: int = 2) -> str:
    if isinstance(x, tuple):  # (key, value)
        return fmt(x[1], 3 if x[0] in MEANS else 2)
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.{nd}f}"
    return str(x)


def median_or_none(vals: list) -> float | None:
    """Median where every seed has a figure; a seed without one (never left, say) counts as
    infinite, so the median is None when more than half lack it."""
    have = sorted(v for v in vals if v is not None)
    missing = len(vals) - len(have)
    full = have + [float("inf")] * missing
    m = statistics.median(full) if full else None
    return None if m is None or m == float("inf") else m


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("cells", nargs="+", type=Path)
    ap.add_argument("--plateau", default="150,400", help="LOW,HIGH batch return of the plateau")
    ap.add_argument("--leave", type=float, default=800.0, help="batch return that ends it")
    ap.add_argument("--runs", action="store_true", help="a line per seed too")
    a = ap.parse_args()
    low, high = (float(x) for x in a.plateau.split(","))
    if not low < high:
        ap.error("--plateau must be LOW,HIGH with LOW < HIGH")
    cols = ["early upd", "early M", "plat upd", "plat M", "leave upd", "leave M"]
    cols += [name for _, name in DIAGNOSTICS] + ["B plat", "B climb"]
    print("| cell | seeds | " + " | ".join(cols) + " |")
    print("|---" * (len(cols) + 2) + "|")
    keys = ["early_updates", "early_msteps", "plateau_updates", "plateau_msteps"]
    keys += ["leave_update", "leave_msteps"] + [k for k, _ in DIAGNOSTICS]
    keys += ["noise_scale_plateau", "noise_scale_climb"]
    for cell in a.cells:
        runs = sorted(p for p in cell.glob("s*") if p.is_dir()) or [cell]
        figs = [(r, phases(r, low, high, a.leave)) for r in runs]
        figs = [(r, f) for r, f in figs if f is not None]
        if not figs:
            print(f"| {cell} | 0 | no metrics |")
            continue
        if a.runs:
            for r, f in figs:
                print(f"| {r} | 1 | " + " | ".join(fmt((k, f[k])) for k in keys) + " |")
        med = {k: median_or_none([f[k] for _, f in figs]) for k in keys[:6]}
        for k in keys[6:]:  # over the seeds that had a plateau (a climb)
            have = [f[k] for _, f in figs if f[k] is not None]
            med[k] = statistics.median(have) if have else None
        print(f"| {cell} | {len(figs)} | " + " | ".join(fmt((k, med[k])) for k in keys) + " |")


if __name__ == "__main__":
    main()
