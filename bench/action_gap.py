"""Does a run's policy work with its mean action, or only with the noise it was trained under?

    python bench/action_gap.py RUN_DIR [RUN_DIR ...] [--episodes 5]

Per run directory, from its checkpoint (θ_u and the observation statistics workers used) and its
metrics.jsonl:

* ``mean``: return of θ_u acting with the mean action (what the learner's evaluation measures),
  median over episodes; ``sampled``: θ_u with actions sampled from its Gaussian (gaussian-mlp
  only; training episodes act this way); ``perturbed``: θ_u + σε with sampled actions, a fresh ε
  per episode, i.e. a training episode. Deterministic policies give one figure for all three
  up to the perturbation.
* ``split``: the share of the run's evaluations after 0.5M timesteps whose mean-action return is
  below half the mean return of the current results of the batch at that update (perturbed θ,
  sampled actions): how often training and evaluation disagreed during the run.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np

from dfd.learner.state import load_state
from dfd.protocol.normalizer import normalize
from dfd.protocol.policy import KINDS, PolicySpec, actions, forward

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


def episode(env, spec, theta, mean, std, clip, rng, seed) -> tuple[float, int]:
    obs, _ = env.reset(seed=seed)
    ret, steps = 0.0, 0
    low, high = env.action_space.low, env.action_space.high
    while True:
        out = forward(spec, theta, normalize(obs, mean, std, clip)[None])
        obs, r, term, trunc, _ = env.step(actions(spec, out, low, high, rng)[0])
        ret += float(r)
        steps += 1
        if term or trunc:
            return ret, steps


def split_share(run: Path) -> tuple[int, int]:
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line]
    by_u = {r["update"]: r for r in rows if "batch_return_mean" in r}
    n = split = 0
    for r in rows:
        u, e = r.get("eval_update"), r.get("eval_return")
        if u is None or e is None:
            continue
        b = by_u.get(u + 1) or by_u.get(u)
        if not b or b["timesteps"] < 5e5:
            continue
        ref = b.get("current_return_mean")
        ref = b["batch_return_mean"] if ref is None else ref
        n += 1
        split += e < 0.5 * ref
    return split, n


def probe(run: Path, episodes: int) -> dict:
    cfg = tomllib.loads((run / "config.toml").read_text())
    state = load_state(run / "checkpoint.npz")
    env = gym.make(cfg["env"])
    hidden = tuple(cfg.get("hidden", (64, 64)))
    specs = [
        PolicySpec.from_spaces(k, env.observation_space, env.action_space, hidden) for k in KINDS
    ]
    spec = next(s for s in specs if s.num_params == state.theta.size)
    count = state.obs_count
    mean = np.asarray(state.obs_mean, np.float32)
    var = np.asarray(state.obs_m2) / max(count - 1, 1)
    std = np.sqrt(np.maximum(var, 1e-8)).astype(np.float32)
    clip = float(cfg.get("obs-clip", 5.0))
    sigma = float(cfg.get("sigma", 0.02))
    theta = state.theta
    rng = np.random.default_rng(0)

    def med(fn) -> float:
        return statistics.median(fn(i)[0] for i in range(episodes))

    out = {"run": str(run), "policy": spec.kind, "update": state.update}
    out["mean"] = med(lambda i: episode(env, spec, theta, mean, std, clip, None, 1000 + i))
    if spec.kind == "gaussian-mlp":
        out["sampled"] = med(
            lambda i: episode(env, spec, theta, mean, std, clip, np.random.default_rng(i), 1000 + i)
        )
    else:
        out["sampled"] = out["mean"]

    def perturbed(i: int):
        eps = rng.standard_normal(theta.size, dtype=np.float32)
        act_rng = np.random.default_rng(100 + i) if spec.kind == "gaussian-mlp" else None
        return episode(
            env, spec, theta + np.float32(sigma) * eps, mean, std, clip, act_rng, 2000 + i
        )

    out["perturbed"] = med(perturbed)
    out["split"], out["evals"] = split_share(run)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--episodes", type=int, default=5)
    args = ap.parse_args()
    print("| run | policy | update | mean action | sampled actions | θ+σε, sampled | split evals |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for run in args.runs:
        if not (run / "checkpoint.npz").exists():
            continue
        r = probe(run, args.episodes)
        share = f"{r['split']}/{r['evals']}" if r["evals"] else "-"
        print(
            f"| {r['run']} | {r['policy']} | {r['update']} | {r['mean']:.0f} | {r['sampled']:.0f} "
            f"| {r['perturbed']:.0f} | {share} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
