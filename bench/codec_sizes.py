"""Wire sizes and speeds of the protocol: result records, θ messages, noise table generation.

Run: ``python bench/codec_sizes.py`` (add ``--quick`` to skip the 256 MiB noise table).
θ keyframe sizes are for the paper's policy (appendix A.1: gaussian-mlp 64-64) on Hopper-v5 and
on Humanoid-v5's dimensions, for an initial θ, a "trained-like" θ (init plus 1398 Adam-sized steps
of 0.01·N(0, I), DFD's Hopper update count in the paper) and a θ of plain N(0, 1) entries.

"θ per update" is the steady state of the stream the learner sends: an Adam sequence (β 0.9/0.999,
lr 0.01, gradients of a fixed direction plus noise) from the initial θ, sent as the learner sends
it (sign deltas, a keyframe every ``--keyframe-every`` updates, observation statistics changing at
every update), over 4 keyframe periods after one period of warm-up; bytes per update ÷ raw float32
θ (4d), keyframes included. Beside it the alternatives: every θ in full (the keyframe every
update), and replay (the batch's N result records, what workers would need to rerun estimator and
optimizer, with the θ window and the obs statistics still to send).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
import zlib

import numpy as np

from dfd.learner.options import LearnerOptions
from dfd.protocol.codec import ThetaMessage, decode_theta, encode_theta, theta_digest
from dfd.protocol.delta import (
    DEFAULT_CHUNK,
    ThetaDelta,
    ThetaFollower,
    apply_delta,
    decode_theta_stream,
    encode_delta,
    quantize_delta,
)
from dfd.protocol.noise import DEFAULT_TABLE_SEED, DEFAULT_TABLE_SIZE, NoiseTable, generate_noise
from dfd.protocol.policy import PolicySpec
from dfd.protocol.records import (
    Result,
    decode_result,
    decode_results,
    encode_result,
    encode_results,
    signed_seed,
)


def _best_of(fn, repeat: int = 5) -> float:
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def records() -> None:
    print("== result records")
    examples = {
        "reward 1234.5678 (float64), seed 2**26, T 1000, u 5000": Result(
            1234.5678, 2**26, 1000, 5000
        ),
        "same, -eps at offset 2**26 - 1 (seed -(2**26))": Result(
            1234.5678, signed_seed(2**26 - 1, -1), 1000, 5000
        ),
        "reward 1234.5 (float32-exact), seed 2**26, T 1000, u 5000": Result(
            1234.5, 2**26, 1000, 5000
        ),
        "evaluation episode (seed nil), reward 3392.1": Result(3392.1, None, 1000, 1398),
    }
    for name, r in examples.items():
        print(f"  {len(encode_result(r)):3d} B  {name}")
    rng = np.random.default_rng(0)
    batch = [
        Result(float(rng.normal(1000, 500)), int(rng.integers(0, 2**26)), 1000, 5000)
        for _ in range(1000)
    ]
    one = [encode_result(r) for r in batch]
    data = encode_results(batch)
    print(f"  batch of 1000: {len(data)} B ({len(data) / 1000:.1f} B/record)")
    t_enc = _best_of(lambda: [encode_result(r) for r in batch])
    t_dec = _best_of(lambda: [decode_result(b) for b in one])
    t_bdec = _best_of(lambda: decode_results(data))
    print(
        f"  encode {1000 / t_enc / 1e3:.0f}k rec/s, decode one by one {1000 / t_dec / 1e3:.0f}k "
        f"rec/s, decode as a batch {1000 / t_bdec / 1e3:.0f}k rec/s"
    )


def _thetas(spec: PolicySpec) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(124)
    init = spec.init(rng)
    trained = init.copy()
    for _ in range(1398):
        trained += np.float32(0.01) * rng.standard_normal(spec.num_params, dtype=np.float32)
    return {
        "init": init,
        "trained-like": trained,
        "random normal": rng.standard_normal(spec.num_params, dtype=np.float32),
    }


def theta_messages() -> None:
    print("== θ messages (gaussian-mlp 64-64)")
    for env, obs_dim, act_dim in (("Hopper-v5", 11, 3), ("Humanoid-v5", 348, 17)):
        spec = PolicySpec("gaussian-mlp", obs_dim, act_dim)
        raw = 4 * (spec.num_params + 2 * obs_dim)
        print(f"  {env}: d = {spec.num_params}, raw float32 θ + obs mean/std = {raw} B")
        for name, theta in _thetas(spec).items():
            obs_rng = np.random.default_rng(1)
            msg = ThetaMessage(
                incarnation=2**62 + 5,
                update=1398,
                theta=theta,
                obs_mean=obs_rng.normal(0, 2, obs_dim),
                obs_std=obs_rng.uniform(0.1, 5, obs_dim),
                obs_clip=5.0,
            )
            cells = []
            ways = (
                ("L1", 1, zlib.Z_DEFAULT_STRATEGY),
                ("L9", 9, zlib.Z_DEFAULT_STRATEGY),
                ("Huffman only (the default)", 1, zlib.Z_HUFFMAN_ONLY),
            )
            for label, level, strategy in ways:
                data = encode_theta(msg, level, strategy)
                assert decode_theta(data).theta.tobytes() == theta.tobytes()
                t_enc = _best_of(lambda m=msg, lv=level, st=strategy: encode_theta(m, lv, st))
                t_dec = _best_of(lambda b=data: decode_theta(b))
                cells.append(
                    f"{label} {len(data)} B ({len(data) / raw:.1%}) "
                    f"enc {t_enc * 1e3:.2f} ms dec {t_dec * 1e3:.2f} ms"
                )
            print(f"    {name:13s} " + " | ".join(cells))


def theta_stream(keyframe_every: int) -> None:
    print(f"== θ per update, steady state (sign deltas, a keyframe every {keyframe_every} updates)")
    for env, obs_dim, act_dim, n in (("Hopper-v5", 11, 3, 40), ("Ant-v5", 105, 8, 400)):
        spec = PolicySpec("gaussian-mlp", obs_dim, act_dim)
        d = spec.num_params
        rng = np.random.default_rng(124)
        theta = spec.init(rng)
        target = theta.copy()
        m, v = np.zeros(d), np.zeros(d)
        direction = rng.standard_normal(d)
        mean, std = np.zeros(obs_dim, np.float32), np.ones(obs_dim, np.float32)
        follower = ThetaFollower()
        follower.feed(ThetaMessage(1, 0, theta, mean, std, 5.0))
        warm, measured = keyframe_every, 4 * keyframe_every
        sizes, t_enc, t_dec = [], [], []
        for u in range(1, warm + measured + 1):
            g = direction + 3.0 * rng.standard_normal(d)
            m = 0.9 * m + 0.1 * g
            v = 0.999 * v + 0.001 * g * g
            step = 0.01 * (m / (1 - 0.9**u)) / (np.sqrt(v / (1 - 0.999**u)) + 1e-8)
            target = (target.astype(np.float64) + step).astype(np.float32)
            mean = (mean + rng.normal(0, 1e-3, obs_dim)).astype(np.float32)
            std = (std * (1 + rng.normal(0, 1e-4, obs_dim))).astype(np.float32)
            t0 = time.perf_counter()
            scales, signs = quantize_delta(target, theta, DEFAULT_CHUNK)
            theta = apply_delta(theta, scales, signs, DEFAULT_CHUNK)
            if u % keyframe_every == 0:
                data = encode_theta(ThetaMessage(1, u, theta, mean, std, 5.0))
            else:
                delta = ThetaDelta(
                    1, u - 1, d, DEFAULT_CHUNK, scales, signs, mean, std, 5.0,
                    theta_digest(theta, mean, std),
                )  # fmt: skip
                data = encode_delta(delta)
            t1 = time.perf_counter()
            follower.feed(decode_theta_stream(data))
            t2 = time.perf_counter()
            assert follower.current is not None and follower.current.update == u
            assert follower.current.theta.tobytes() == theta.tobytes()
            if u > warm:
                sizes.append(len(data))
                t_enc.append(t1 - t0)
                t_dec.append(t2 - t1)
        raw = 4 * d
        per_update = float(np.mean(sizes))
        keyframe = max(sizes)
        delta_only = float(np.mean([s for s in sizes if s < keyframe]))
        full = len(encode_theta(ThetaMessage(1, 1, theta, mean, std, 5.0)))
        records = [
            Result(float(rng.normal(1000, 500)), int(rng.integers(0, 2**26)), 1000, 5000)
            for _ in range(n)
        ]
        replay = len(encode_results(records)) + 4 * 2 * obs_dim
        lag = float(np.sqrt(np.mean((target.astype(np.float64) - theta) ** 2)))
        print(
            f"  {env}: d = {d}, raw float32 θ = {raw} B; per update {per_update:.0f} B = "
            f"{per_update / raw:.4f} of raw (delta {delta_only:.0f} B, keyframe {keyframe} B "
            f"every {keyframe_every}); ÷ raw θ + obs stats {per_update / (raw + 8 * obs_dim):.4f}"
        )
        print(
            f"    alternatives per update: every θ in full {full} B ({full / raw:.3f}); replay of "
            f"N = {n} records + obs stats {replay} B ({replay / raw:.3f}), before the θ window"
        )
        print(
            f"    learner: quantize + apply + encode {np.median(t_enc) * 1e3:.2f} ms; worker: "
            f"decode + apply + digest {np.median(t_dec) * 1e3:.2f} ms (medians); RMS of Adam's θ "
            f"− adopted θ {lag:.4f} (lr 0.01)"
        )


def noise(quick: bool) -> None:
    size = 2**22 if quick else DEFAULT_TABLE_SIZE
    print(f"== noise table: seed {DEFAULT_TABLE_SEED}, {size} float32 ({size * 4 / 2**20:.0f} MiB)")
    threads = len(os.sched_getaffinity(0))
    for n in sorted({1, threads}):
        generate_noise(DEFAULT_TABLE_SEED, 2**20, threads=n)  # warm up
        t = _best_of(lambda n=n: generate_noise(DEFAULT_TABLE_SEED, size, threads=n), repeat=2)
        print(f"  generate in memory, {n} thread(s): {t:.2f} s ({size / t / 1e6:.0f} M/s)")
    base = "/dev/shm" if os.access("/dev/shm", os.W_OK) else None
    with tempfile.TemporaryDirectory(dir=base) as d:
        t = time.perf_counter()
        table = NoiseTable.shared(DEFAULT_TABLE_SEED, size, d)
        t_create = time.perf_counter() - t
        t = time.perf_counter()
        NoiseTable.shared(DEFAULT_TABLE_SEED, size, d)
        t_map = time.perf_counter() - t
        print(
            f"  shared in {d}: create {t_create:.2f} s, map existing {t_map * 1e3:.2f} ms, "
            f"digest {table.digest()}"
        )
        del table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a 16 MiB noise table only")
    parser.add_argument("--keyframe-every", type=int, default=LearnerOptions.keyframe_every)
    args = parser.parse_args()
    records()
    theta_messages()
    theta_stream(args.keyframe_every)
    noise(args.quick)


if __name__ == "__main__":
    main()
