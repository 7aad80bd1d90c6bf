"""What a worker status report costs the learner when thousands of workers report.

Every worker process reports every 2 s (busy fraction, envs, RSS); with `--batch-size auto` each
report can move N, which needs the envs in flight of every worker that reported lately. The
learner keeps that sum, the mean busy fraction and the largest RSS as one aggregate refreshed at
most once a second of reports (and at once when a worker joins or changes its envs). This prints
the learner's time per report with W workers reporting evenly over 2 s, side by side with the
aggregate recomputed at every report (what the learner did before).

    python bench/fleet_status.py --workers 64,1024,4096
"""

from __future__ import annotations

import argparse
import time

from dfd.learner.options import LearnerOptions
from dfd.learner.service import Learner
from dfd.protocol.keys import Keys
from dfd.protocol.status import WorkerStatus, encode_status


def per_report_us(workers: int, recompute_every_report: bool, rounds: int) -> float:
    opts = LearnerOptions(
        env="InvertedPendulum-v5", run_id="fleet", noise_size=2**20, hidden=(8,)
    ).validate()
    learner = Learner.create(opts, 4, 1, 1000)
    keys = Keys("fleet")
    payload = encode_status(WorkerStatus(busy=1.0, env_steps=0, rss=0, envs=16, episodes=0))
    names = [keys.status(f"w{i}") for i in range(workers)]
    for name in names:
        learner.ingest_status(name, payload, now=0.0)
    now, t0 = 0.0, time.perf_counter()
    for _ in range(rounds):
        for name in names:
            now += 2.0 / workers
            if recompute_every_report:
                learner._fleet = None
            learner.ingest_status(name, payload, now=now)
    return (time.perf_counter() - t0) / (rounds * workers) * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--workers", default="64,1024,4096")
    ap.add_argument("--rounds", type=int, default=3)
    a = ap.parse_args()
    print("| workers | µs per report: refreshed ≤ 1/s | recomputed every report | ratio |")
    print("| ---: | ---: | ---: | ---: |")
    for w in [int(x) for x in a.workers.split(",")]:
        now_us = per_report_us(w, False, a.rounds)
        old_us = per_report_us(w, True, a.rounds)
        print(f"| {w} | {now_us:.1f} | {old_us:.1f} | {old_us / now_us:.1f}× |")


if __name__ == "__main__":
    main()
