"""Worker throughput: env steps/s of the dfd engine against raw mj_step and a plain gymnasium loop.

For each environment, side by side in one process, interleaved in short slices round after round
(so that load from other programs on the machine hits every variant alike), with the paper's
policy (gaussian-mlp 64-64) at its initial θ perturbed with σ = 0.02:

* raw      ``mujoco.mj_step(model, data, nstep=frame_skip)`` alone, timed call by call, from states
           (with their controls) recorded on the plain loop below; for Ant-v5 also ``raw+rne``,
           with the ``mj_rnePostConstraint`` gymnasium runs after each Ant step (its observation
           reads the contact forces it computes);
* raw, engine's states   the same, from states the engine (default K) stepped its copies from,
           every few steps over 2000 steps of each slot, replayed slot by slot in time order
           (for Ant with ``mj_rnePostConstraint``);
* plain    the plain gymnasium loop a one-env worker would run: ``gym.make(env_id)``, one
           ``Policy(θ + σε)`` per episode, ``normalize`` + ``Policy.act`` + ``env.step`` per step;
* K=...    ``dfd.worker.engine.Engine`` with K envs in lockstep, ``step_many(200, until)`` in a
           loop, back every 25 ms as the worker service has it.

Rates are medians over the rounds; ratios to raw are computed within each round, then the median.
Each variant is divided by raw mj_step on the states it visits itself (the engine's rows by
"raw, engine's states", the plain loop by "raw"), and also by "raw" on the plain loop's states:
the two raw figures differ by what the trajectories happen to cost to simulate.

Then, per K, a worker process on its own, driven as the worker service drives the engine
(``step_many``, results encoded, a new θ every ``--update-every`` s with an evaluation quota every
fifth, observation deltas taken and encoded every second): its env steps/s, its busy fraction
busy_s / wall time, and its peak RSS (the shared noise table's pages count in RSS as they are
touched; they are shared by every worker process on the host).

    python bench/worker_throughput.py                          # the full table (several minutes)
    python bench/worker_throughput.py --envs Hopper-v5 --ks 16 --rounds 3 --slice 0.3
    python bench/worker_throughput.py --no-terminate   # 1000-step episodes everywhere
"""

from __future__ import annotations

import argparse
import dataclasses
import multiprocessing as mp
import os
import platform
import resource
import statistics
import time
from typing import Any

ENVS = ["Hopper-v5", "Walker2d-v5", "HalfCheetah-v5", "Ant-v5"]
RAW_ENGINE = "raw, engine's states"
SIGMA = 0.02


def _setup(env_id: str, kwargs: dict, noise: tuple) -> tuple[Any, Any, Any, Any]:
    import gymnasium as gym
    import numpy as np

    from dfd.protocol.codec import ThetaMessage
    from dfd.protocol.noise import NoiseTable
    from dfd.protocol.policy import PolicySpec

    env = gym.make(env_id, **kwargs)
    spec = PolicySpec.from_spaces("gaussian-mlp", env.observation_space, env.action_space)
    msg = ThetaMessage(
        incarnation=1,
        update=0,
        theta=spec.init(np.random.default_rng(0)),
        obs_mean=np.zeros(spec.obs_dim, np.float32),
        obs_std=np.ones(spec.obs_dim, np.float32),
        obs_clip=5.0,
    )
    return env, spec, msg, NoiseTable.shared(*noise)


class _Plain:
    """The plain loop, resumable slice by slice; records states for the raw measurement."""

    def __init__(self, env: Any, spec: Any, msg: Any, noise: Any) -> None:
        import numpy as np

        from dfd.protocol.normalizer import normalize
        from dfd.protocol.policy import Policy

        self.env, self.spec, self.msg, self.noise = env, spec, msg, noise
        self.rng = np.random.default_rng(1)
        self._normalize, self._policy = normalize, Policy
        self.obs, _ = env.reset(seed=0)
        self.pol = self._new_policy()
        self.episodes = 0

    def _new_policy(self) -> Any:
        import numpy as np

        d, noise, env = self.spec.num_params, self.noise, self.env
        eps = noise.get(noise.sample_offset(self.rng, d), d)
        alpha = self.msg.theta + np.float32(SIGMA) * eps
        return self._policy(self.spec, alpha, env.action_space.low, env.action_space.high)

    def record(self, n: int) -> Any:
        """n integration states (with the policy's ctrl) along the loop's own trajectory."""
        import mujoco
        import numpy as np

        u, msg, what = self.env.unwrapped, self.msg, mujoco.mjtState.mjSTATE_INTEGRATION
        states = np.zeros((n, mujoco.mj_stateSize(u.model, what)))
        for i in range(n):
            x = self._normalize(self.obs, msg.obs_mean, msg.obs_std, msg.obs_clip)
            a = self.pol.act(x, self.rng)
            u.data.ctrl[:] = a
            mujoco.mj_getState(u.model, u.data, states[i], what)
            self._step(a)
        return states

    def _step(self, a: Any) -> None:
        self.obs, _, term, trunc, _ = self.env.step(a)
        if term or trunc:
            self.episodes += 1
            self.obs, _ = self.env.reset()
            self.pol = self._new_policy()

    def run(self, seconds: float) -> int:
        msg, norm, step, clock = self.msg, self._normalize, self._step, time.perf_counter
        mean, std, clip = msg.obs_mean, msg.obs_std, msg.obs_clip
        deadline, n = clock() + seconds, 0
        while True:
            for _ in range(32):
                step(self.pol.act(norm(self.obs, mean, std, clip), self.rng))
            n += 32
            if clock() >= deadline:
                return n


