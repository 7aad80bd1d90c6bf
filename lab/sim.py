"""A virtual-time cluster: the real learner and the real rollout engine on one core, virtual time.

W workers × K lockstep envs are simulated by W real :class:`~dfd.worker.engine.Engine` objects
(the same envs, policies, noise table and random streams as `dfd-worker`) and one real
:class:`~dfd.learner.service.Learner` (batcher, estimator, optimizer, θ window, normalizer,
evaluation bookkeeping). Only time is simulated: each worker's lockstep step takes
``cost.step_s(K) × speed_w`` virtual seconds, every message takes ``cost.latency_s``, each
update occupies the learner for ``cost.update_s(N)`` and each message it takes in for
``cost.ingest_s(records)``. Events run in virtual-time order (a
discrete-event simulation), so the learner sees results in the order a cluster of that speed would
deliver them, and each worker starts its episodes on the newest θ that would have reached it.

What is modelled as in the services (learner/service.py, worker/service.py):
- a worker adopts the newest θ that arrived before its next step; slots whose episode ended start
  the next one on it (the engine's own rule);
- results leave a worker at most every ``min(25 ms, a tenth of its estimate of the time between
  updates)``, the worker service's rule, together in one message; observation statistics when
  the engine says they are due (``Engine.obs_stats_due``: every ``obs_stat_every_s``, and sooner
  by their count), status (busy, envs) every 2 s;
- the learner works in passes, as its loop does: when it is free (or, idle, when a message
  arrives) it takes in every message that had arrived by then, which keeps it busy for their
  ingest cost, then updates if a batch is ready; messages that arrive meanwhile wait for the
  next pass. θ_{u+1} leaves it ``update_s`` after the batch was taken;
- evaluation episodes run on the workers, as the θ message's ``eval_quota`` asks. One deliberate
  difference: the service asks every worker process for at least one evaluation episode (and
  with more processes than ``eval_episodes`` evaluates that much less often,
  ``Learner.eval_every``); here the quota goes to just enough workers (rotating) to run
  ``eval_episodes`` at the fixed cadence. With W ≤ eval_episodes the two agree.

Not modelled: CPU contention between the learner and workers on one host (give ``step_s`` as
measured beside the learner to match such a run), message loss, worker churn.

Deterministic: for the same options and cost model the run directory's metrics are identical
(the physical seconds it took are reported apart, in summary.json ``sim.physical_s``).
"""

from __future__ import annotations

