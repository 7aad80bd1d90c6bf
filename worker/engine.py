"""The worker's rollout engine: K environments in lockstep, one batched forward pass per step.

Paper, Algorithm 2 (DFD Worker), without the wait: every slot runs episodes back to back, each on
α = θ_u + σε (ES: the antithetic pair θ_u ± σε, §2.2) formed once when the episode starts, from
the newest θ the process holds, and yields one ``Result(R(α), seed, T, u)`` (§3.2) when it ends.
Evaluation episodes of θ_u itself (mean action, ``seed=None``) run when a θ message asks for them
(its ``eval_quota``). Observations are standardized with the message's mean/std and clipped to
±obs_clip (appendix A.2), exactly as :func:`dfd.protocol.normalizer.normalize` does.

Speed is the simulator's. The K slots hold K *different* parameter vectors, stacked layer by
layer, so each layer of the policy is one ``np.matmul`` over (K, 1, in) @ (K, in, out): numpy runs
the same per-row BLAS call as :func:`dfd.protocol.policy.forward` on one observation, so actions
are bit for bit those of :class:`~dfd.protocol.policy.Policy` (``np.einsum`` would be 2-3x slower
here and sums in another order). The environments are stepped by :mod:`dfd.worker.fastenv`
(gymnasium's semantics, MuJoCo stepped directly). The hot loop only writes into preallocated
buffers; raw observations are buffered and pushed into the running statistics in blocks, never
per step per slot.

Random streams, all derived from the engine's ``seed`` (:func:`rng_for`, :func:`reset_seed`):
noise-table offsets; Gaussian action noise, one (K, A) float32 block per step, so that with K = 1
the stream is exactly a plain ``Policy.act(obs, rng)`` loop's; and each slot's first reset seed
(later resets continue the slot env's own generator, as a plain gymnasium loop does).
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from dfd.protocol.noise import NoiseTable
from dfd.protocol.normalizer import RunningStat
from dfd.protocol.policy import PolicySpec
from dfd.protocol.records import Result, signed_seed
from dfd.worker.fastenv import VecEnv, clip_into, make_vec_env

if TYPE_CHECKING:
    from dfd.protocol.codec import ThetaMessage

__all__ = [
    "DEFAULT_ENVS_PER_PROC",
    "MAX_PENDING_EVALS_PER_ENV",
    "STAT_BLOCK_STEPS",
    "default_envs_per_proc",
    "BatchedPolicy",
    "Engine",
    "EngineCounters",
    "reset_seed",
    "rng_for",
]

log = logging.getLogger(__name__)

DEFAULT_ENVS_PER_PROC = 4
"""Environments per worker process (the CLI's ``--envs-per-worker``), for every env. Every env in
flight adds to the share of each batch evaluated on an older θ: E envs in flight and N results per
update make about E/N updates per episode. On Hopper-v5, whose late results are the long
episodes (they score higher for a reason unrelated to their perturbation, docs/scaling.md),
learning per env step was measured best with E/N ≈ 0.2 (2 processes × 4 envs, N = 40: median
eval over 3 seeds 1610 at 3M timesteps, every seed past 1500) against E/N ≈ 0.8 (2 × 16: 1026,
two seeds of three on the 1000 plateau). On HalfCheetah-v5, whose episodes all run to the time
limit, 2 × 4 (N = 40) against 2 × 32 (N = 80), 3M timesteps, 3 seeds, median of the final-1M
evaluation: DFD 2343 against 2134, FD 2871 against 1570, ES 2845 against 1614 (FD and ES, which
drop delayed results, made 62 updates instead of 19), at 37,000 env steps/s against 48,800
(docs/scaling.md, "Fixed-length episodes"). Throughput costs 12 % against 16 envs on Hopper-v5
(bench/worker_throughput.py, docs/performance.md: 0.797 against 0.905 of raw mj_step), much less
than what each env step gains. More envs per process pay off once the learner's N grows with
them (--batch-size auto)."""


def default_envs_per_proc(env_id: str, env_kwargs: dict | None = None) -> int:
    """The default envs per process for ``env_id``: :data:`DEFAULT_ENVS_PER_PROC` for every env
    (the arguments are there for a rule that would depend on the env)."""
    return DEFAULT_ENVS_PER_PROC


MAX_PENDING_EVALS_PER_ENV = 4
"""Evaluation episodes that may wait for a free slot, per slot (the newest quota always fits)."""

STAT_BLOCK_STEPS = 64
"""Lockstep iterations of raw observations buffered before one ``RunningStat.push_batch``."""

OBS_STATS_GROWTH = 0.1
"""`Engine.obs_stats_due`: observation statistics go out once the observations since the last
delta are this share of all this engine has sent (and at least OBS_DELTA_MIN_COUNT), besides
every ``obs_stat_every_s`` seconds. The learner's normalizer is a running mean and variance over
every observation, so its figures then lag the workers' by at most about a tenth of the data,
however fast the cluster steps: on a time cadence alone, 64 one-env Hopper-v5 workers made
~150 updates, nearly the whole plateau, on unnormalized observations before the first delta came
(docs/scaling.md). The deltas this adds are few: ~10 + log(n / 2000) / log 1.1 for n
observations, 35 over 20k, 75 over a million; ARS and OpenAI's ES merge their observation
statistics at every iteration."""
OBS_DELTA_MIN_COUNT = 200
"""The fewest observations a delta carries before it is sent for its count (not its age)."""

_STREAMS = {"offsets": 0, "actions": 1}
_RESETS = 2


def rng_for(seed: int, stream: str) -> np.random.Generator:
    """The engine's generator for ``stream``: "offsets" (noise-table offsets) or "actions"."""
    key = _STREAMS[stream]
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=(key,))))