class _Raw:
    """mj_step alone from recorded states, timed call by call."""

    def __init__(self, env_id: str, kwargs: dict, states: Any, rne: bool) -> None:
        import gymnasium as gym
        import mujoco

        u = gym.make(env_id, **kwargs).unwrapped
        self.m, self.d, self.fs = u.model, u.data, u.frame_skip
        self.states, self.rne, self.i = states, rne, 0
        self.what = mujoco.mjtState.mjSTATE_INTEGRATION

    def run(self, seconds: float) -> tuple[int, float]:
        import mujoco

        m, d, fs, what, states = self.m, self.d, self.fs, self.what, self.states
        step, post, setstate, clock = (
            mujoco.mj_step, mujoco.mj_rnePostConstraint, mujoco.mj_setState, time.perf_counter
        )  # fmt: skip
        deadline, n, busy = clock() + seconds, 0, 0.0
        while clock() < deadline:
            for _ in range(32):
                setstate(m, d, states[self.i], what)
                self.i = (self.i + 1) % len(states)
                t = clock()
                step(m, d, fs)
                if self.rne:
                    post(m, d)
                busy += clock() - t
            n += 32
        return n, busy


def _compare_child(
    env_id: str,
    kwargs: dict,
    ks: list[int],
    rounds: int,
    slice_s: float,
    n_states: int,
    noise: tuple,
) -> dict[str, list[dict]]:
    from dfd.worker.engine import Engine, default_envs_per_proc

    env, spec, msg, table = _setup(env_id, kwargs, noise)
    plain = _Plain(env, spec, msg, table)
    states = plain.record(n_states)
    raws = {"raw": _Raw(env_id, kwargs, states, rne=False)}
    if env_id.startswith("Ant"):
        raws["raw+rne"] = _Raw(env_id, kwargs, states, rne=True)
    rec = Engine(
        env_id=env_id, env_kwargs=kwargs, spec=spec, noise=table, sigma=SIGMA,
        num_envs=default_envs_per_proc(env_id, kwargs), seed=12345,
    )  # fmt: skip
    rec.set_theta(msg)
    engine_states = _record_engine_states(rec, n_states)
    rec.close()
    if engine_states is not None:
        raws[RAW_ENGINE] = _Raw(env_id, kwargs, engine_states, rne=env_id.startswith("Ant"))
    clock = time.perf_counter
    engines, sim_time = {}, {}
    for K in ks:
        eng = Engine(
            env_id=env_id,
            env_kwargs=kwargs,
            spec=spec,
            noise=table,
            sigma=SIGMA,
            num_envs=K,
            seed=K,
        )
        eng.set_theta(msg)
        engines[f"K={K}"] = eng
        sim_time[f"K={K}"] = _time_sim_loop(eng, clock)
    out: dict[str, list[dict]] = {}
    for r in range(-1, rounds):  # round -1 warms everything up and is not kept
        rnd: dict[str, dict] = {}
        for name, raw in raws.items():
            n, busy = raw.run(slice_s)
            rnd[name] = {"rate": n / busy}
        t0, e0 = clock(), plain.episodes
        n = plain.run(slice_s)
        rnd["plain"] = {"rate": n / (clock() - t0), "eps": plain.episodes - e0, "steps": n}
        for name, eng in engines.items():
            t0, s0, n_res, deadline = clock(), eng.env_steps, 0, clock() + slice_s
            sim0 = sim_time[name][0]
            while clock() < deadline:  # back every 25 ms, as the service calls it
                due = clock() + 0.025
                n_res += len(eng.step_many(200, lambda due=due: clock() >= due))
            steps = eng.env_steps - s0
            rnd[name] = {
                "rate": steps / (clock() - t0),
                "eps": n_res,
                "steps": steps,
                "sim_us": (sim_time[name][0] - sim0) / steps * 1e6,
            }
        if r >= 0:
            for name, v in rnd.items():
                # every variant against raw mj_step on the states it visits itself, and against
                # raw on the plain loop's states
                own = RAW_ENGINE if name.startswith("K=") and RAW_ENGINE in rnd else "raw"
                v["ratio"] = v["rate"] / rnd[own]["rate"]
                v["ratio_plain_states"] = v["rate"] / rnd["raw"]["rate"]
                out.setdefault(name, []).append(v)
    for eng in engines.values():
        eng.close()
    return out