import dataclasses
import heapq
import json
import logging
import math
import time
from bisect import bisect_right
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dfd.learner.display import Progress
from dfd.learner.metrics import MetricsLog
from dfd.learner.options import LearnerOptions
from dfd.learner.service import (
    CHECKPOINT,
    CONFIG,
    METRICS,
    Learner,
    _env_facts,
    write_summary,
)
from dfd.learner.state import load_state, save_state
from dfd.protocol.codec import ThetaMessage
from dfd.protocol.noise import NoiseTable
from dfd.protocol.normalizer import RunningStat
from dfd.protocol.policy import PolicySpec
from dfd.protocol.records import Result
from dfd.protocol.runconfig import ANTITHETIC_METHODS
from dfd.protocol.status import WorkerStatus, encode_status
from dfd.worker.engine import Engine, default_envs_per_proc
from dfd.worker.relay import RELAY_EVERY_S, RELAY_OBS_EVERY_S
from dfd.worker.service import RESULTS_EVERY_S, RESULTS_PER_UPDATE, STATUS_EVERY_S

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CostModel:
    """Virtual durations. All in seconds."""

    step_s_by_k: dict[int, float]
    """One lockstep step of K envs (all K advance one env step), for the K measured or given."""
    update_base_s: float = 0.5e-3
    """Learner time per update, fixed part (optimizer, θ encode and publish, metrics)."""
    update_per_result_s: float = 20e-6
    """Learner time per result in the batch (ε gather, estimator)."""
    ingest_per_message_s: float = 0.0
    """Learner time per message taken in (decode, sender and type checks), whatever it holds."""
    ingest_per_result_s: float = 0.0
    """Learner time per record a results message holds (validation, batcher, worker figures)."""
    ingest_per_sender_s: float = 0.0
    """Learner time per process a host relay's message names (its share counted apart)."""
    latency_s: float = 1e-3
    """One-way message latency, learner ↔ worker."""
    speed_spread: float = 0.1
    """σ of log worker speed: worker w's steps take step_s × exp(σ z_w), z_w ~ N(0, 1)."""

    def step_s(self, k: int) -> float:
        if k in self.step_s_by_k:
            return self.step_s_by_k[k]
        # per-env cost interpolated in K between the nearest measured K (log-linear)
        ks = sorted(self.step_s_by_k)
        if not ks:
            raise ValueError("the cost model has no step cost")
        per_env = {q: self.step_s_by_k[q] / q for q in ks}
        if k <= ks[0]:
            return per_env[ks[0]] * k
        if k >= ks[-1]:
            return per_env[ks[-1]] * k
        i = bisect_right(ks, k)
        lo, hi = ks[i - 1], ks[i]
        f = (math.log(k) - math.log(lo)) / (math.log(hi) - math.log(lo))
        return k * math.exp((1 - f) * math.log(per_env[lo]) + f * math.log(per_env[hi]))

    def update_s(self, n: int) -> float:
        return self.update_base_s + self.update_per_result_s * n

    def ingest_s(self, records: int) -> float:
        """Learner time to take in one message of `records` results (0 for other messages)."""
        return self.ingest_per_message_s + self.ingest_per_result_s * records

    @classmethod
    def from_file(cls, path: Path | str, **override) -> CostModel:
        """A cost model from JSON (`to_dict`'s form); keyword arguments replace its fields."""
        data = json.loads(Path(path).read_text())
        data["step_s_by_k"] = {int(k): float(v) for k, v in data["step_s_by_k"].items()}
        data.update(override)
        return cls(**data)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["step_s_by_k"] = {str(k): v for k, v in self.step_s_by_k.items()}
        return d


@dataclass(frozen=True)
class SimOptions:
    learner: LearnerOptions
    workers: int = 2
    """Simulated worker processes W."""
    envs_per_worker: int = 0
    """Lockstep envs K per worker (0: the worker's default for the env)."""
    cost: CostModel | None = None
    """Virtual durations; None: measured on this machine when the run starts (`calibrate`)."""
    max_virtual_s: float = float("inf")
    """Stop when virtual time passes this, budget or not."""
    workers_per_host: int = 1
    """Workers of one host, whose results go through the host's relay as `dfd-worker --workers
    H` sends them (dfd.worker.relay): each worker sends by the worker service's rule, to the
    relay, which sends what it holds as one message, naming each worker's share, at most every
    `relay_every_s` (the first after a quiet spell at once); it also merges their observation
    deltas into one at most every RELAY_OBS_EVERY_S. The hop to the relay is free. 1: every
    worker sends its own messages to the learner."""
    relay_every_s: float = RELAY_EVERY_S
    """A host relay's interval (dfd-worker --relay-ms), with workers_per_host > 1."""
    results_every_s: float = 0.0
    """The least time between two results messages of a worker: each waits at least this long
    after its last, on top of the worker service's rule (a study knob for a learner that asks
    many workers to send less often; 0: the service's rule alone)."""
    start_from: Path | None = None
    """A checkpoint to continue from (a run directory's checkpoint.npz, real or simulated): θ,
    the optimizer, the normalizer, the θ window, pending results and the budget spent, as
    --resume restores them, on this cluster of fresh workers. None: θ_0."""

    @property
    def k(self) -> int:
        return self.envs_per_worker or default_envs_per_proc(self.learner.env)


# ====================================================================== calibration