def reset_seed(seed: int, slot: int) -> int:
    """The seed of slot ``slot``'s first ``env.reset``; its later resets pass no seed."""
    ss = np.random.SeedSequence(seed, spawn_key=(_RESETS, slot))
    return int(ss.generate_state(1, np.uint32)[0])


class BatchedPolicy:
    """K policies of one spec; :meth:`set` loads policy k's θ.

    :meth:`forward` and :meth:`act` equal :func:`dfd.protocol.policy.forward` and
    :func:`dfd.protocol.policy.actions` applied row by row, bit for bit; the Gaussian noise of
    :meth:`act` is one ``rng.standard_normal((K, A), dtype=float32)`` draw, i.e. the rows' draws in
    row order. The K parameter vectors are the rows of one (K, d) float32 array, :attr:`params`, in
    the flat layout of :class:`PolicySpec` (W then b per layer): each layer's weights are a
    (K, in, out) view of it whose matrices are contiguous, which is all the per-row BLAS call needs,
    so a new α is written into its row once and its weights are never copied. The biases are
    copied into contiguous (K, 1, out) arrays (:meth:`load`): an add over views strided by d costs
    twice as much, every step. Results are written to internal buffers, valid until the next
    call.
    """

    def __init__(
        self, spec: PolicySpec, num: int, act_low: np.ndarray, act_high: np.ndarray
    ) -> None:
        self.spec = spec
        K, A = num, spec.act_dim
        self.params = np.zeros((K, spec.num_params), np.float32)
        """(K, d): row k is policy k's θ; the layers' weights and biases are views of it."""
        # per layer (W, b or None, output), and (slice of θ, bias array) per bias
        self._layers: list[tuple[np.ndarray, np.ndarray | None, np.ndarray]] = []
        self._biases: list[tuple[slice, np.ndarray]] = []
        for (w, b), (fan_in, fan_out) in zip(spec.param_slices(), spec.layer_shapes(), strict=True):
            W = self.params[:, w].reshape(K, fan_in, fan_out)
            if not (np.shares_memory(W, self.params) and W.strides[1:] == (4 * fan_out, 4)):
                raise RuntimeError("the stacked weights must be views of the parameter rows")
            B = None
            if b is not None:
                B = np.zeros((K, 1, fan_out), np.float32)
                self._biases.append((b, B.reshape(K, fan_out)))
            self._layers.append((W, B, np.zeros((K, 1, fan_out), np.float32)))
        self._x = np.zeros((K, 1, spec.obs_dim), np.float32)
        self.x = self._x.reshape(K, spec.obs_dim)
        """The (K, obs_dim) float32 input buffer :meth:`forward` reads when given None."""
        self._out = self._layers[-1][2].reshape(K, spec.out_dim)
        self._mean = self._out[:, :A]  # gaussian-mlp: means, then variances mapped to [0, 1]
        self._var_in = self._out[:, A:]
        self._tanh = spec.kind != "linear"
        self._gaussian = spec.kind == "gaussian-mlp"
        self._act = np.zeros((K, A), np.float32)
        self._var = np.zeros((K, A), np.float32)
        self._z = np.zeros((K, A), np.float32)
        self._low = _bound(act_low, A)
        self._high = _bound(act_high, A)

    def set(self, k: int, theta_d: np.ndarray) -> None:
        """Policy k's parameters: θ in the flat layout of :class:`PolicySpec` (float32, (d,))."""
        np.copyto(self.params[k], theta_d)
        self.load(k)

    def load(self, k: int) -> None:
        """Make policy k use what :attr:`params` row k now holds (written in place)."""
        row = self.params[k]
        for sl, B in self._biases:
            np.copyto(B[k], row[sl])

    def forward(self, obs_norm: np.ndarray | None = None) -> np.ndarray:
        """Outputs (K, out_dim) for normalized observations (K, obs_dim), or for :attr:`x`."""
        if obs_norm is not None:
            np.copyto(self.x, obs_norm, casting="same_kind")
        x = self._x
        for W, B, h in self._layers:
            np.matmul(x, W, out=h)
            if B is not None:
                np.add(h, B, out=h)
            if self._tanh:
                np.tanh(h, out=h)
            x = h
        return self._out

    def act(self, rng: np.random.Generator, explore: np.ndarray | None = None) -> np.ndarray:
        """Actions (K, A) from the last :meth:`forward`; ``explore`` (K, 1) False = mean action.

        Deterministic kinds ignore ``rng``; "gaussian-mlp" draws z for every row either way.
        """
        a = self._act
        if self._gaussian:
            # a = mean + sqrt((out[:, A:] + 1) * 0.5) * z
            v = self._var
            np.add(self._var_in, np.float32(1.0), out=v)
            np.multiply(v, np.float32(0.5), out=v)
            np.sqrt(v, out=v)
            rng.standard_normal(dtype=np.float32, out=self._z)
            np.multiply(v, self._z, out=v)
            if explore is None:
                np.add(self._mean, v, out=a)
            else:
                np.copyto(a, self._mean)
                np.add(a, v, out=a, where=explore)
        else:
            np.copyto(a, self._out)
        clip_into(a, self._low, self._high, out=a)
        return a


