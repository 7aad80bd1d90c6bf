"""Train with the real CLI and print the evaluation-return curve and throughput.

    python bench/train_curve.py --env Hopper-v5 --method dfd --timesteps 3e6 --workers 2

Runs `dfd-learner serve --local-workers N` (the one-command default) in a fresh run directory,
then prints eval return against timesteps (binned), updates, env steps/s and the final eval
return, read back from the run's metrics.jsonl and summary.json. Extra arguments after `--` go to
`dfd-learner serve` unchanged.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--env", default="Hopper-v5")
    ap.add_argument("--method", default="dfd", choices=("dfd", "fd", "es"))
    ap.add_argument("--timesteps", default="3e6")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=124)
    ap.add_argument("--bins", type=int, default=15)
    ap.add_argument("--run-dir", type=Path, default=None)
    ap.add_argument("--port", type=int, default=17447)
    ap.add_argument("extra", nargs="*", help="more dfd-learner serve options (after --)")
    args = ap.parse_args()
    run_dir = args.run_dir or Path(tempfile.mkdtemp(prefix="dfd-bench-")) / "run"
    cmd = [
        sys.executable,
        "-m",
        "dfd.learner",
        "serve",
        "--env",
        args.env,
        "--method",
        args.method,
        "--total-timesteps",
        args.timesteps,
        "--local-workers",
        str(args.workers),
        "--seed",
        str(args.seed),
        "--run-dir",
        str(run_dir),
        "--listen",
        f"tcp/127.0.0.1:{args.port}",
        "--progress",
        "log",
        *args.extra,
    ]
    print("$", " ".join(cmd), flush=True)
    t0 = time.monotonic()
    log = run_dir.parent / "learner.log"
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w") as out:
        code = subprocess.call(cmd, stdout=out, stderr=subprocess.STDOUT)
    if code != 0:
        print(f"learner exited {code}; log: {log}")
        print(log.read_text()[-3000:])
        return code
    elapsed = time.monotonic() - t0
    rows = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines() if x]
    summary = json.loads((run_dir / "summary.json").read_text())
    evals = [
        (m["timesteps"], m["eval_return"])
        for m in rows
        if m.get("eval_return") is not None and "timesteps" in m
    ]
    total = summary["timesteps"]
    print(
        f"\n{args.env} {args.method} seed {args.seed}, {args.workers} local workers, "
        f"{os.cpu_count()} CPUs"
    )
    print(f"{'timesteps':>12} {'eval return (mean of bin)':>26} {'evals':>6}")
    width = total / args.bins
    for b in range(args.bins):
        lo, hi = b * width, (b + 1) * width
        inside = [r for (t, r) in evals if lo <= t < hi or (b == args.bins - 1 and t >= hi)]
        if inside:
            print(f"{int(hi):>12,d} {sum(inside) / len(inside):>26.1f} {len(inside):>6d}")
    busy = [m["worker_busy_fraction"] for m in rows if m.get("worker_busy_fraction") is not None]
    print(
        f"\nupdates {summary['updates']}, timesteps {total:,d}, wall {summary['wall_s']:.0f} s "
        f"(process {elapsed:.0f} s)"
    )
    print(
        f"env steps/s {summary['env_steps_per_s']:.0f}, final eval return "
        f"{summary['final_eval_return']}, discarded {summary['discarded']}, "
        f"rejected {summary['rejected']}"
    )
    if busy:
        print(f"worker busy fraction: mean {sum(busy) / len(busy):.3f}")
    print(f"run dir: {run_dir}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