def measure_step_s(
    env_id: str,
    k: int,
    policy: str = "gaussian-mlp",
    hidden=(64, 64),
    seconds: float = 1.0,
    seed: int = 0,
) -> float:
    """Seconds per lockstep step of `k` envs of the real engine at an initial θ, on this machine."""
    import gymnasium as gym

    env = gym.make(env_id)
    try:
        spec = PolicySpec.from_spaces(policy, env.observation_space, env.action_space, hidden)
    finally:
        env.close()
    noise = NoiseTable.shared()
    theta = spec.init(np.random.default_rng(seed)).astype(np.float32)
    msg = ThetaMessage(
        incarnation=1,
        update=0,
        theta=theta,
        obs_mean=np.zeros(spec.obs_dim, np.float32),
        obs_std=np.ones(spec.obs_dim, np.float32),
        obs_clip=5.0,
        eval_quota=0,
    )
    with Engine(
        env_id=env_id, env_kwargs={}, spec=spec, noise=noise, sigma=0.02, num_envs=k, seed=seed
    ) as engine:
        engine.set_theta(msg)
        engine.step_many(200, lambda: False)  # warm up
        best = float("inf")
        for _ in range(3):  # the fastest of three slices: the least disturbed by other load
            steps = max(50, int(seconds / 3 / (k * 60e-6)))
            t0 = time.perf_counter()
            engine.step_many(steps, lambda: False)
            best = min(best, (time.perf_counter() - t0) / steps)
    return best


def measure_update_s(
    opts: LearnerOptions, n_values=(40, 400), repeats: int = 15
) -> tuple[float, float]:
    """(fixed, per-result) seconds of a real update (estimate, optimizer, θ delta) by a fit."""
    obs_dim, act_dim, max_steps = _env_facts(opts.env)
    out = []
    for n in n_values:
        # a fixed N, all current: the study's hold is bookkeeping, the cost is the estimate's
        o = dataclasses.replace(
            opts, batch_size=n, eval_episodes=0, study_delay=0, study_delayed_fraction=0.0
        )
        learner = Learner.create(o, obs_dim, act_dim, max_steps)
        rng = np.random.default_rng(0)
        d = learner.spec.num_params
        times = []
        for _ in range(repeats):
            for _i in range(n):
                off = learner.noise.sample_offset(rng, d)
                learner.ingest_result(Result(float(rng.normal()), off, 10, learner.update))
            t0 = time.perf_counter()
            learner.step()
            learner.theta_wire(1)  # what the service publishes: a delta, or a keyframe
            times.append(time.perf_counter() - t0)
        out.append((n, float(np.min(times))))  # the least disturbed by other load
    return _line_through(out)


def _line_through(points: list[tuple[int, float]]) -> tuple[float, float]:
    """(intercept, slope) of the line through two (size, seconds) points, neither below 0."""
    (n0, t0), (n1, t1) = points
    per = max(0.0, (t1 - t0) / (n1 - n0))
    return max(0.0, t0 - per * n0), per