def _record_engine_states(eng: Any, n: int, span: int = 2000) -> Any:
    """n integration states (with their controls) the engine's K rows were stepped from, slot by
    slot in time order, as raw mj_step replays a trajectory; None if the env has no fast path.

    Every stride-th lockstep step is kept, so that each slot's record spans ``span`` steps (two
    1000-step episodes) and not just the start of its first episode, which costs less to
    simulate than the rest for HalfCheetah."""
    import math

    import numpy as np

    sims = getattr(eng._vec, "_sims", None)
    if sims is None:
        return None
    K = eng.num_envs
    stride = max(1, math.ceil(span * K / n))
    rows: list[Any] = []
    inner, calls = sims.step, [0]

    def recording(nstep: int) -> None:
        if calls[0] % stride == 0:
            rows.append(sims.state.copy())
        calls[0] += 1
        inner(nstep)

    sims.step = recording
    while len(rows) * K < n:
        eng.step_many(200)
    sims.step = inner
    per_slot = np.stack(rows, axis=1)  # (K, records, nstate)
    return per_slot.reshape(-1, per_slot.shape[-1])[:n]


def _time_sim_loop(eng: Any, clock: Any) -> list[float]:
    """Accumulate the time the engine's envs spend in their simulator loop (mj_step per copy,
    then the state gather), timed once per lockstep step; returns the running total, [seconds]."""
    vec, total = eng._vec, [0.0]
    inner = vec._step_sims

    def timed(actions: Any) -> None:
        t = clock()
        inner(actions)
        total[0] += clock() - t

    vec._step_sims = timed
    return total


def _worker_child(
    env_id: str, kwargs: dict, K: int, seconds: float, update_every: float, noise: tuple
) -> dict:
    import numpy as np

    from dfd.protocol.normalizer import encode_obs_delta
    from dfd.protocol.records import encode_results
    from dfd.worker.engine import Engine
    from dfd.worker.service import RESULTS_EVERY_S

    env, spec, msg, table = _setup(env_id, kwargs, noise)
    env.close()
    rng = np.random.default_rng(2)
    eng = Engine(
        env_id=env_id, env_kwargs=kwargs, spec=spec, noise=table, sigma=SIGMA, num_envs=K, seed=3
    )
    eng.set_theta(msg)
    clock = time.perf_counter
    t_warm = clock() + min(1.0, seconds / 4)
    while clock() < t_warm:
        eng.step_many(200)
    eng.take_obs_delta()
    t0 = clock()
    busy0, steps0 = eng.busy_s, eng.env_steps
    next_update, last_obs, deadline = t0 + update_every, t0, t0 + seconds
    theta, update = msg.theta.copy(), 0
    pending, next_send = [], t0 + RESULTS_EVERY_S
    while True:
        # back when results are due or a θ is (the service: when one has arrived)
        due = min(next_send, next_update)
        pending += eng.step_many(200, lambda due=due: clock() >= due)
        now = clock()
        if pending and now >= next_send:  # one message per RESULTS_EVERY_S, as the service
            encode_results(pending)
            pending, next_send = [], now + RESULTS_EVERY_S
        if now >= deadline:
            break
        if now >= next_update:  # a new θ, as the learner would publish it
            update += 1
            theta = theta + np.float32(1e-3) * rng.standard_normal(theta.shape, np.float32)
            quota = 1 if update % 5 == 0 else 0
            eng.set_theta(dataclasses.replace(msg, update=update, theta=theta, eval_quota=quota))
            next_update += update_every
        if eng.obs_stats_due(now - last_obs, 1.0):  # the service's rule, every_s of its config
            encode_obs_delta(eng.take_obs_delta())
            last_obs = now
    wall = clock() - t0
    out = {
        "rate": (eng.env_steps - steps0) / wall,
        "busy": (eng.busy_s - busy0) / wall,
        "rss": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
        "private": _rss_anon(),
        "fast": eng.fast,
    }
    eng.close()
    return out


