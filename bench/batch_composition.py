"""How many θ a batch mixes: the share of each batch from its most common θ, per batch order.

Runs `dfd-learner simulate` in this process with `Batcher.take` wrapped to record the update
(θ), episode length and reward of every result it hands out, and prints, after the first five
batches, the mean batch size, the mean share of a batch from its most common θ, and the mean
number of θ per batch. In arrival order a θ's results come back spread over several batches
(short episodes first); `--batch-order start` should make nearly every batch one θ
(docs/scaling.md).

It also prints what a per-batch baseline of each θ (the cohort reference) keeps of that θ's
spread: over the θs whose results all came back in the recorded batches, the pooled variance of
length and of reward within (θ, batch) pieces over the variance within the whole θ. 1 means a
θ's results come back together; near 0, that a θ's contrast lies between its batches (by
episode length), where a baseline taken per batch removes it. Rewards are as the workers sent
them (before any --reward-shift).

    python bench/batch_composition.py --workers 64 --k 1 --timesteps 2e5 -- --batch-order start
    python bench/batch_composition.py --workers 64 --k 1 --timesteps 2e5

Anything after `--` goes to `dfd-learner simulate` as is.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

from dfd.learner import batcher
from dfd.learner.cli import main as learner_main

HERE = Path(__file__).resolve().parent


def main() -> None:
    argv = sys.argv[1:]
    extra = argv[argv.index("--") + 1 :] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--workers", type=int, default=64)
    p.add_argument("--k", type=int, default=1)
    p.add_argument("--timesteps", default="2e5")
    p.add_argument("--seed", type=int, default=124)
    p.add_argument("--cost", type=Path, default=None, help="default bench/sim_costs/ENV.json")
    args = p.parse_args(argv)
    cost = args.cost or HERE / "sim_costs" / f"{args.env}.json"

    taken: list[np.ndarray] = []
    lengths: list[np.ndarray] = []
    rewards: list[np.ndarray] = []
    take = batcher.Batcher.take

    def spy(self, current_update: int):
        batch = take(self, current_update)
        taken.append(np.asarray(batch.update_n).copy())
        lengths.append(np.asarray(batch.length_n, dtype=np.float64).copy())
        rewards.append(np.asarray(batch.reward_n, dtype=np.float64).copy())
        return batch

    batcher.Batcher.take = spy
    run_dir = Path(tempfile.mkdtemp(prefix="batch-composition-"))
    sys.argv = [
        "dfd-learner", "simulate", "--env", args.env, "--total-timesteps", args.timesteps,
        "--seed", str(args.seed), "--run-dir", str(run_dir), "--workers", str(args.workers),
        "--envs-per-worker", str(args.k), "--cost", str(cost), "--progress", "log", *extra,
    ]  # fmt: skip
    try:
        learner_main()
    except SystemExit:
        pass
    finally:
        shutil.rmtree(run_dir, ignore_errors=True)
    after = taken[5:]
    if not after:
        print("too few batches to report; raise --timesteps")
        return
    shares = [np.unique(u, return_counts=True)[1].max() / u.size for u in after]
    thetas = [np.unique(u).size for u in after]
    print(
        f"{' '.join(extra) or 'arrival order'}: {len(taken)} batches, mean size "
        f"{np.mean([u.size for u in after]):.1f}, share of the most common θ "
        f"{np.mean(shares):.3f}, θ per batch {np.mean(thetas):.2f}"
    )
    for name, values in (("length", lengths), ("reward", rewards)):
        print(f"  {name}: variance kept within (θ, batch) pieces {kept_share(taken, values):.3f}")


def kept_share(updates: list[np.ndarray], values: list[np.ndarray], skip: int = 5) -> float:
    """Pooled within-(θ, batch) variance over pooled within-θ variance, for the θs first seen
    after batch `skip` whose results stopped arriving before the last batches (complete)."""
    batch_n = np.concatenate([np.full(u.size, i) for i, u in enumerate(updates)])
    theta_n = np.concatenate(updates)
    value_n = np.concatenate(values)
    last = updates[-1].min() if updates[-1].size else theta_n.max()
    first = updates[skip].max() if len(updates) > skip else 0
    keep = (theta_n > first) & (theta_n < last)
    if not keep.any():
        return float("nan")
    theta_n, batch_n, value_n = theta_n[keep], batch_n[keep], value_n[keep]
    within_theta = within_piece = 0.0
    for t in np.unique(theta_n):
        m = theta_n == t
        v = value_n[m]
        within_theta += float(np.sum((v - v.mean()) ** 2))
        for b in np.unique(batch_n[m]):
            w = v[batch_n[m] == b]
            within_piece += float(np.sum((w - w.mean()) ** 2))
    return within_piece / within_theta if within_theta > 0 else float("nan")


if __name__ == "__main__":
    main()