def measure_ingest_s(
    opts: LearnerOptions, sizes=(1, 16), records: int = 4000, repeats: int = 15
) -> tuple[float, float]:
    """(per-message, per-record) seconds the learner spends taking in results messages, by a fit
    over drains of about `records` records in messages of `sizes` records, taken in as the loop
    does (one drain as one block, `Learner.ingest_result_messages`) by a fresh learner, no more
    than its batcher keeps pending. Zenoh's receive path (its thread handing each sample to the
    inbox) is not included; bench/learner_load.py measures the learner with it."""
    from dfd.protocol.keys import Keys
    from dfd.protocol.records import encode_results

    obs_dim, act_dim, max_steps = _env_facts(opts.env)
    o = dataclasses.replace(opts, eval_episodes=0, study_delay=0, study_delayed_fraction=0.0)
    rng = np.random.default_rng(0)
    out = []
    for m in sizes:
        times = []
        for _ in range(repeats):
            learner = Learner.create(o, obs_dim, act_dim, max_steps)
            # the learner reads only the incarnation and worker off a results key
            key = Keys(o.run_id or "calibrate").results_for(learner.incarnation, "w0")
            d = learner.spec.num_params
            messages = max(1, min(records, learner.batcher.max_pending) // m)
            payloads = [
                (
                    key,
                    encode_results(
                        [
                            Result(float(rng.normal()), learner.noise.sample_offset(rng, d), 10, 0)
                            for _ in range(m)
                        ]
                    ),
                )
                for _ in range(messages)
            ]
            t0 = time.perf_counter()
            learner.ingest_result_messages(payloads)
            times.append((time.perf_counter() - t0) / messages)
        out.append((m, float(np.min(times))))  # the least disturbed by other load
    return _line_through(out)


def measure_sender_s(
    opts: LearnerOptions, records: int = 16, messages: int = 250, repeats: int = 15
) -> float:
    """Seconds the learner spends per process a host relay's message names: drains of
    `messages` messages of `records` records, each naming as many senders, against the same
    messages from one worker each, taken in as the loop does; the difference per sender."""
    from dfd.protocol.keys import Keys
    from dfd.protocol.records import encode_results
    from dfd.protocol.relay import encode_senders

    obs_dim, act_dim, max_steps = _env_facts(opts.env)
    o = dataclasses.replace(opts, eval_episodes=0, study_delay=0, study_delayed_fraction=0.0)
    rng = np.random.default_rng(0)
    best = {}
    for senders in (0, records):
        times = []
        for _ in range(repeats):
            learner = Learner.create(o, obs_dim, act_dim, max_steps)
            key = Keys(o.run_id or "calibrate").results_for(learner.incarnation, "relay")
            d = learner.spec.num_params
            attachment = encode_senders(list(range(records)), [1] * records) if senders else None
            drain = [
                (
                    key,
                    encode_results(
                        [
                            Result(float(rng.normal()), learner.noise.sample_offset(rng, d), 10, 0)
                            for _ in range(records)
                        ]
                    ),
                    attachment,
                )
                for _ in range(min(messages, learner.batcher.max_pending // records))
            ]
            t0 = time.perf_counter()
            learner.ingest_result_messages(drain)
            times.append((time.perf_counter() - t0) / len(drain))
        best[senders] = float(np.min(times))
    return max(0.0, (best[records] - best[0]) / records)


def calibrate(opts: SimOptions, ks: tuple[int, ...] | None = None, **cost_kw) -> CostModel:
    """A cost model measured on this machine: step cost for K (and the K given), update cost,
    ingest cost."""
    lo = opts.learner
    ks = tuple(sorted(set(ks or ()) | {opts.k}))
    steps = {k: measure_step_s(lo.env, k, lo.resolved_policy, tuple(lo.hidden)) for k in ks}
    base, per = measure_update_s(lo)
    msg, rec = measure_ingest_s(lo)
    return CostModel(
        step_s_by_k=steps,
        update_base_s=base,
        update_per_result_s=per,
        ingest_per_message_s=msg,
        ingest_per_result_s=rec,
        ingest_per_sender_s=measure_sender_s(lo),
        **cost_kw,
    )


# ====================================================================== the simulation


@dataclass
class _Outbox:
    """Results waiting to leave a worker (for the learner, or for its host's relay)."""

    key: str
    last_send: float = 0.0
    pending: list[Result] = field(default_factory=list)


@dataclass
class _Relay:
    """A host relay: its workers' batches, (worker key, results), waiting for its next message."""

    last_send: float = -math.inf
    pending: list[tuple[str, list[Result]]] = field(default_factory=list)
    obs: RunningStat | None = None  # its workers' observation deltas, merged
    last_obs: float = -math.inf


@dataclass
class _Worker:
    index: int
    engine: Engine
    step_s: float
    key: str
    outbox: _Outbox
    relay: _Relay | None = None
    theta_seen: int = -1  # index into the published θ list
    update_seen: int = -1
    update_s: float = RESULTS_EVERY_S * RESULTS_PER_UPDATE
    last_update_t: float = 0.0
    last_obs: float = 0.0
    last_status: float = -math.inf  # the first status goes out at once, as the service's


class VirtualCluster:
    """One simulated run; `run()` writes the run directory and returns summary.json's dict."""

    def __init__(self, opts: SimOptions, cost: CostModel) -> None:
        self.opts = opts
        self.cost = cost
        lo = opts.learner
        obs_dim, act_dim, max_steps = _env_facts(lo.env)
        incarnation = 1  # a fixed incarnation keeps the run deterministic
        if opts.start_from is None:
            self.learner = Learner.create(lo, obs_dim, act_dim, max_steps)
        else:
            state = load_state(opts.start_from)
            self.learner = Learner.restore(lo, state, obs_dim, act_dim, max_steps)
            incarnation = 2 if state.incarnation == 1 else 1  # not the learner it continues
        self.learner.incarnation = incarnation
        self.learner.run_config = dataclasses.replace(
            self.learner.run_config, incarnation=incarnation
        )
        rng = np.random.default_rng(np.random.SeedSequence(lo.seed, spawn_key=(7,)))
        z = rng.standard_normal(opts.workers)
        k = opts.k
        base = cost.step_s(k)
        self.workers: list[_Worker] = []
        hosts: dict[int, _Relay] = {}
        for w in range(opts.workers):
            engine = Engine(
                env_id=lo.env,
                env_kwargs={},
                spec=self.learner.spec,
                noise=self.learner.noise,
                sigma=lo.sigma,
                num_envs=k,
                seed=int(np.random.SeedSequence(lo.seed, spawn_key=(8, w)).generate_state(1)[0]),
                antithetic=lo.method in ANTITHETIC_METHODS,
            )
            relay = None
            if opts.workers_per_host > 1:
                h, slot = divmod(w, opts.workers_per_host)
                relay = hosts.setdefault(h, _Relay())
                key = f"sim/host-{h}.{slot}"  # the id a relayed worker has (relay_worker_id)
            else:
                key = f"sim/worker-{w}"
            step_s = base * math.exp(cost.speed_spread * z[w])
            self.workers.append(_Worker(w, engine, step_s, key, _Outbox(key), relay))
        # θ messages as published: (arrival time at workers, message with and without quota)
        self._pubs: list[tuple[float, ThetaMessage, ThetaMessage, frozenset[int]]] = []
        self._pub_times: list[float] = []
        self._arrivals: list[tuple[float, int, str, object]] = []  # (t, seq, kind, payload)
        self._seq = 0
        self._lt = 0.0  # the learner's clock
        self._free_at = 0.0
        self._eval_turn = 0
        self._evals: list[tuple[int, float]] = []  # completed since the last update row
        self._rows: list[dict] = []
        self.eval_env_steps = 0

    # -------------------------------------------------------------- learner side
    def _publish(self, t: float) -> None:
        lr = self.learner
        W = len(self.workers)
        msg = lr.theta_message(1)  # quota if evaluating: every episode, to one worker
        plain = dataclasses.replace(msg, eval_quota=0) if msg.eval_quota else msg
        chosen: frozenset[int] = frozenset()
        if msg.eval_quota:
            episodes = self.opts.learner.eval_episodes
            per = -(-episodes // W)
            n = -(-episodes // per)
            chosen = frozenset((self._eval_turn + j) % W for j in range(n))
            self._eval_turn = (self._eval_turn + n) % W
            msg = dataclasses.replace(msg, eval_quota=per)
            lr.evals.expect(msg.update, n * per)  # every episode asked for, not the first back
        arrive = t + self.cost.latency_s
        self._pubs.append((arrive, msg, plain, chosen))
        self._pub_times.append(arrive)

    def _ingest(self, t: float, kind: str, payload: object) -> float:
        """Take in one message; returns its cost in learner time."""
        lr = self.learner
        if kind == "results":
            key, results = payload
            lr.ingest_records(key, results, t)
            return self.cost.ingest_s(len(results))
        if kind == "relayed":  # one message: each worker's share taken in under its own id
            for key, results in payload:
                lr.ingest_records(key, results, t)
            records = sum(len(results) for _, results in payload)
            return self.cost.ingest_s(records) + self.cost.ingest_per_sender_s * len(payload)
        if kind == "obs":
            lr.obs_stat.merge(payload)
        else:
            key, status = payload
            lr.ingest_status(key, status, t)
        return self.cost.ingest_s(0)

    def _advance_learner(self, t: float) -> None:
        """Run the learner's passes that begin by virtual time `t` (no message sent after `t`
        can reach it before then). A pass begins when the learner is free and has work (a
        ready batch, or messages waiting), or, idle, when the next message arrives; it takes
        in the messages that had arrived by then (those arriving exactly when a busy learner
        frees up wait, as a pass's drain comes after its update) and then makes one update if
        a batch is ready. An update's results and θ follow from what was taken in, so a pass
        is run whole even when it ends after `t`."""
        lr = self.learner
        arrivals = self._arrivals
        while True:
            free = max(self._free_at, self._lt)
            ta = arrivals[0][0] if arrivals else math.inf
            ready = lr.budget_left > 0 and lr.ready()
            idle = not ready and ta >= free  # then the next message starts the pass
            start = ta if idle else free
            if start > t:
                return
            while arrivals and (arrivals[0][0] < start or (idle and arrivals[0][0] == start)):
                ta, _, kind, payload = heapq.heappop(arrivals)
                self._lt = max(self._lt, ta)
                cost = self._ingest(ta, kind, payload)
                if cost:
                    self._free_at = max(self._free_at, self._lt) + cost
                self._evals += [(u, mean) for u, mean, _n in lr.completed_evals()]
            if lr.budget_left > 0 and lr.ready():
                self._update(max(self._free_at, self._lt))

    def _update(self, s: float) -> None:
        lr = self.learner
        fields = lr.step()
        done = s + self.cost.update_s(fields["batch_size"])  # the results this update used
        self._lt = s
        self._free_at = done
        self._publish(done)
        evals, self._evals = self._evals, []
        self._rows += lr.update_rows(fields, done, evals, len(self.workers), s)

    # -------------------------------------------------------------- worker side
    def _send(self, t: float, kind: str, payload: object) -> None:
        self._seq += 1
        heapq.heappush(self._arrivals, (t + self.cost.latency_s, self._seq, kind, payload))

    def _adopt(self, wk: _Worker, t: float) -> None:
        i = bisect_right(self._pub_times, t) - 1
        if i > wk.theta_seen:
            _, msg, plain, chosen = self._pubs[i]
            wk.theta_seen = i
            wk.engine.set_theta(msg if wk.index in chosen else plain)
            u = msg.update
            if wk.update_seen >= 0 and u > wk.update_seen:
                per_update = (t - wk.last_update_t) / (u - wk.update_seen)
                wk.update_s = 0.8 * wk.update_s + 0.2 * per_update
            wk.update_seen, wk.last_update_t = u, t

    def _step_worker(self, wk: _Worker, t: float) -> float:
        self._adopt(wk, t)
        eval_before = wk.engine.counters.eval_episodes
        results = wk.engine.step_many(1)
        t_end = t + wk.step_s
        if results:
            if wk.engine.counters.eval_episodes != eval_before:
                self.eval_env_steps += sum(r.length for r in results if r.seed is None)
            wk.outbox.pending += results
        send_every = max(
            self.opts.results_every_s, min(RESULTS_EVERY_S, wk.update_s / RESULTS_PER_UPDATE)
        )
        box = wk.outbox
        if box.pending and t_end - box.last_send >= send_every:
            if wk.relay is None:
                self._send(t_end, "results", (box.key, box.pending))
            else:
                wk.relay.pending.append((box.key, box.pending))
            box.pending = []
            box.last_send = t_end
        relay = wk.relay
        if (
            relay is not None
            and relay.pending
            and t_end - relay.last_send >= self.opts.relay_every_s
        ):
            # the relay sends when due; it is looked at when one of its workers steps
            self._send(t_end, "relayed", relay.pending)
            relay.pending = []
            relay.last_send = t_end
        if wk.engine.obs_stats_due(t_end - wk.last_obs, self.learner.run_config.obs_stat_every_s):
            delta = wk.engine.take_obs_delta()
            if relay is None:
                self._send(t_end, "obs", delta)
            elif relay.obs is None:
                relay.obs = delta
            else:
                relay.obs.merge(delta)
            wk.last_obs = t_end
        if (
            relay is not None
            and relay.obs is not None
            and t_end - relay.last_obs >= RELAY_OBS_EVERY_S
        ):
            self._send(t_end, "obs", relay.obs)
            relay.obs = None
            relay.last_obs = t_end
        if t_end - wk.last_status >= STATUS_EVERY_S:
            status = WorkerStatus(
                busy=1.0,
                env_steps=wk.engine.env_steps,
                rss=0,
                envs=wk.engine.num_envs,
                episodes=wk.engine.counters.episodes,
            )
            self._send(t_end, "status", (wk.key, encode_status(status)))
            wk.last_status = t_end
        return t_end

    # -------------------------------------------------------------- the run
    def run(self, run_dir: Path) -> dict:
        lr = self.learner
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / CONFIG).write_text(self.opts.learner.to_toml() + sim_toml(self.opts, self.cost))
        t_phys = time.monotonic()
        self._publish(0.0)
        heap = [(self.cost.latency_s, w) for w in range(len(self.workers))]  # first θ fetched
        heapq.heapify(heap)
        reason = "budget"
        with (
            Progress(self.opts.learner.progress, self.opts.learner.total_timesteps) as progress,
            MetricsLog(
                run_dir / METRICS,
                append=False,
                buffering=1 << 16,
                tensorboard=self.opts.learner.resolved_tensorboard_dir,
            ) as metrics,
        ):
            written = 0
            while lr.budget_left > 0:
                t, w = heap[0]
                if t > self.opts.max_virtual_s:
                    reason = "max_virtual_s"
                    break
                self._advance_learner(t)
                while written < len(self._rows):
                    metrics.write(self._rows[written])
                    if "timesteps" in self._rows[written]:
                        progress.show(self._rows[written])
                    written += 1
                if lr.budget_left <= 0:
                    break
                heapq.heapreplace(heap, (self._step_worker(self.workers[w], t), w))
            self._advance_learner(self._free_at)
            progress.close()
            self._evals += [(u, mean) for u, mean, _n in lr.completed_evals()]
            self._rows += lr.eval_rows(self._evals, final=True)
            for row in self._rows[written:]:
                metrics.write(row)
        wall = self._free_at
        save_state(run_dir / CHECKPOINT, lr.to_state(wall))
        summary = lr.summary(wall, reason)
        steps = sum(wk.engine.env_steps for wk in self.workers)
        summary["sim"] = {
            "workers": len(self.workers),
            "envs_per_worker": self.opts.k,
            "envs_in_flight": len(self.workers) * self.opts.k,
            "virtual_s": wall,
            "physical_s": round(time.monotonic() - t_phys, 1),
            "env_steps_simulated": steps,
            "eval_env_steps": self.eval_env_steps,
            "cost": self.cost.to_dict(),
        }
        write_summary(run_dir, summary)
        for wk in self.workers:
            wk.engine.close()
        return summary


def sim_toml(opts: SimOptions, cost: CostModel) -> str:
    lines = [
        "",
        "# virtual-time cluster",
        f"sim-workers = {opts.workers}",
        f"sim-envs-per-worker = {opts.k}",
        f"sim-latency-s = {cost.latency_s!r}",
        f"sim-speed-spread = {cost.speed_spread!r}",
        f"sim-update-base-s = {cost.update_base_s!r}",
        f"sim-update-per-result-s = {cost.update_per_result_s!r}",
        f"sim-ingest-per-message-s = {cost.ingest_per_message_s!r}",
        f"sim-ingest-per-result-s = {cost.ingest_per_result_s!r}",
        f"sim-ingest-per-sender-s = {cost.ingest_per_sender_s!r}",
        "sim-step-s-by-k = { "
        + ", ".join(f'"{k}" = {v!r}' for k, v in sorted(cost.step_s_by_k.items()))
        + " }",
    ]
    if opts.results_every_s:
        lines.append(f"sim-results-every-s = {opts.results_every_s!r}")
    if opts.workers_per_host > 1:
        lines.append(f"sim-workers-per-host = {opts.workers_per_host}")
        lines.append(f"sim-relay-every-s = {opts.relay_every_s!r}")
    if opts.start_from is not None:
        lines.append(f"sim-start-from = {json.dumps(str(opts.start_from))}")
    return "\n".join(lines) + "\n"


def simulate(opts: SimOptions) -> dict:
    """Run one simulated training run into the learner options' run directory."""
    cost = opts.cost if opts.cost is not None else calibrate(opts)
    cluster = VirtualCluster(opts, cost)
    return cluster.run(opts.learner.resolved_run_dir)
