"""θ as exact replays (`--theta-delta replay`): bytes per update on the θ key, and what the
learner and a worker spend per update, measured on the real learner.

    python bench/replay_stream.py                     # Hopper-v5 N = 40, Ant-v5 N = 400
    python bench/replay_stream.py --updates 600 --keyframe-every 100

A real `Learner` (the paper's gaussian-mlp 64-64, `--batch-size N`, `--keyframe-every K
--theta-delta replay`) is fed batches of synthetic results, a share of them delayed (of θs 1 or 2
updates old, as a loaded cluster delivers them), and publishes what the service would
(`Learner.theta_payloads`): the replay of each update, the keyframe every K updates. A
`ReplayFollower` (a worker's θ intake) starts from the learner's replay state, applies every
message, and must hold θ_u bit for bit after every update (the run stops otherwise). Reported over
the updates after one keyframe period of warm-up: bytes per update on the θ key (keyframes
amortized) ÷ raw float32 θ (4·d), the replay alone, the replay state a joining worker fetches, and
the medians of the learner's update (estimate + replay arithmetic + encode) and the follower's
decode + apply + digest. Sizes depend on d, obs_dim, N and the number of distinct delayed θs per
batch, not on the machine; times do.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from dfd.learner.options import LearnerOptions
from dfd.learner.service import Learner
from dfd.protocol.keys import Keys
from dfd.protocol.records import Result, encode_results, signed_seed
from dfd.protocol.replay import ReplayDelta, ReplayFollower, decode_replay_stream, decode_state

CONFIGS = {
    "hopper40": ("Hopper-v5", 11, 3, 40),
    "ant400": ("Ant-v5", 105, 8, 400),
}
DELAYED = (0.6, 0.3, 0.1)
"""Shares of each batch evaluated on θ_u, θ_{u−1} and θ_{u−2}."""


def run(name: str, updates: int, keyframe_every: int, run_dir: Path) -> None:
    env, obs_dim, act_dim, n = CONFIGS[name]
    opts = LearnerOptions(
        env=env,
        run_id="bench",
        run_dir=run_dir,
        noise_size=2**24,
        batch_size=n,
        eval_episodes=0,
        keyframe_every=keyframe_every,
        theta_delta="replay",
        seed=124,
    ).validate()
    learner = Learner.create(opts, obs_dim, act_dim, 1000)
    d = learner.spec.num_params
    rng = np.random.default_rng(124)
    key = Keys("bench").results_for(learner.incarnation, "w0")
    follower = ReplayFollower(learner.noise, opts.max_staleness + 1)
    _, query = learner.theta_payloads(1)
    follower.feed(decode_state(query()))
    warm = keyframe_every
    sizes, replays, t_learner, t_worker = [], [], [], []
    for _ in range(warm + updates):
        lags = rng.choice(3, size=n, p=DELAYED)
        batch = [
            Result(
                float(rng.normal(1000, 300)),
                signed_seed(learner.noise.sample_offset(rng, d), int(rng.choice([1, -1]))),
                int(rng.integers(50, 1001)),
                max(0, learner.update - int(lag)),
            )
            for lag in lags
        ]
        learner.ingest_results(key, encode_results(batch))
        t0 = time.perf_counter()
        learner.step()
        payloads, query = learner.theta_payloads(1)
        t1 = time.perf_counter()
        for p in payloads:
            follower.feed(decode_replay_stream(p))
        t2 = time.perf_counter()
        cur = follower.current
        if cur is None or cur.theta.tobytes() != learner.theta.tobytes():
            raise SystemExit(f"{name}: the follower lost θ at update {learner.update}")
        if learner.update > warm:
            sizes.append(sum(len(p) for p in payloads))
            replays.append(len(payloads[0]))
            t_learner.append(t1 - t0)
            t_worker.append(t2 - t1)
    assert isinstance(decode_replay_stream(payloads[0]), ReplayDelta)
    raw = 4 * d
    state = len(query())
    per_update = float(np.mean(sizes))
    print(
        f"{name}: d = {d}, obs_dim {obs_dim}, N = {n}, raw float32 θ {raw:,} B; over {updates} "
        f"updates (a keyframe every {keyframe_every}), every one bit for bit at the follower:"
    )
    print(
        f"  θ key per update {per_update:,.0f} B = {per_update / raw:.4f} of raw θ; the replay "
        f"alone {statistics.median(replays):,.0f} B ({statistics.median(replays) / raw:.4f}); "
        f"replay state for a joiner {state:,} B ({state / raw:.1f}× raw, window of "
        f"{len(decode_state(query()).window)} θs)"
    )
    learner_ms = statistics.median(t_learner) * 1e3
    worker_ms = statistics.median(t_worker) * 1e3
    print(
        f"  learner update (estimate, replay arithmetic, encode) {learner_ms:.2f} ms; worker "
        f"decode + apply + digest {worker_ms:.2f} ms (medians)"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", default="hopper40,ant400")
    ap.add_argument("--updates", type=int, default=2000)
    ap.add_argument("--keyframe-every", type=int, default=500)
    args = ap.parse_args()
    for name in args.configs.split(","):
        with tempfile.TemporaryDirectory() as tmp:
            run(name, args.updates, args.keyframe_every, Path(tmp))


if __name__ == "__main__":
    main()