def _bound(value: np.ndarray, n: int) -> np.ndarray | np.float32:
    """Action bound(s) as float32: one scalar when all equal (numpy's faster path), else (n,)."""
    row = np.broadcast_to(np.asarray(value, np.float32), (n,)).copy()
    return row[0] if (row == row[0]).all() else row


@dataclass
class EngineCounters:
    """What the engine did, and what it had to drop (never silently)."""

    episodes: int = 0
    """Training episodes finished (Results made)."""
    eval_episodes: int = 0
    """Evaluation episodes finished (Results made)."""
    nonfinite_returns: int = 0
    """Episodes whose return was NaN or infinite: dropped, no Result is made."""
    broken_pairs: int = 0
    """Antithetic pairs whose −ε half was not run because θ changed after the +ε half ended."""
    evals_dropped: int = 0
    """Queued evaluation episodes dropped unstarted because newer quotas overfilled the queue."""


class _Slot:
    """Bookkeeping of one lockstep slot (its arrays live in the engine)."""

    __slots__ = ("evaluation", "norm", "offset", "pair", "seed", "seeded", "sign", "update")

    def __init__(self) -> None:
        self.norm: object = None  # the θ message whose normalization the slot's rows hold
        self.seeded = False  # its env had its first, seeded reset
        self.evaluation = False
        self.offset = 0
        self.sign = 1
        self.seed: int | None = None
        self.update = 0
        self.pair: tuple[int, int] | None = None  # (offset, θ generation) of a pending −ε half