def _rss_anon() -> int:
    """Resident private (anonymous) memory now, in bytes; 0 where /proc is missing."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("RssAnon:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def _in_child(fn: Any, *args: Any) -> Any:
    with mp.get_context("spawn").Pool(1) as pool:
        return pool.apply(fn, args)


def _machine() -> str:
    model = "unknown CPU"
    try:
        with open("/proc/cpuinfo") as f:
            model = next(ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    import gymnasium
    import mujoco
    import numpy

    return (
        f"{model}, {os.cpu_count()} logical CPUs; Python {platform.python_version()}, numpy "
        f"{numpy.__version__}, mujoco {mujoco.__version__}, gymnasium {gymnasium.__version__}"
    )


def main(argv: list[str] | None = None) -> None:
    from dfd.protocol.noise import DEFAULT_TABLE_SEED, DEFAULT_TABLE_SIZE, NoiseTable
    from dfd.worker.engine import DEFAULT_ENVS_PER_PROC, default_envs_per_proc

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--envs", nargs="+", default=ENVS)
    p.add_argument(
        "--ks", type=lambda s: [int(k) for k in s.split(",")], default=None,
        help=f"envs per process to measure (default 1,{DEFAULT_ENVS_PER_PROC},8,16)",
    )  # fmt: skip
    p.add_argument("--rounds", type=int, default=10, help="interleaved rounds")
    p.add_argument("--slice", type=float, default=0.5, help="seconds per variant per round")
    p.add_argument("--states", type=int, default=20000, help="recorded states for raw mj_step")
    p.add_argument("--worker-seconds", type=float, default=6.0, help="worker run per K (0: skip)")
    p.add_argument("--update-every", type=float, default=0.25, help="seconds between new θ")
    p.add_argument("--noise-size", type=int, default=DEFAULT_TABLE_SIZE)
    p.add_argument(
        "--no-terminate", action="store_true",
        help="Hopper, Walker2d, Ant with terminate_when_unhealthy=False: every episode runs to "
        "the time limit, as a trained policy's do (no per-episode costs every ~20 steps)",
    )  # fmt: skip
    args = p.parse_args(argv)
    ks = args.ks or sorted({1, DEFAULT_ENVS_PER_PROC, 8, 16})
    noise = (DEFAULT_TABLE_SEED, args.noise_size)
    NoiseTable.shared(*noise)  # build the host's table once, before the children map it
    print(f"machine: {_machine()}; load average {os.getloadavg()[0]:.2f} at start")
    if args.no_terminate:
        print("terminate_when_unhealthy=False for Hopper, Walker2d and Ant")
    print(
        f"{args.rounds} rounds x {args.slice:g} s slices; worker runs {args.worker_seconds:g} s; "
        f"default K = {DEFAULT_ENVS_PER_PROC} for every env",
        flush=True,
    )
    lines = [
        "| env | variant | env steps/s | ÷ raw mj_step, own states (IQR) "
        "| ÷ raw, plain loop's states | µs/step (sim loop) | mean ep. len | busy "
        "| RSS MiB: peak (private) |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for env_id in args.envs:
        kwargs = {"terminate_when_unhealthy": False} if args.no_terminate and env_id in (
            "Hopper-v5", "Walker2d-v5", "Ant-v5"
        ) else {}  # fmt: skip
        per = _in_child(
            _compare_child, env_id, kwargs, ks, args.rounds, args.slice, args.states, noise
        )
        workers = {}
        if args.worker_seconds > 0:
            for K in ks:
                workers[f"K={K}"] = _in_child(
                    _worker_child, env_id, kwargs, K, args.worker_seconds, args.update_every, noise
                )
        for name, rs in per.items():
            rate = statistics.median(r["rate"] for r in rs)
            ratio = statistics.median(r["ratio"] for r in rs)
            q = sorted(r["ratio"] for r in rs)
            spread = f" ({q[len(q) // 4]:.3f}–{q[(3 * len(q)) // 4]:.3f})" if len(q) >= 4 else ""
            vs_plain = f"{statistics.median(r['ratio_plain_states'] for r in rs):.3f}"
            ep = ""
            if "eps" in rs[0]:
                ep = f"{sum(r['steps'] for r in rs) / max(1, sum(r['eps'] for r in rs)):.0f}"
            us = f"{1e6 / rate:.1f}"
            if "sim_us" in rs[0]:
                us += f" ({statistics.median(r['sim_us'] for r in rs):.1f})"
            busy = rss = ""
            if name in workers:
                w = workers[name]
                busy = f"{w['busy']:.4f}"
                rss = f"{w['rss'] / 2**20:.0f} ({w['private'] / 2**20:.0f})"
            label = name
            if name.startswith("K="):
                default = default_envs_per_proc(env_id, kwargs)
                label = f"engine {name}" + (" (default)" if name[2:] == str(default) else "")
            lines.append(
                f"| {env_id} | {label} | {rate:.0f} | {ratio:.3f}{spread} | {vs_plain} | {us} "
                f"| {ep} | {busy} | {rss} |"
            )
        print("\n".join(lines[-len(per) :]), flush=True)
    print("\n" + "\n".join(lines))


if __name__ == "__main__":
    main()
