"""How many θ a batch mixes: the share of each batch from its most common θ, per batch order.

Runs `dfd-learner simulate` in this process with `Batcher.take` wrapped to record the update
(θ) of every result it hands out, and prints, after the first five batches, the mean batch
size, the mean share of a batch from its most common θ, and the mean number of θ per batch.
In arrival order a θ's results come back spread over several batches (short episodes first);
`--batch-order start` should make nearly every batch one θ (docs/scaling.md).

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
    take = batcher.Batcher.take

    def spy(self, current_update: int):
        batch = take(self, current_update)
        taken.append(np.asarray(batch.update_n).copy())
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


if __name__ == "__main__":
    main()
