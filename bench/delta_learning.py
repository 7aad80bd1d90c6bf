"""Does sending θ as sign deltas hurt learning? Full θ every update vs the default, same seeds.

    python bench/delta_learning.py --env Hopper-v5 --timesteps 5e5 --seeds 124 125 126

Runs ``dfd-learner serve --local-workers 1`` once per seed with ``--keyframe-every 1`` (every θ in
full: the learner evaluates exactly Adam's θ, as before deltas) and once with the default
(``--keyframe-every 500``: workers and learner follow Adam's θ by sign deltas), one run at a time,
and prints each run's final eval return (the mean of the evaluations in the last 5% of timesteps),
updates, the mean RMS gap between Adam's θ and the adopted θ (``theta_lag_rms``), and the median
over seeds of each variant. Extra arguments after ``--`` go to ``dfd-learner serve`` unchanged.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path


def run_one(env: str, timesteps: str, seed: int, keyframe_every: int, port: int, extra) -> dict:
    run_dir = Path(tempfile.mkdtemp(prefix="dfd-delta-")) / "run"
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
        "1",
        "--seed",
        str(seed),
        "--keyframe-every",
        str(keyframe_every),
        "--run-dir",
        str(run_dir),
        "--listen",
        f"tcp/127.0.0.1:{port}",
        "--progress",
        "log",
        *extra,
    ]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    summary = json.loads((run_dir / "summary.json").read_text())
    lags = []
    with open(run_dir / "metrics.jsonl") as f:
        for line in f:
            row = json.loads(line)
            if row.get("theta_lag_rms") is not None:
                lags.append(row["theta_lag_rms"])
    return {
        "final": float("nan")
        if summary["final_eval_return"] is None
        else summary["final_eval_return"],
        "updates": summary["updates"],
        "steps_per_s": summary["env_steps_per_s"],
        "lag": statistics.fmean(lags) if lags else 0.0,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--env", default="Hopper-v5")
    ap.add_argument("--timesteps", default="5e5")
    ap.add_argument("--seeds", type=int, nargs="+", default=[124, 125, 126])
    ap.add_argument("--port", type=int, default=17461)
    ap.add_argument("extra", nargs="*", help="more dfd-learner serve options (after --)")
    args = ap.parse_args()
    finals: dict[str, list[float]] = {"full θ every update": [], "sign deltas (default)": []}
    for seed in args.seeds:
        for name, k in (("full θ every update", 1), ("sign deltas (default)", 500)):
            r = run_one(args.env, args.timesteps, seed, k, args.port, args.extra)
            finals[name].append(r["final"])
            print(
                f"{args.env} seed {seed} {name:22s} final eval {r['final']:8.1f}  "
                f"updates {r['updates']:4d}  {r['steps_per_s']:6.0f} steps/s  "
                f"θ lag rms {r['lag']:.4f}",
                flush=True,
            )
    for name, values in finals.items():
        print(f"median over {len(values)} seeds, {name}: {statistics.median(values):.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