class Engine:
    """Runs episodes forever in ``num_envs`` lockstep slots; see the module docstring."""

    def __init__(
        self,
        *,
        env_id: str,
        env_kwargs: dict,
        spec: PolicySpec,
        noise: NoiseTable,
        sigma: float,
        num_envs: int,
        seed: int,
        antithetic: bool = False,
        max_episode_steps: int | None = None,
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
        sigma = float(sigma)
        if not np.isfinite(sigma) or sigma < 0:
            raise ValueError(f"sigma must be finite and >= 0, got {sigma}")
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ValueError(f"seed must be an int >= 0, got {seed!r}")
        self.spec = spec
        self.noise = noise
        self.sigma = sigma
        self.antithetic = bool(antithetic)
        self.seed = seed
        self.counters = EngineCounters()
        self._d = spec.num_params
        self._sigma32 = np.float32(sigma)
        vec = make_vec_env(env_id, env_kwargs, num_envs, max_episode_steps)
        self._vec: VecEnv | None = vec
        try:
            if (vec.obs_dim, vec.act_dim) != (spec.obs_dim, spec.act_dim):
                raise ValueError(
                    f"{env_id} has obs_dim {vec.obs_dim} and act_dim {vec.act_dim}, but the policy "
                    f"spec has {spec.obs_dim} and {spec.act_dim}"
                )
            self._policy = BatchedPolicy(spec, num_envs, vec.act_low, vec.act_high)
        except BaseException:
            vec.close()
            raise
        K, n_obs = num_envs, spec.obs_dim
        # per-slot normalization of the θ message each episode started on (float64, so the
        # arithmetic is normalize()'s whatever the observation dtype)
        self._obs_mean = np.zeros((K, n_obs), np.float64)
        self._obs_std = np.ones((K, n_obs), np.float64)
        self._obs_lo = np.zeros((K, 1), np.float64)
        self._obs_hi = np.zeros((K, 1), np.float64)
        self._norm = np.zeros((K, n_obs), np.float64)
        self._clip: tuple[np.float64, np.float64] | None = None  # (lo, hi) if all slots' agree
        self._explore = np.ones((K, 1), bool)  # False on evaluation slots (mean action)
        self._evaluating = False  # some slot runs an evaluation episode
        self._n_evaluating = 0  # how many
        self._ret = np.zeros(K, np.float64)
        self._done = np.zeros(K, bool)
        self._stat_buf = np.zeros((STAT_BLOCK_STEPS, K, n_obs), np.float64)
        self._stat_n = 0
        self._stat = RunningStat(n_obs)
        self.obs_sent = 0
        """Observations in the deltas `take_obs_delta` has returned."""
        self._offset_rng = rng_for(seed, "offsets")
        self._action_rng = rng_for(seed, "actions")
        self._slots = [_Slot() for _ in range(K)]
        self._free = list(range(K))  # slots whose next episode starts at the next step
        self._msg: ThetaMessage | None = None
        self._msg_key: tuple[int, int] | None = None
        self._generation = 0  # bumped by every new θ message
        self._evals: deque[list] = deque()  # [message, evaluation episodes still to start]
        self._env_steps = 0
        self._busy_s = 0.0

    # ------------------------------------------------------------------ interface

    @property
    def num_envs(self) -> int:
        return len(self._slots)

    @property
    def env_steps(self) -> int:
        """Environment steps run so far (training and evaluation)."""
        return self._env_steps

    @property
    def busy_s(self) -> float:
        """Seconds spent inside :meth:`step_many` (stepping and evaluating)."""
        return self._busy_s

    @property
    def fast(self) -> bool:
        """True when the MuJoCo fast path steps the environments."""
        return self._vec is not None and self._vec.fast

    def set_theta(self, msg: ThetaMessage) -> None:
        """Make ``msg`` the newest θ: episodes that start from now on use it.

        Its ``eval_quota`` evaluation episodes are queued once per (incarnation, update): the same
        message again changes nothing. Queued evaluations of older messages still run, on their θ.
        """
        key = (int(msg.incarnation), int(msg.update))
        if key == self._msg_key:
            return
        self._check_message(msg)
        self._msg, self._msg_key = msg, key
        self._generation += 1
        if msg.eval_quota > 0:
            self._evals.append([msg, int(msg.eval_quota)])
            # evaluations start only as slots free up; if quotas arrive faster than that, the
            # oldest (least useful to the learner) give way
            limit = max(MAX_PENDING_EVALS_PER_ENV * self.num_envs, int(msg.eval_quota))
            pending = sum(n for _, n in self._evals)
            while pending > limit:
                entry = self._evals[0]
                drop = min(entry[1], pending - limit)
                entry[1] -= drop
                pending -= drop
                self.counters.evals_dropped += drop
                if entry[1] == 0:
                    self._evals.popleft()

    def step_many(self, max_steps: int, until: Callable[[], bool] | None = None) -> list[Result]:
        """Advance all slots together for up to ``max_steps`` steps; the Results of the episodes
        that ended.

        Without ``until`` the call returns at the first step where an episode ended. With it,
        ``until()`` is asked at each such step and the call goes on while it says False (the
        worker service asks whether a new θ has arrived or results are due). Either way the slots
        whose episode ended start their next episode at the next step, on the newest θ the
        engine holds: a caller hands a newer θ in (``set_theta``) between calls.
        """
        if self._msg is None:
            raise RuntimeError("step_many before set_theta: the engine has no θ to run")
        if self._vec is None:
            raise RuntimeError("step_many after close")
        t0 = time.perf_counter()
        out: list[Result] = []
        try:
            for _ in range(max_steps):
                if self._free:
                    for k in self._free:
                        self._start(k, self._slots[k])
                    self._free.clear()
                if self._step():
                    np.logical_or(self._vec.terminated, self._vec.truncated, out=self._done)
                    out += self._finish(np.flatnonzero(self._done).tolist())
                    if until is None or until():
                        return out
            return out
        finally:
            self._busy_s += time.perf_counter() - t0

    def take_obs_delta(self) -> RunningStat:
        """Statistics of the raw observations the policy acted on since the last call."""
        self._flush_stats()
        delta = self._stat.delta_and_reset()
        self.obs_sent += delta.count
        return delta

    @property
    def obs_pending(self) -> int:
        """Observations recorded since the last `take_obs_delta`."""
        return self._stat.count + self._stat_n * self.num_envs

    def obs_stats_due(self, since_s: float, every_s: float) -> bool:
        """Whether to take and send the observation delta now, `since_s` seconds after the
        last: every `every_s` seconds, and sooner once it holds OBS_STATS_GROWTH of all the
        observations sent so far (at least OBS_DELTA_MIN_COUNT). Never for an empty delta."""
        pending = self.obs_pending
        if pending == 0:
            return False
        return since_s >= every_s or pending >= max(
            OBS_DELTA_MIN_COUNT, OBS_STATS_GROWTH * self.obs_sent
        )

    def close(self) -> None:
        if self._vec is not None:
            self._vec.close()
            self._vec = None

    def __enter__(self) -> Engine:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ episodes

    def _check_message(self, msg: ThetaMessage) -> None:
        for name, arr, n in (
            ("theta", msg.theta, self._d),
            ("obs_mean", msg.obs_mean, self.spec.obs_dim),
            ("obs_std", msg.obs_std, self.spec.obs_dim),
        ):
            if arr.shape != (n,) or arr.dtype != np.float32:
                raise ValueError(
                    f"θ message {msg.update}: {name} is {arr.dtype} {arr.shape}, this engine's "
                    f"policy needs float32 ({n},)"
                )

    def _start(self, k: int, slot: _Slot) -> None:
        """Start slot k's next episode: the −ε half of its pair, an evaluation, or a new α."""
        msg = self._msg
        vec = self._vec
        assert msg is not None and vec is not None
        was_evaluation = slot.evaluation
        pair, slot.pair = slot.pair, None
        if pair is not None and pair[1] != self._generation:
            self.counters.broken_pairs += 1
            pair = None
        if pair is None and self._evals:
            entry = self._evals[0]
            msg = entry[0]
            entry[1] -= 1
            if entry[1] == 0:
                self._evals.popleft()
            slot.evaluation, slot.seed = True, None
            self._policy.set(k, msg.theta)
        else:
            if pair is not None:
                slot.offset, slot.sign = pair[0], -1
            else:
                slot.offset, slot.sign = self.noise.sample_offset(self._offset_rng, self._d), 1
                if self.antithetic:
                    slot.pair = (slot.offset, self._generation)
            slot.evaluation = False
            slot.seed = signed_seed(slot.offset, slot.sign)
            # α = θ + (sign σ) ε, once per episode, straight into this slot's parameter row
            sigma = self._sigma32 if slot.sign == 1 else -self._sigma32
            alpha = self._policy.params[k]
            np.multiply(self.noise.get(slot.offset, self._d), sigma, out=alpha)
            np.add(alpha, msg.theta, out=alpha)
            self._policy.load(k)
        slot.update = msg.update
        if slot.evaluation != was_evaluation:
            self._explore[k] = not slot.evaluation
            self._n_evaluating += 1 if slot.evaluation else -1
            self._evaluating = self._n_evaluating > 0
        if slot.norm is not msg:
            self._obs_mean[k] = msg.obs_mean
            self._obs_std[k] = msg.obs_std
            self._obs_lo[k] = -msg.obs_clip
            self._obs_hi[k] = msg.obs_clip
            slot.norm = msg
            # one clip bound for all slots (the usual case) lets numpy take its scalar path
            c = np.float64(msg.obs_clip)
            self._clip = (-c, c) if (self._obs_hi == c).all() else None
        self._ret[k] = 0.0
        vec.reset(k, None if slot.seeded else reset_seed(self.seed, k))
        slot.seeded = True

    def _finish(self, ks: list[int]) -> list[Result]:
        vec = self._vec
        assert vec is not None
        out: list[Result] = []
        elapsed = vec.elapsed
        for k in ks:
            slot = self._slots[k]
            self._free.append(k)
            ret = float(self._ret[k])
            if not math.isfinite(ret):
                self.counters.nonfinite_returns += 1
                log.warning("dropped an episode with a non-finite return (%r)", ret)
                continue
            out.append(Result(ret, slot.seed, int(elapsed[k]), slot.update))
            if slot.evaluation:
                self.counters.eval_episodes += 1
            else:
                self.counters.episodes += 1
        return out

    # ------------------------------------------------------------------ the hot loop

    def _step(self) -> bool:
        """One lockstep step of every slot; True if an episode ended."""
        vec = self._vec
        assert vec is not None
        obs = vec.obs
        self._stat_buf[self._stat_n] = obs
        self._stat_n += 1
        if self._stat_n == STAT_BLOCK_STEPS:
            self._flush_stats()
        # normalize(): clip((obs − mean) / std, ±clip) in float64, then float32 policy input
        n = self._norm
        np.subtract(obs, self._obs_mean, out=n)
        np.divide(n, self._obs_std, out=n)
        lo, hi = (self._obs_lo, self._obs_hi) if self._clip is None else self._clip
        clip_into(n, lo, hi, out=n)
        pol = self._policy
        np.copyto(pol.x, n, casting="same_kind")  # (a clip cast into float32 would buffer)
        pol.forward()
        a = pol.act(self._action_rng, self._explore if self._evaluating else None)
        ended = vec.step(a)
        np.add(self._ret, vec.reward, out=self._ret)
        self._env_steps += len(self._slots)
        return ended

    def _flush_stats(self) -> None:
        if self._stat_n:
            self._stat.push_batch(self._stat_buf[: self._stat_n].reshape(-1, self.spec.obs_dim))
            self._stat_n = 0
