"""Time per gradient estimate: dfd.learner.estimators.estimate vs a naive explicit-λ version.

Run: ``python bench/estimator_bench.py`` (``--repeat R`` for more repeats).

Two shapes from the paper: N = 40 on the 64-64 gaussian-mlp for Hopper-v5 (d = 5318, Table 3)
and N = 400 for Ant (appendix A.2) on Ant-v5's 105-dim observations (d = 11984). Batches have
mixed staleness: 60% perturbations of θ_u, the rest spread over staleness 1–5, both signs.
The naive version builds the N×d float64 matrix of λ_i = σ s_i ε_i + θ_{u_i} − θ_u and applies
eq. (our_gradient_approximator) row by row in numpy; for fd/es it uses only the current rows. The
table prints the median ms per estimate, the ratio naive / fast, and the largest difference
between the two gradients relative to the gradient's largest entry.
"""

from __future__ import annotations

import argparse
import statistics
import time
from functools import partial

import numpy as np

from dfd.learner.batcher import ThetaWindow
from dfd.learner.estimators import METHODS, centered_ranks, estimate
from dfd.protocol.noise import NoiseTable
from dfd.protocol.records import Result, signed_seed, split_seed

SIGMA = 0.02
SHAPES = [(40, 5318), (400, 11984)]
TABLE_SIZE = 2**23


def make_batch(rng: np.random.Generator, noise: NoiseTable, n: int, d: int):
    u = 10
    window = ThetaWindow(20)
    theta = rng.normal(size=d).astype(np.float32)
    for k in range(u + 1):
        window.push(k, theta)
        theta = (theta + 0.01 * rng.normal(size=d)).astype(np.float32)
    staleness = np.where(rng.random(n) < 0.6, 0, rng.integers(1, 6, n))
    results = [
        Result(
            float(rng.normal()),
            signed_seed(noise.sample_offset(rng, d), int(rng.choice([1, -1]))),
            int(rng.integers(100, 1000)),
            int(u - k),
        )
        for k in staleness
    ]
    return results, window, u


def naive(method: str, results, theta_u, u, window, noise, sigma):
    d = theta_u.size
    used = [r for r in results if method == "dfd" or r.update == u]
    rewards = np.array([r.reward for r in used])
    lam = np.empty((len(used), d))
    eps = np.empty((len(used), d))
    for i, r in enumerate(used):
        offset, sign = split_seed(r.seed)
        eps[i] = sign * noise.get(offset, d)
        lam[i] = sigma * eps[i] + window.get(r.update) - theta_u.astype(np.float64)
    if method == "es":
        return centered_ranks(rewards) @ eps / (sigma * len(used))
    standardized = (rewards - rewards.mean()) / rewards.std()
    current = np.array([r.update == u for r in used])
    r_ref = standardized[current].mean() if 5 * current.sum() >= len(used) else 0.0
    weights = (standardized - r_ref) / np.einsum("ij,ij->i", lam, lam)
    return weights @ lam / len(used)


def median_ms(fn, repeat: int) -> float:
    fn()  # warm up
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=15)
    args = parser.parse_args()
    noise = NoiseTable.in_memory(123, TABLE_SIZE)
    rng = np.random.default_rng(0)
    header = ("method", "N", "d", "fast ms", "naive ms", "ratio", "rel diff")
    print("{:>6} {:>5} {:>6} {:>9} {:>9} {:>6} {:>9}".format(*header))
    for n, d in SHAPES:
        results, window, u = make_batch(rng, noise, n, d)
        theta_u = window.get(u)
        for method in METHODS:
            fast = partial(
                estimate,
                method,
                results,
                theta_u=theta_u,
                update=u,
                window=window,
                noise=noise,
                sigma=SIGMA,
            )
            slow = partial(naive, method, results, theta_u, u, window, noise, SIGMA)
            want = slow()
            diff = np.abs(fast().grad - want).max() / np.abs(want).max()
            t_fast = median_ms(fast, args.repeat)
            t_slow = median_ms(slow, args.repeat)
            print(
                f"{method:>6} {n:>5} {d:>6} {t_fast:>9.2f} {t_slow:>9.2f} "
                f"{t_slow / t_fast:>6.2f} {diff:>9.1e}"
            )


if __name__ == "__main__":
    main()
