"""The learner service: the loop that turns workers' results into updates of θ.

Paper, section "DFD Implementation" (Algorithm 1, DFD Learner): transmit θ_u and u, collect N
results, standardize rewards, form λ_i = σε_i + θ_{u_i} − θ_u, compute g_DFD, update θ, repeat until
the timestep budget is spent. Evaluation of θ_u runs on the workers (the paper's suggestion for
when the learner would otherwise stall), on the mean policy, and never counts in the budget.

`Learner` is the loop's state and logic, without a clock source or a transport; `serve` wires it
to the Zenoh transport, the run directory and the terminal.

When results come faster than updates use them, the learner degrades by one rule, with bounded
memory and every result counted (summary.json `rejected_by_reason`, the batcher's counters):

1. Each pass of the loop takes everything in the inbox and ingests it, a message at a time on
   arrays (`Learner.ingest_columns`), then makes every update whose batch is complete, then
   drains again. θ goes out after the pass's last update, and after any update whose θ is to be
   evaluated or when θ travels as deltas; the θs in between are counted (``theta_skipped``).
   Ingest costs a few µs per message plus well under a µs per record, so updates run at the
   estimator's pace whatever the arrival rate.
2. The batcher keeps at most `max_pending` results (64 batches); beyond that the oldest pending
   ones are dropped as `overflow_dropped` (their timesteps count in the budget, like any result
   not used). Batches are taken in arrival order from what is kept; results whose θ left the
   window meanwhile are `stale_dropped`.
3. The inbox between Zenoh's threads and the loop holds at most 200,000 messages and 64 MiB; a
   message arriving at a full inbox is dropped: its records are counted as `inbox_overflow`, other
   messages as `inbox_overflow_obs` / `inbox_overflow_status`. It fills only while the loop is
   held up (a stopped process), not from a high arrival rate.
4. A worker host's relay (`dfd-worker --relay-ms`) holds at most 65,536 results while its link
   upstream blocks; what it drops is reported with its next message and counted here as
   `relay_overflow`.
"""

from __future__ import annotations

import heapq
import json
import logging
import math
import os
import secrets
import signal
import subprocess
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from itertools import chain
from pathlib import Path

import numpy as np

from dfd.learner.batcher import (
    VERDICTS,
    Batcher,
    EvalTracker,
    StudyBatcher,
    ThetaWindow,
    Verdict,
    auto_batch_size,
    study_rng,
)
from dfd.learner.diagnostics import batch_diagnostics, split_diagnostics
from dfd.learner.display import Progress
from dfd.learner.estimators import RUNNING_BATCHES, Estimate, estimate
from dfd.learner.figures import fmt_count, fmt_return, fmt_sig
from dfd.learner.final_eval import (
    MIN_EVALS,
    STUDY_SCORE_UPDATES,
    FinalEval,
    final_eval,
    study_score,
)
from dfd.learner.metrics import MetricsLog
from dfd.learner.optim import Adam, make_optimizer
from dfd.learner.options import LearnerOptions
from dfd.learner.progress import UpdateRate
from dfd.learner.state import LearnerState, StateError, load_state, restore_rng, save_state
from dfd.protocol.beat import ThetaBeat, encode_beat
from dfd.protocol.codec import ThetaMessage, encode_theta
from dfd.protocol.delta import DEFAULT_CHUNK, ThetaDelta, apply_delta, encode_delta, quantize_delta
from dfd.protocol.errors import ProtocolError
from dfd.protocol.keys import Keys, parse_results_key_worker
from dfd.protocol.noise import NoiseTable
from dfd.protocol.normalizer import RunningStat, decode_obs_delta
from dfd.protocol.policy import PolicySpec
from dfd.protocol.records import (
    Result,
    ResultColumns,
    columns_from_fields,
    decode_result_columns,
    result_fields,
    split_seed,
)
from dfd.protocol.relay import MAX_SLOT, decode_senders, relay_worker_id
from dfd.protocol.replay import ReplayDelta, ReplayState, apply_replay, encode_replay, encode_state
from dfd.protocol.runconfig import RunConfig, encode_run_config
from dfd.protocol.status import (
    LearnerStatus,
    WorkerStatus,
    decode_status,
    encode_learner_status,
)

log = logging.getLogger(__name__)

CHECKPOINT = "checkpoint.npz"
METRICS = "metrics.jsonl"
SUMMARY = "summary.json"
CONFIG = "config.toml"
CHECKPOINT_MIN_INTERVAL_S = 2.0
"""A checkpoint (an fsync of the whole state) at most this often, however fast updates come."""
THETA_REPEAT_S = 2.0
"""With no update for this long, θ_u goes out again: its keyframe when every θ travels in full,
under deltas (--keyframe-every > 1) a beat (dfd.protocol.beat: incarnation, update and digest,
~25 bytes), the latest-θ query's answer left as it was. A worker that was not connected when θ_u
went out (it reconnected to a restarted learner, or its link was down) would otherwise keep
working for a θ no learner uses, and a learner waiting for results of θ_u would wait forever; a
worker that does not hold θ_u fetches it when the beat names it, and for every worker a repeat is
a sign of life (--pause-after-s). A slow learner (N = 400 on a long-episode task takes tens of
seconds an update) so sends ~25 bytes per THETA_REPEAT_S between updates under deltas, not a
7.5 KB replay or a 43 KB keyframe."""
OBS_STATS_MIN_COUNT = 10_000
"""The observation statistics the θ messages carry (the workers' normalizer) stay the identity
(mean 0, std 1) until the learner's statistics hold at least this many observations. Workers
send theirs soon (dfd.worker.engine.OBS_STATS_GROWTH), and the first few hundred come from the
first policies' short episodes near the initial state: a std from them is tiny, every later
input is scaled up by it and clipped, and learning suffered. Simulated InvertedPendulum-v5 as
tests/integration/test_training.py runs it (linear policy, N = 20, 2 × 2 envs, 8 seeds):
normalizing from the first 200 observations of each worker reached an evaluation of 500 on 2 of
8 seeds; from 10,000 in all, 8 of 8, after a median of 24 updates (on a once-a-second cadence
alone, 8 of 8 after 67; docs/scaling.md)."""
LEARNER_STATUS_EVERY_S = 1.0
"""The figures the ``learner_status`` queryable answers with are refreshed this often."""
STATUS_FRESH_S = 10.0
"""A worker's status counts in the metrics for this long (workers report every 2 s): a worker that
left stops weighing on ``worker_busy_fraction``."""
FLEET_REFRESH_S = 1.0
"""The workers' aggregate figures (envs in flight for auto N, busy, RSS) are recomputed at most
this often, and at once when a worker appears or changes its envs."""
MAX_RESULT_KEYS = 100_000
"""Parsed result keys remembered (one per worker process and learner incarnation)."""


@dataclass(frozen=True, slots=True)
class _Relayed:
    """A host relay's message: slot `slots[j]` of relay `relay` sent the next `counts[j]`
    records (the worker ``<relay>.<slot>``)."""

    relay: str
    slots: tuple[int, ...]
    counts: tuple[int, ...]


_Sender = str | None | _Relayed
"""Who sent a message's records: a worker id (None if the key names none), or a host relay."""
_REJECTED = object()
_FUTURE = VERDICTS.index(Verdict.FUTURE_REJECTED)
_STALE = VERDICTS.index(Verdict.STALE_DROPPED)
_EVALUATION = VERDICTS.index(Verdict.EVALUATION)
MAX_TRACKED_WORKERS = 10_000
"""Workers whose last status is kept; statuses from more are dropped (``status_overflow``)."""
LOOKAHEAD_UPDATES = 10
"""--lookahead auto: F is the mean staleness of the results of this many last updates."""
STATE_WINDOW_UPDATES = 100
STATE_WINDOW_MARGIN = 2
"""A replay state carries the θs of the last (the largest staleness of a result in the last
STATE_WINDOW_UPDATES updates + STATE_WINDOW_MARGIN) updates, not the whole --max-staleness window:
on Hopper-v5 at 2 × 4 envs that is ~5 θs instead of 50, a state of ~10 raw θs instead of 55."""


class _RateLimitedLog:
    """Logs the first few events of each reason, then one line every `every` seconds."""

    def __init__(self, every: float = 10.0, first: int = 3) -> None:
        self.every, self.first = every, first
        self._seen: Counter[str] = Counter()
        self._last: dict[str, float] = {}

    def warn(self, reason: str, msg: str, now: float, count: int = 1) -> None:
        before = self._seen[reason]
        self._seen[reason] += count
        n = self._seen[reason]
        if before < self.first or now - self._last.get(reason, 0.0) >= self.every:
            self._last[reason] = now
            log.warning("rejected (%s, %d so far): %s", reason, n, msg)


@dataclass
class Learner:
    """θ_u, the optimizer, the θ window, the batcher and every counter of one run."""

    opts: LearnerOptions
    spec: PolicySpec
    noise: NoiseTable
    run_config: RunConfig
    theta: np.ndarray
    max_episode_steps: int | None
    incarnation: int = field(default_factory=lambda: secrets.randbits(63))
    update: int = 0
    timesteps: int = 0
    wall_s_before: float = 0.0
    rejected: Counter[str] = field(default_factory=Counter)
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))

    def __post_init__(self) -> None:
        o = self.opts
        extra = {"beta1": o.adam_beta1} if o.resolved_optimizer == "adam" else {}
        self.optimizer = make_optimizer(o.resolved_optimizer, self.spec.num_params, o.lr, **extra)
        # The optimizer's θ. Between keyframes `theta` (what workers evaluate, what results are
        # paired with) follows it by sign deltas, the remainder carried to the next delta.
        self.theta_target = self.theta
        self._delta: tuple[int, np.ndarray, np.ndarray] | None = (
            None  # (base update, scales, signs)
        )
        # With --theta-delta replay: (base update, the ReplayDelta fields but the obs statistics,
        # eval quota and digest, which are θ_{u+1}'s keyframe's, known when it is published).
        self._replay: tuple[int, dict] | None = None
        self.reward_shift = o.resolved_reward_shift
        self.window = ThetaWindow(o.max_staleness)
        self.window.push(self.update, self.theta)
        if o.study:
            self.batcher: Batcher = StudyBatcher(
                o.initial_batch_size,
                o.study_delay,
                o.study_delayed_fraction,
                o.max_staleness,
                rng=study_rng(o.seed),
            )
            if o.eval_every != 1 or o.eval_episodes == 0:
                log.warning(
                    "study run with --eval-every %d --eval-episodes %d: study_score averages "
                    "the evaluations of the last %d evaluated updates; the paper's Fig. 2 "
                    "evaluates every update (--eval-every 1 --eval-episodes 10)",
                    o.eval_every,
                    o.eval_episodes,
                    STUDY_SCORE_UPDATES,
                )
        else:
            self.batcher = Batcher(
                o.initial_batch_size,
                o.max_staleness,
                o.method,
                order=o.resolved_batch_order,
                behind_batches=o.behind_batches,
            )
        self.evals = EvalTracker()
        # (sum, count, sum of squares) of the shifted rewards of the last batches, for the running
        # reference and its scale (checkpointed with the run's extra state)
        self._running: deque[tuple[float, int, float]] = deque(maxlen=RUNNING_BATCHES - 1)
        # The staleness of the oldest result in each of the last updates: how far back in the θ
        # window the next replays are likely to reach (a replay state carries that much).
        self._stalest: deque[int] = deque(maxlen=STATE_WINDOW_UPDATES)
        # (Σ staleness, results) of the last updates, for --lookahead auto; not checkpointed
        self._staleness_used: deque[tuple[float, int]] = deque(maxlen=LOOKAHEAD_UPDATES)
        self.obs_stat = RunningStat(self.spec.obs_dim)
        self.obs_snapshot = (
            np.zeros(self.spec.obs_dim, np.float32),
            np.ones(self.spec.obs_dim, np.float32),
        )
        self.update_timesteps: dict[int, int] = {self.update: self.timesteps}
        self.eval_history: list[tuple[int, int, float]] = []  # (update, timesteps at u, mean)
        self.last_estimate = None
        self._prev_grad: tuple[int, np.ndarray] | None = None  # (update, estimate) of the last
        self.worker_status: dict[str, tuple[float, WorkerStatus]] = {}  # key: (when, last)
        self._results_by_worker: Counter[str] = Counter()
        self._staleness_by_worker: Counter[str] = Counter()  # Σ (update at arrival − r.update)
        # a host relay's per-slot [accepted, staleness] not yet in the counters above
        self._relay_tally: dict[str, np.ndarray] = {}
        self._rlog = _RateLimitedLog()
        self._num_params = self.spec.num_params
        self._result_keys: dict[str, tuple[int, str | None]] = {}
        self._relay_names: dict[str, dict[int, str]] = {}  # relay -> slot -> worker id
        self._fleet: tuple[float, int, dict[str, float | None]] | None = None
        # --batch-order start: per worker, the updates of its last K results (K: its envs) and
        # the oldest of them with when it was seen; a heap of those to find the fleet's oldest
        self._finished: dict[str, deque[int]] = {}
        self._bound: dict[str, tuple[int, float]] = {}
        self._bound_heap: list[tuple[int, str]] = []
        self._envs_of: dict[str, int] = {}
        self.theta_skipped = 0
        """Updates whose θ was not published: the next update followed in the same pass."""

    # ------------------------------------------------------------------ construction
    @classmethod
    def create(cls, opts: LearnerOptions, obs_dim: int, act_dim: int, max_episode_steps):
        spec = PolicySpec(opts.resolved_policy, obs_dim, act_dim, tuple(opts.hidden))
        rng = np.random.default_rng(opts.seed)
        theta = spec.init(rng, opts.init).astype(np.float32)
        noise = NoiseTable.shared(opts.noise_seed, opts.noise_size)
        incarnation = secrets.randbits(63)
        cfg = make_run_config(opts, incarnation, noise.digest())
        return cls(
            opts=opts,
            spec=spec,
            noise=noise,
            run_config=cfg,
            theta=theta,
            max_episode_steps=max_episode_steps,
            incarnation=incarnation,
            rng=rng,
        )

    # ------------------------------------------------------------------ messages in
    @property
    def budget_left(self) -> int:
        return self.opts.total_timesteps - self.batcher.budget_timesteps

    def _results_sender(self, key: str, now: float) -> tuple[bool, str | None]:
        """(whether results on `key` are for this learner, the worker id the key names);
        a bad key or another incarnation is rejected and counted here."""
        parsed = self._result_keys.get(key)
        if parsed is None:
            try:
                parsed = parse_results_key_worker(key)
            except ProtocolError as exc:
                self._reject("bad_key", str(exc), now)
                return False, None
            if len(self._result_keys) < MAX_RESULT_KEYS:
                self._result_keys[key] = parsed
        incarnation, worker = parsed
        if incarnation != self.incarnation:
            self._reject(
                "other_incarnation",
                f"results for incarnation {incarnation}, this learner is {self.incarnation}",
                now,
            )
            return False, None
        return True, worker

    def ingest_results(
        self, key: str, payload: bytes, now: float = 0.0, senders: bytes | None = None
    ) -> None:
        """Take in one results message; `senders` is a host relay's attachment naming whose
        records the batch holds (:mod:`dfd.protocol.relay`), None for a worker's own message."""
        ours, worker = self._results_sender(key, now)
        if not ours:
            return
        if senders is None:
            self._ingest_payload(worker, payload, now)
            return
        try:
            results = decode_result_columns(payload)
        except ProtocolError as exc:
            self._reject("malformed", str(exc), now)
            return
        sender = self._relay_sender(worker, senders, len(results), now)
        if sender is not _REJECTED:
            self._ingest_relayed(sender, results, now)

    def _ingest_relayed(self, sender: _Sender, results: ResultColumns, now: float) -> None:
        """A relayed batch's records, each sender's share as its own message."""
        if type(sender) is not _Relayed:
            self.ingest_records(sender, results, now)
            return
        start = 0
        for worker, n in zip(self._relay_workers(sender), sender.counts, strict=True):
            self.ingest_records(worker, results.select(slice(start, start + n)), now)
            start += n

    def _relay_sender(
        self, relay: str | None, senders: bytes, records: int, now: float
    ) -> _Sender | object:
        """The sender of a relayed batch of `records` records from the relay its key names
        (None: the key names no relay, so its records count to no worker); _REJECTED (the
        message rejected and counted) when its senders attachment does not fit the batch. The
        results the relay dropped are counted here (``relay_overflow``)."""
        try:
            parsed = decode_senders(senders, records)
            if relay is not None and relay not in self._relay_names:
                relay_worker_id(relay, MAX_SLOT)  # its workers' ids are valid ones
                if len(self._relay_names) >= MAX_RESULT_KEYS:
                    relay = None  # as for result keys: no more relays remembered
                else:
                    self._relay_names[relay] = {}
        except ProtocolError as exc:
            self._reject("malformed", f"relayed batch from {relay}: {exc}", now)
            return _REJECTED
        if parsed.dropped:
            self._reject(
                "relay_overflow",
                f"host relay {relay} dropped {parsed.dropped} results (its buffer was full)",
                now,
                parsed.dropped,
            )
        return None if relay is None else _Relayed(relay, parsed.slots, parsed.counts)

    def _relay_worker(self, relay: str, slot: int) -> str:
        """The worker id of `relay`'s slot (protocol's relay_worker_id, made once a slot)."""
        names = self._relay_names.setdefault(relay, {})
        worker = names.get(slot)
        if worker is None:
            worker = names[slot] = relay_worker_id(relay, slot)
        return worker

    def _relay_workers(self, sender: _Relayed) -> list[str]:
        """The worker ids of a relayed message's senders, in order."""
        return [self._relay_worker(sender.relay, slot) for slot in sender.slots]

    def _tally_relayed(self, sender: _Relayed, accepted_n: np.ndarray, stale_n: np.ndarray) -> None:
        """Add a relayed message's per-sender accepted results and staleness to its relay's
        tally, on arrays (folded into the per-worker counters when they are read)."""
        slots = np.array(sender.slots)
        tally = self._relay_tally.get(sender.relay)
        top = int(slots.max()) + 1
        if tally is None or tally.shape[1] < top:
            grown = np.zeros((2, max(top, 16)), np.int64)
            if tally is not None:
                grown[:, : tally.shape[1]] = tally
            tally = self._relay_tally[sender.relay] = grown
        size = tally.shape[1]
        tally[0] += np.bincount(slots, weights=accepted_n, minlength=size).astype(np.int64)
        tally[1] += np.bincount(
            slots, weights=np.where(accepted_n > 0, stale_n, 0), minlength=size
        ).astype(np.int64)

    def _fold_relay_tally(self) -> None:
        for relay, tally in self._relay_tally.items():
            for slot in np.flatnonzero(tally[0]).tolist():
                worker = self._relay_worker(relay, slot)
                self._count_worker(worker, int(tally[0, slot]), int(tally[1, slot]))
            tally[:] = 0

    @property
    def results_by_worker(self) -> Counter[str]:
        """Results taken in, by the worker that sent them."""
        if self._relay_tally:
            self._fold_relay_tally()
        return self._results_by_worker

    @results_by_worker.setter
    def results_by_worker(self, value: Counter[str]) -> None:
        self._relay_tally.clear()
        self._results_by_worker = value

    @property
    def staleness_by_worker(self) -> Counter[str]:
        """Σ (update at arrival − r.update) of those results, by worker."""
        if self._relay_tally:
            self._fold_relay_tally()
        return self._staleness_by_worker

    @staleness_by_worker.setter
    def staleness_by_worker(self, value: Counter[str]) -> None:
        self._relay_tally.clear()
        self._staleness_by_worker = value

    def _ingest_payload(self, worker: str | None, payload: bytes, now: float) -> None:
        try:
            results = decode_result_columns(payload)
        except ProtocolError as exc:
            self._reject("malformed", str(exc), now)
            return
        self.ingest_records(worker, results, now)

    def ingest_result_messages(
        self,
        messages: Sequence[tuple[str, bytes] | tuple[str, bytes, bytes | None]],
        now: float = 0.0,
    ) -> None:
        """`ingest_results` for each (key, payload[, senders]) in order, with the records of
        consecutive well-typed batches laid end to end and taken in as one block of columns (a
        host relay's batch as its senders' messages, one after the other).

        Workers send a message per episode or per lockstep step, often of one to four records,
        and what a message costs one at a time is a dozen array reductions whatever its size; a
        block costs them once. Same verdicts, counters, pending results, evaluations and
        per-worker figures as one message at a time (tests/learner/test_ingest.py). A block
        with an invalid value anywhere is taken in message by message, so that message alone
        is rejected, as before.
        """
        block: list[tuple[_Sender, bytes, tuple]] = []
        for message in messages:
            key, payload = message[0], message[1]
            senders = message[2] if len(message) > 2 else None
            ours, worker = self._results_sender(key, now)
            if not ours:
                continue
            fields = result_fields(payload)
            if fields is None:  # a bare record, other types, bytes that do not unpack
                self._ingest_block(block, now)
                block = []
                if senders is None:
                    self._ingest_payload(worker, payload, now)
                else:
                    self.ingest_results(key, payload, now, senders)
            elif senders is None:
                block.append((worker, payload, fields))
            else:  # a host relay's batch: one entry, its records counted to each sender
                sender = self._relay_sender(worker, senders, len(fields[0]), now)
                if sender is not _REJECTED:
                    block.append((sender, payload, fields))
        self._ingest_block(block, now)

    def _ingest_block(self, block: list[tuple[_Sender, bytes, tuple]], now: float) -> None:
        """Take in a block of (sender, payload, fields): the sender a worker id (or None) for a
        worker's own message, a _Relayed for a host relay's."""
        if not block:
            return
        if len(block) == 1 and type(block[0][0]) is not _Relayed:
            sender, payload, fields = block[0]
            results = columns_from_fields(*fields)
            if results is None:
                self._ingest_one_by_one(block, now)
            else:
                self.ingest_records(sender, results, now)
            return
        if len(block) == 1:  # a relay's message alone: its shares counted as a block's are
            results = columns_from_fields(*block[0][2])
        else:
            results = columns_from_fields(
                *(list(chain.from_iterable(f[j] for _, _, f in block)) for j in range(4))
            )
        if results is None:  # an invalid value somewhere: find it message by message
            self._ingest_one_by_one(block, now)
            return
        taken = self._take_in(results, now)
        # who sent what, in record order: a worker's message is one share, a relay's one a sender
        sizes: list[int] = []
        plain: list[tuple[int, str]] = []  # (share, worker) of the workers' own messages
        relayed: list[tuple[int, _Relayed]] = []  # (first share, sender) of the relays'
        for sender, _, fields in block:
            if type(sender) is _Relayed:
                relayed.append((len(sizes), sender))
                sizes += sender.counts
            else:
                if sender is not None:
                    plain.append((len(sizes), sender))
                sizes.append(len(fields[0]))
        if self.batcher.order == "start":
            ends = np.cumsum(sizes).tolist()
            starts = [0, *ends[:-1]]
            for j, worker in plain:
                self._track_finished(worker, results.update_n[starts[j] : ends[j]], now)
            for j, sender in relayed:
                for k, worker in enumerate(self._relay_workers(sender), j):
                    self._track_finished(worker, results.update_n[starts[k] : ends[k]], now)
        if taken is None or taken.any():
            shares = len(sizes)
            share_n = np.repeat(np.arange(shares), sizes)
            age_n = self.update - results.update_n
            window = (age_n >= 0) & (age_n <= self.opts.max_staleness)
            stale_n = np.bincount(share_n, weights=np.where(window, age_n, 0), minlength=shares)
            accepted_n = (
                np.array(sizes) if taken is None else np.bincount(share_n[taken], minlength=shares)
            )
            if plain:
                accepted, stale = accepted_n.tolist(), stale_n.tolist()
                for j, worker in plain:
                    if accepted[j]:
                        self._count_worker(worker, accepted[j], int(stale[j]))
            for j, sender in relayed:
                k = j + len(sender.counts)
                self._tally_relayed(sender, accepted_n[j:k], stale_n[j:k])

    def _ingest_one_by_one(self, block: list[tuple[_Sender, bytes, tuple]], now: float) -> None:
        for sender, payload, _ in block:
            if type(sender) is not _Relayed:
                self._ingest_payload(sender, payload, now)
                continue
            try:
                results = decode_result_columns(payload)
            except ProtocolError as exc:
                self._reject("malformed", str(exc), now)
            else:
                self._ingest_relayed(sender, results, now)

    def ingest_records(
        self, worker: str | None, results: ResultColumns | list[Result], now: float = 0.0
    ) -> int:
        """Take in one message's decoded records from `worker`; returns how many were taken in,
        which also count in the worker's figures, with their staleness on arrival (summed over
        the records within the θ window: all of them but for rejected input)."""
        if not isinstance(results, ResultColumns):
            results = ResultColumns.from_results(results)
        accepted = self.ingest_columns(results, now)
        if self.batcher.order == "start" and worker is not None:
            self._track_finished(worker, results.update_n, now)
        if worker is not None and accepted:
            age_n = self.update - results.update_n
            staleness = int(age_n[(age_n >= 0) & (age_n <= self.opts.max_staleness)].sum())
            self._count_worker(worker, accepted, staleness)
        return accepted

    def _track_finished(self, worker: str, update_n: np.ndarray, now: float) -> None:
        """--batch-order start: close every θ whose episodes are all back.

        A worker finishes its episodes in the order it reports them, and starts each on the
        newest θ it holds, so once a one-env worker reports an episode of θ_j, none of its
        episodes of an older θ is still running; with K envs, the oldest update among its last
        K results stands in for that (exact for K = 1). Every θ older than the oldest such
        update over the workers seen in the last STATUS_FRESH_S is closed: its pending results
        are released to the batcher, to be used together. A worker that stops reporting is
        waited for that long, then no longer.
        """
        update_n = update_n[update_n <= self.update]
        if update_n.size:
            worker = worker.rsplit("/", 1)[-1]
            k = max(1, self._envs_of.get(worker, 1))
            last = self._finished.get(worker)
            if last is None or last.maxlen != k:
                last = self._finished[worker] = deque(last or (), maxlen=k)
            last.extend(update_n[-k:].tolist())
            # until it has reported K results, a worker's other envs may run any older θ
            bound = min(last) if len(last) == k else 0
            previous = self._bound.get(worker)
            self._bound[worker] = (bound, now)
            if previous is None or previous[0] != bound:
                heapq.heappush(self._bound_heap, (bound, worker))
        heap = self._bound_heap
        while heap:
            bound, w = heap[0]
            current = self._bound.get(w)
            if current is None or current[0] != bound:
                heapq.heappop(heap)  # superseded by a newer bound of that worker
            elif now - current[1] > STATUS_FRESH_S:
                heapq.heappop(heap)  # gone quiet: its episodes in flight are not waited for
                del self._bound[w]
                self._finished.pop(w, None)
            else:
                break
        if heap:
            self.batcher.close_through(heap[0][0] - 1)

    def _count_worker(self, worker: str, accepted: int, staleness: int) -> None:
        if worker in self._results_by_worker or len(self._results_by_worker) < 10_000:
            self._results_by_worker[worker] += accepted
            self._staleness_by_worker[worker] += staleness

    def ingest_columns(self, results: ResultColumns, now: float = 0.0) -> int:
        """`ingest_result` for each record in order, on whole arrays; returns how many were taken
        in. Same verdicts, counters and pending results as one record at a time."""
        taken = self._take_in(results, now)
        return len(results) if taken is None else int(taken.sum())

    def _take_in(self, results: ResultColumns, now: float) -> np.ndarray | None:
        """`ingest_columns`' work: None when every record was taken in, else the mask of those
        that were (every verdict but a rejection, a future update or too stale)."""
        if not len(results):
            return np.zeros(0, bool)
        keep = None  # all kept; the masks are built only for a message with a bad record
        length_n, seed_n = results.length_n, results.seed_n
        if self.max_episode_steps is not None and int(length_n.max()) > self.max_episode_steps:
            bad = length_n > self.max_episode_steps
            first = int(length_n[bad][0])
            self._reject("bad_length", f"length {first} > the env's limit", now, int(bad.sum()))
            keep = ~bad
        last = self.noise.size - self._num_params  # offsets in [0, last]; seed −o − 1 for −ε
        if not (-last - 1 <= int(seed_n.min()) and int(seed_n.max()) <= last):
            offset_n = np.where(seed_n >= 0, seed_n, np.invert(seed_n))  # ~s = −s − 1
            bad = ~results.eval_n & ((offset_n < 0) | (offset_n > last))
            if keep is not None:
                bad &= keep
            if bad.any():
                first = int(seed_n[bad][0])
                self._reject(
                    "bad_seed", f"seed {first} is outside the noise table", now, int(bad.sum())
                )
                keep = ~bad if keep is None else keep & ~bad
        if keep is not None:
            results = results.select(keep)
        if not len(results):
            return keep
        code = self.batcher.add_columns(results, self.update)
        if not code.any():  # all accepted
            return keep
        counts = np.bincount(code, minlength=len(VERDICTS))
        future, stale = int(counts[_FUTURE]), int(counts[_STALE])
        if future:
            first = int(results.update_n[code == _FUTURE][0])
            self._reject("future_update", f"update {first} > current {self.update}", now, future)
        if stale:
            self.rejected["too_stale"] += stale
        if counts[_EVALUATION]:
            for i in np.flatnonzero(code == _EVALUATION).tolist():
                self.evals.add(results[i])
        if not (future or stale):
            return keep
        taken = (code != _FUTURE) & (code != _STALE)
        if keep is None:
            return taken
        keep = keep.copy()
        keep[keep] = taken
        return keep

    def ingest_result(self, r: Result, now: float = 0.0) -> int:
        """Validate one record and hand it to the batcher; 1 if it was taken in, else 0."""
        d = self.spec.num_params
        if self.max_episode_steps is not None and r.length > self.max_episode_steps:
            self._reject("bad_length", f"length {r.length} > the env's limit", now)
            return 0
        if r.seed is not None:
            offset, _sign = split_seed(r.seed)
            if not self.noise.valid_offset(offset, d):
                self._reject("bad_seed", f"seed {r.seed} is outside the noise table", now)
                return 0
        verdict = self.batcher.add(r, self.update)
        if verdict is Verdict.FUTURE_REJECTED:
            self._reject("future_update", f"update {r.update} > current {self.update}", now)
            return 0
        if verdict is Verdict.STALE_DROPPED:
            self.rejected["too_stale"] += 1
            return 0
        if verdict is Verdict.EVALUATION:
            self.evals.add(r)
        return 1

    def ingest_obs(self, payload: bytes, now: float = 0.0) -> None:
        try:
            delta = decode_obs_delta(payload, self.spec.obs_dim)
        except ProtocolError as exc:
            self._reject("malformed_obs", str(exc), now)
            return
        self.obs_stat.merge(delta)

    def ingest_status(self, key: str, payload: bytes, now: float = 0.0) -> None:
        try:
            status = decode_status(payload)
        except ProtocolError as exc:
            self._reject("malformed_status", str(exc), now)
            return
        if key not in self.worker_status and len(self.worker_status) >= MAX_TRACKED_WORKERS:
            for k in [k for k, (t, _) in self.worker_status.items() if now - t > STATUS_FRESH_S]:
                del self.worker_status[k]
                self._envs_of.pop(k.rsplit("/", 1)[-1], None)
                self._fleet = None
            if len(self.worker_status) >= MAX_TRACKED_WORKERS:
                self._reject("status_overflow", f"more than {MAX_TRACKED_WORKERS} workers", now)
                return
        previous = self.worker_status.get(key)
        if self._fleet is not None:  # a worker that joins or changes its envs moves N at once
            at, envs, figures = self._fleet
            counted = previous is not None and at - previous[0] <= STATUS_FRESH_S
            change = status.envs - (previous[1].envs if counted else 0)
            if change:
                self._fleet = (at, envs + change, figures)
        self.worker_status[key] = (now, status)
        self._envs_of[key.rsplit("/", 1)[-1]] = status.envs
        if self.opts.batch_follows_fleet:
            self.batcher.resize(
                auto_batch_size(
                    self.envs_in_flight(now),
                    self.opts.batch_per_env,
                    self.opts.batch_min,
                    even=self.opts.method == "es",
                )
            )
            if self.opts.lr_scale == "sqrt":
                self.optimizer.lr = self.opts.lr * math.sqrt(
                    self.batcher.batch_size / self.opts.batch_min
                )

    def _fleet_figures(self, now: float) -> tuple[int, dict[str, float | None]]:
        """(envs in flight, busy/RSS figures) over the workers that reported in the last
        STATUS_FRESH_S: a pass over every worker, so made at most every FLEET_REFRESH_S of `now`;
        in between, a report that adds envs (a worker joins, or changes its envs) is added to
        the sum as it comes. A status message and a metrics row then cost O(1), not
        O(workers), with thousands of workers reporting."""
        fleet = self._fleet
        if fleet is None or not 0 <= now - fleet[0] < FLEET_REFRESH_S:
            fresh = [s for t, s in self.worker_status.values() if now - t <= STATUS_FRESH_S]
            figures: dict[str, float | None] = {
                "worker_busy_fraction": None,
                "worker_peak_rss_mib": None,
            }
            if fresh:
                figures = {
                    "worker_busy_fraction": float(np.mean([s.busy for s in fresh])),
                    "worker_peak_rss_mib": round(max(s.rss for s in fresh) / 2**20, 1),
                }
            fleet = self._fleet = (now, sum(s.envs for s in fresh), figures)
        return fleet[1], fleet[2]

    def envs_in_flight(self, now: float) -> int:
        """Envs the workers that reported in the last STATUS_FRESH_S step in lockstep, in all."""
        return self._fleet_figures(now)[0]

    def worker_figures(self, now: float) -> dict[str, float | None]:
        """Mean busy fraction and largest peak RSS (MiB) of the workers that reported lately."""
        return dict(self._fleet_figures(now)[1])

    def worker_table(self) -> dict[str, dict]:
        """Each worker's last status, by worker id (for summary.json)."""
        return {
            key.rsplit("/", 1)[-1]: {
                "busy": round(s.busy, 4),
                "env_steps": s.env_steps,
                "episodes": s.episodes,
                "envs": s.envs,
                "peak_rss_mib": round(s.rss / 2**20, 1),
            }
            for key, (_, s) in self.worker_status.items()
        }

    def mean_staleness_by_worker(self) -> dict[str, float]:
        """Per worker, the mean over its accepted results of the learner's update when the result
        arrived minus the update of the θ it was evaluated on (how far behind its θ was)."""
        return {
            w: round(self.staleness_by_worker[w] / n, 3) for w, n in self.results_by_worker.items()
        }

    def _reject(self, reason: str, msg: str, now: float, count: int = 1) -> None:
        self.rejected[reason] += count
        self._rlog.warn(reason, msg, now, count)

    # ------------------------------------------------------------------ the update
    def ready(self) -> bool:
        return self.batcher.ready(self.update)

    def step(self) -> dict:
        """One update from the next batch; returns the metrics fields it produced."""
        batch = self.batcher.take(self.update)
        ahead = self.opts.resolved_lookahead != 0
        # With --lookahead the published θ runs ahead of the optimizer's, which stays the point
        # every λ_i is measured from; without, the published θ is it (up to sign deltas' lag).
        reference = self.theta_target if ahead else self.theta
        warm = self._warmup()
        est = estimate(
            self.opts.method,
            batch,
            theta_u=reference,
            update=self.update,
            window=self.window,
            noise=self.noise,
            sigma=self.opts.sigma,
            reference=self.opts.resolved_reference,
            reward_shift=self.reward_shift,
            top_b=self.opts.ars_top_b if self.opts.method == "ars" else None,
            direction=self.opts.delayed_direction,
            cohort_scale=self.opts.cohort_scale,
            running_scale=self.opts.running_scale,
            history=(
                math.fsum(t for t, _, _ in self._running),
                sum(c for _, c, _ in self._running),
                math.fsum(q for _, _, q in self._running),
            ),
            current_nu=ahead,
        )
        self._running.append(
            (
                est.reward_mean * est.used,
                est.used,
                est.used * (est.reward_std * est.reward_std + est.reward_mean * est.reward_mean),
            )
        )
        self._stalest.append(est.max_staleness)
        # Before θ_{u+1} enters the window, which evicts the θ of results max_staleness old.
        diagnostics = batch_diagnostics(
            batch, est, self.window, self.update, self.opts.sigma, theta_u=reference
        )
        diagnostics["grad_cos_prev"] = None
        if self._prev_grad is not None and self._prev_grad[0] == self.update - 1:
            prev = self._prev_grad[1]
            denom = float(np.linalg.norm(prev)) * est.grad_norm
            if denom > 0:
                diagnostics["grad_cos_prev"] = float(prev @ est.grad / denom)
        self._prev_grad = (self.update, est.grad)
        if self.opts.split_diagnostics:
            diagnostics.update(
                split_diagnostics(
                    batch, est, self.window, self.update, self.noise, self.opts.sigma, reference
                )
            )
        factor = 0.0
        if self.replaying:  # exact: workers recompute this θ, so it is the optimizer's
            target = published = self.theta = self._replay_step(est)
        else:
            step = self.optimizer.step(est.grad)
            if warm != 1.0:
                step = step * warm
            target = (self.theta_target.astype(np.float64) + step).astype(np.float32)
            published = target
            if ahead:
                factor = self._lookahead_factor(est)
                published = target + factor * (target.astype(np.float64) - self.theta_target)
                published = published.astype(np.float32)
            if self.opts.keyframe_every > 1:
                scales, signs = quantize_delta(published, self.theta, DEFAULT_CHUNK)
                self._delta = (self.update, scales, signs)
                self.theta = apply_delta(self.theta, scales, signs, DEFAULT_CHUNK)
            else:
                self.theta = published
        self.theta_target = target
        self.update += 1
        self.window.push(self.update, self.theta)
        if self.obs_stat.count >= OBS_STATS_MIN_COUNT:
            self.obs_snapshot = (
                self.obs_stat.mean.astype(np.float32),
                self.obs_stat.std.astype(np.float32),
            )
        self.update_timesteps[self.update] = self.batcher.budget_timesteps
        # Keys go in in update order (also after a restore), so the oldest is the first.
        cutoff = self.update - 10_000
        while (oldest := next(iter(self.update_timesteps))) < cutoff:
            del self.update_timesteps[oldest]
        self.last_estimate = est
        fields = {
            "batch_size": len(batch),
            "lr": self.optimizer.lr * warm,
            **diagnostics,
            "theta_lag_rms": 0.0
            if published is self.theta
            else float(np.sqrt(np.mean(np.square(published - self.theta, dtype=np.float64)))),
        }
        if ahead:
            fields["lookahead"] = factor
        if self.opts.study:
            fields["delayed_count"] = est.delayed  # the study's n_d, 0 during the warm-up
        return fields

    def _warmup(self) -> float:
        """--lr-warmup's share of this update's step."""
        w = self.opts.lr_warmup
        return min(1.0, (self.update + 1) / w) if w > 0 else 1.0

    def _lookahead_factor(self, est: Estimate) -> float:
        """F of --lookahead for the θ about to be published: the number given, or for auto the
        mean staleness of the results of the last LOOKAHEAD_UPDATES updates (this one's too):
        the updates a result of the new θ will, on average, wait before it is used."""
        factor = self.opts.resolved_lookahead
        if factor != "staleness":
            return float(factor)
        self._staleness_used.append((est.mean_staleness * est.used, est.used))
        count = sum(c for _, c in self._staleness_used)
        return math.fsum(t for t, _ in self._staleness_used) / count if count else 0.0

    @property
    def replaying(self) -> bool:
        """Whether θ travels as exact replays between keyframes (--theta-delta replay)."""
        return self.opts.replaying

    def _replay_step(self, est: Estimate) -> np.ndarray:
        """θ_{u+1} as workers will recompute it: the estimate's linear form through
        dfd.protocol.replay's arithmetic (fixed order, no BLAS), the optimizer's state advanced
        to match. The estimate's own `grad` (BLAS passes) differs from it in the last bits."""
        offsets, coefs, groups, group_coefs, divisor = est.linear_form(self.opts.sigma)
        opt = self.optimizer
        t = opt.t + 1
        if isinstance(opt, Adam):
            scalars = {
                "optimizer": "adam",
                "lr": opt.lr * self._warmup(),
                "beta1": opt.beta1,
                "beta2": opt.beta2,
                "eps": opt.eps,
                "bc1": 1.0 - opt.beta1**t,
                "bc2": 1.0 - opt.beta2**t,
            }
            moments = (opt.m, opt.v)
        else:
            if getattr(opt, "momentum", 0.0) != 0.0:
                raise ValueError("--theta-delta replay cannot replay SGD with momentum")
            scalars, moments = {"optimizer": "sgd", "lr": opt.lr * self._warmup()}, None
        mean, std = self.obs_snapshot
        fields = {
            "incarnation": self.incarnation,
            "base_update": self.update,
            "num_params": self.spec.num_params,
            "obs_clip": self.opts.obs_clip,
            "divisor": divisor,
            "offsets": offsets,
            "coefs": coefs,
            "group_updates": groups,
            "group_coefs": group_coefs,
            **scalars,
        }
        out, new_moments = apply_replay(
            self._theta_msg(0),
            ReplayDelta(obs_mean=mean, obs_std=std, **fields),
            self.window,
            moments,
            self.noise,
            verify=False,
        )
        if new_moments is not None:
            opt.m, opt.v = new_moments
        opt.t = t
        self._replay = (self.update, fields)
        return out.theta

    def replay_state(self, keyframe: ThetaMessage) -> Callable[[], bytes]:
        """What the latest-θ query answers under replay, encoded only when asked: θ_u with the
        optimizer's moments and the older θs later replays are likely to reference: as far back
        as the stalest result of the last STATE_WINDOW_UPDATES updates, plus STATE_WINDOW_MARGIN
        (a replay that reaches further makes the follower fetch a state again, which then
        reaches that far). It holds references to this update's arrays, which later updates
        replace but never modify."""
        opt = self.optimizer
        moments = (opt.m, opt.v) if isinstance(opt, Adam) else (None, None)
        depth = min(self.opts.max_staleness, max(self._stalest, default=0) + STATE_WINDOW_MARGIN)
        window = [(u, th) for u, th in self.window if self.update - depth <= u < self.update]
        name = "adam" if isinstance(opt, Adam) else "sgd"
        t = opt.t

        def encode() -> bytes:
            return encode_state(
                ReplayState(
                    message=keyframe,
                    optimizer=name,
                    m=moments[0],
                    v=moments[1],
                    t=t,
                    window=window,
                )
            )

        return encode

    def beat(self) -> bytes:
        """θ_u's beat: "θ_u (this incarnation, this digest) is the newest"."""
        return encode_beat(ThetaBeat(self.incarnation, self.update, self._theta_msg(0).digest))

    def theta_payloads(self, workers: int) -> tuple[list[bytes], ThetaMessage | bytes | Callable]:
        """(what to publish for θ_u, in order; what the latest-θ query answers). Under replay:
        the replay that made θ_u, then, every --keyframe-every updates, θ_u's keyframe too (a
        follower already at θ_u ignores it; one that lost its state can evaluate θ_u at once);
        the query answers with the replay state. Otherwise :meth:`theta_wire`'s one message."""
        if not self.replaying:
            payload, query = self.theta_wire(workers)
            return [payload], query
        keyframe = self.theta_message(workers)
        state = self.replay_state(keyframe)
        replay = self._replay
        if replay is None or replay[0] + 1 != self.update:
            return [encode_theta(keyframe)], state
        wire = ReplayDelta(
            obs_mean=keyframe.obs_mean,
            obs_std=keyframe.obs_std,
            eval_quota=keyframe.eval_quota,
            digest=keyframe.digest,
            **replay[1],
        )
        payloads = [encode_replay(wire)]
        if self.update % self.opts.keyframe_every == 0:
            payloads.append(encode_theta(keyframe))
        return payloads, state

    def publish_due(self, workers: int) -> bool:
        """Whether θ_u must go on the wire now. Not when the learner is behind, i.e. the next
        batch is already complete, θ goes out in full (a skipped delta would break workers'
        chains) and θ_u asks for no evaluation: workers would start episodes on a θ the next
        update replaces within the same pass, so only the pass's last θ is sent."""
        return not (
            self.opts.keyframe_every == 1
            and self.eval_quota(workers) == 0
            and self.budget_left > 0
            and self.ready()
        )

    def eval_every(self, workers: int) -> int:
        """Updates between evaluations: --eval-every, stretched by ⌈W / --eval-episodes⌉ once the
        W worker processes outnumber the episodes wanted. Every process that gets θ_u's quota runs
        at least one episode, so an evaluation costs max(W, episodes) episodes; stretching keeps
        that at about --eval-episodes per --eval-every updates whatever W is (at W = 1000 and
        K = 1 the fixed cadence would spend ~14 % of all episodes evaluating)."""
        o = self.opts
        return o.eval_every * max(1, -(-workers // max(1, o.eval_episodes)))

    def eval_quota(self, workers: int) -> int:
        o = self.opts
        if o.eval_episodes == 0 or self.update % self.eval_every(workers) != 0:
            return 0
        return -(-o.eval_episodes // max(1, workers))

    def theta_message(self, workers: int) -> ThetaMessage:
        """θ_u as broadcast to `workers` worker processes; with an evaluation quota, each of
        them runs that many episodes, all of which the evaluation then waits for."""
        quota = self.eval_quota(workers)
        if quota:
            self.evals.expect(self.update, quota * max(1, workers))
        return self._theta_msg(quota)

    def _theta_msg(self, quota: int) -> ThetaMessage:
        mean, std = self.obs_snapshot
        return ThetaMessage(
            incarnation=self.incarnation,
            update=self.update,
            theta=self.theta,
            obs_mean=mean,
            obs_std=std,
            obs_clip=self.opts.obs_clip,
            eval_quota=quota,
        )

    def theta_wire(self, workers: int) -> tuple[bytes, ThetaMessage | bytes]:
        """(what to publish for θ_u, θ_u's keyframe or its bytes): the delta the last update
        made, unless u
        is a keyframe update (every ``keyframe_every``) or there is no delta to θ_u (the first θ
        of this incarnation); then the keyframe's own bytes."""
        keyframe = self.theta_message(workers)
        delta = self._delta
        if (
            delta is not None
            and delta[0] + 1 == self.update
            and self.update % self.opts.keyframe_every != 0
        ):
            base, scales, signs = delta
            wire = ThetaDelta(
                incarnation=self.incarnation,
                base_update=base,
                num_params=self.spec.num_params,
                chunk=DEFAULT_CHUNK,
                scales=scales,
                signs=signs,
                obs_mean=keyframe.obs_mean,
                obs_std=keyframe.obs_std,
                obs_clip=keyframe.obs_clip,
                digest=keyframe.digest,
                eval_quota=keyframe.eval_quota,
            )
            return encode_delta(wire), keyframe
        data = encode_theta(keyframe)
        return data, data

    def completed_evals(self) -> list[tuple[int, float, int]]:
        """Evaluations that are complete now: (update, mean return, episodes)."""
        done = self.evals.pop_complete(self.opts.eval_episodes, self.update)
        out = []
        for u, returns in done:
            if not returns:
                continue
            mean = float(np.mean(returns))
            ts = self.update_timesteps.get(u, self.batcher.budget_timesteps)
            self.eval_history.append((u, ts, mean))
            out.append((u, mean, len(returns)))
        return out

    def final_eval(self) -> FinalEval:
        """The mean evaluation over the run's final span (learner/final_eval.py)."""
        return final_eval(
            ((ts, m) for (_u, ts, m) in self.eval_history), self.batcher.budget_timesteps
        )

    def final_eval_return(self) -> float | None:
        return self.final_eval().mean

    def study_score(self) -> tuple[float | None, int]:
        """(the paper's Fig. 2 score, evaluations it averages): learner/final_eval.py."""
        return study_score((u, m) for (u, _ts, m) in self.eval_history)

    # ------------------------------------------------------------------ run directory rows
    def eval_rows(self, evals: Sequence[tuple[int, float]], final: bool = False) -> list[dict]:
        """metrics.jsonl lines of their own for evaluations no update row carries: those that
        completed in the same pass as a newer one (an update row carries one), or at the end
        (`final`). Readers place an evaluation by its `eval_update`, not by the row."""
        extra = {"final": True} if final else {}
        return [
            {"update": self.update, "eval_update": u, "eval_return": mean, **extra}
            for u, mean in evals
        ]

    def update_rows(
        self,
        fields: dict,
        wall_s: float,
        evals: Sequence[tuple[int, float]],
        workers: int,
        now: float,
    ) -> list[dict]:
        """The metrics.jsonl lines an update writes: the evaluations completed since the last
        update, all but the newest on rows of their own (`eval_rows`), then the update's own row
        (`metrics_row`) carrying the newest."""
        newest = evals[-1] if evals else None
        return [
            *self.eval_rows(evals[:-1]),
            self.metrics_row(fields, wall_s, newest, workers, now),
        ]

    def metrics_row(
        self,
        fields: dict,
        wall_s: float,
        pending_eval: tuple[int, float] | None,
        workers: int,
        now: float,
    ) -> dict:
        """The metrics.jsonl line of the update just made (`fields` from `step`)."""
        return {
            "update": self.update,
            "timesteps": self.batcher.budget_timesteps,
            "wall_s": round(wall_s, 3),
            "eval_return": pending_eval[1] if pending_eval else None,
            "eval_update": pending_eval[0] if pending_eval else None,
            **fields,
            "discarded": self.batcher.discarded_total,
            "rejected": sum(self.rejected.values()),
            "workers": workers,
            **self.worker_figures(now),
        }

    def learner_status(self, wall_s: float, rate: UpdateRate, workers: int) -> LearnerStatus:
        """What the ``learner_status`` queryable answers: θ_u's update and the timesteps of its
        metrics.jsonl line, the update rate, the last completed evaluation."""
        updates_per_s, window_s = rate.rate()
        last_eval = self.eval_history[-1] if self.eval_history else None
        return LearnerStatus(
            incarnation=self.incarnation,
            env_id=self.opts.env,
            method=self.opts.method,
            update=self.update,
            timesteps=self.update_timesteps.get(self.update, self.batcher.budget_timesteps),
            total_timesteps=self.opts.total_timesteps,
            updates_per_s=updates_per_s,
            rate_window_s=window_s,
            eval_return=None if last_eval is None else float(last_eval[2]),
            eval_update=None if last_eval is None else int(last_eval[0]),
            eval_timesteps=None if last_eval is None else int(last_eval[1]),
            workers=workers,
            wall_s=max(0.0, wall_s),
        )

    def summary(self, wall_s: float, stop_reason: str) -> dict:
        """summary.json's contents at the end of a run."""
        timesteps = self.batcher.budget_timesteps
        final = self.final_eval()
        out = {
            "env": self.opts.env,
            "method": self.opts.method,
            "seed": self.opts.seed,
            "run_id": self.run_config.run_id,
            "timesteps": timesteps,
            "updates": self.update,
            "theta_skipped": self.theta_skipped,
            "batch_order": self.batcher.order,
            "newest_batches": self.batcher.newest_batches,
            "merged_batches": self.batcher.merged_batches,
            "wall_s": round(wall_s, 3),
            "env_steps_per_s": timesteps / wall_s if wall_s > 0 else 0.0,
            "final_eval_return": final.mean,
            "final_eval_count": final.count,
            "final_eval_from_timesteps": final.from_timesteps,
            "final_eval_to_timesteps": final.to_timesteps,
            "final_eval_too_few": final.too_few,
            "reward_shift": self.reward_shift,
            "policy": self.spec.kind,
            "discarded": self.batcher.discarded_total,
            "rejected": sum(self.rejected.values()),
            "rejected_by_reason": dict(self.rejected),
            "results_by_worker": dict(self.results_by_worker),
            "mean_staleness_by_worker": self.mean_staleness_by_worker(),
            "worker_status": self.worker_table(),
            "stop_reason": stop_reason,
            "completed": self.budget_left <= 0,
        }
        if self.opts.study:
            score, count = self.study_score()
            out.update(
                study_delay=self.opts.study_delay,
                study_delayed_fraction=self.opts.study_delayed_fraction,
                study_score=score,
                study_score_count=count,
            )
        return out

    # ------------------------------------------------------------------ persistence
    def to_state(self, wall_s: float) -> LearnerState:
        if self.opts.study:
            # The batcher moves to θ_u first: results of θ_{u−1} still pending leave (counted),
            # so every saved result of an older θ is one the study holds back.
            self.batcher.ready(self.update)
        updates = sorted(self.window.updates())
        extra = {
            "eval_history": self.eval_history[-2000:],
            "update_timesteps": {str(k): v for k, v in self.update_timesteps.items()},
            "obs_snapshot": [self.obs_snapshot[0].tolist(), self.obs_snapshot[1].tolist()],
            "results_by_worker": dict(self.results_by_worker),
            "staleness_by_worker": dict(self.staleness_by_worker),
            # the last updates' figures that the next ones depend on: the running reference's
            # history, auto lookahead's staleness and the θ window's depth
            "running_history": [list(x) for x in self._running],
            "lookahead_staleness": [list(x) for x in self._staleness_used],
            "stalest": list(self._stalest),
        }
        if isinstance(self.batcher, StudyBatcher):
            extra["study_rng_state"] = self.batcher.rng.bit_generator.state
        return LearnerState(
            run_id=self.run_config.run_id,
            incarnation=self.incarnation,
            update=self.update,
            timesteps=self.batcher.budget_timesteps,
            theta=self.theta,
            optimizer_name=self.opts.resolved_optimizer,
            optimizer_state=self.optimizer.state_dict(),
            window_updates=np.array(updates, dtype=np.int64),
            window_thetas=np.stack([self.window.get(u) for u in updates]).astype(np.float32),
            obs_count=float(self.obs_stat.count),
            obs_mean=np.asarray(self.obs_stat.mean, np.float64),
            obs_m2=np.asarray(self.obs_stat.m2, np.float64),
            rng_state=json.dumps(self.rng.bit_generator.state),
            counters=self._counters(),
            pending=self.batcher.pending_columns(),
            config=json.dumps(extra),
            wall_s=wall_s,
            theta_target=None if self.theta_target is self.theta else self.theta_target,
            last_grad=(
                self._prev_grad[1]
                if self._prev_grad is not None and self._prev_grad[0] == self.update - 1
                else None
            ),
        )

    def _counters(self) -> dict[str, int]:
        c = {f"batcher_{k}": int(v) for k, v in self.batcher.counters().items()}
        c.update({f"rejected_{k}": int(v) for k, v in self.rejected.items()})
        return c

    @classmethod
    def restore(cls, opts: LearnerOptions, state: LearnerState, obs_dim, act_dim, max_steps):
        spec = PolicySpec(opts.resolved_policy, obs_dim, act_dim, tuple(opts.hidden))
        if state.theta.shape != (spec.num_params,):
            raise StateError(
                f"checkpoint θ has {state.theta.shape[0]} parameters, the policy {spec.num_params}"
            )
        noise = NoiseTable.shared(opts.noise_seed, opts.noise_size)
        incarnation = secrets.randbits(63)
        while incarnation == state.incarnation:
            incarnation = secrets.randbits(63)
        cfg = make_run_config(opts, incarnation, noise.digest())
        rng = np.random.default_rng()
        rng.bit_generator.state = json.loads(state.rng_state)
        self = cls(
            opts=opts,
            spec=spec,
            noise=noise,
            run_config=cfg,
            theta=state.theta.copy(),
            max_episode_steps=max_steps,
            incarnation=incarnation,
            update=state.update,
            wall_s_before=state.wall_s,
            rng=rng,
        )
        # Adam's moments and step count come from the checkpoint, its settings from the options:
        # a run resumed (or continued on another cluster) with another --lr or --adam-beta1
        # takes them (with --lr-scale sqrt the fleet's first report rescales the lr, as always)
        lr, beta1 = self.optimizer.lr, getattr(self.optimizer, "beta1", None)
        self.optimizer.load_state_dict(state.optimizer_state)
        if self.optimizer.lr != lr or getattr(self.optimizer, "beta1", None) != beta1:
            log.info(
                "optimizer settings from the options: lr %g (checkpoint %g)%s",
                lr,
                self.optimizer.lr,
                "" if beta1 is None else f", β1 {beta1:g} (checkpoint {self.optimizer.beta1:g})",
            )
            self.optimizer.lr = lr
            if beta1 is not None:
                self.optimizer.beta1 = beta1
        if state.theta_target is not None:
            self.theta_target = state.theta_target.copy()
        if state.last_grad is not None:
            self._prev_grad = (state.update - 1, state.last_grad.copy())
        self.window = ThetaWindow(opts.max_staleness)
        for u, th in zip(state.window_updates.tolist(), state.window_thetas, strict=True):
            self.window.push(int(u), th.copy())
        self.obs_stat = RunningStat.from_moments(state.obs_count, state.obs_mean, state.obs_m2)
        batcher_counters = {
            k.removeprefix("batcher_"): v
            for k, v in state.counters.items()
            if k.startswith("batcher_")
        }
        if opts.batch_follows_fleet:  # N may have grown past the first N's pending bound before
            self.batcher.max_pending = max(self.batcher.max_pending, len(state.pending))
        extra = json.loads(state.config) if state.config else {}
        if isinstance(self.batcher, StudyBatcher):
            self.batcher.restore(
                state.pending, batcher_counters, state.timesteps, update=state.update
            )
            if "study_rng_state" in extra:
                self.batcher.rng = restore_rng(extra["study_rng_state"])
        else:
            self.batcher.restore(state.pending, batcher_counters, state.timesteps)
        for k, v in state.counters.items():
            if k.startswith("rejected_"):
                self.rejected[k[len("rejected_") :]] = int(v)
        self.eval_history = [tuple(x) for x in extra.get("eval_history", [])]
        self.results_by_worker = Counter(extra.get("results_by_worker", {}))
        self.staleness_by_worker = Counter(extra.get("staleness_by_worker", {}))
        # entries of (sum, count) from before the running scale hold no sum of squares: the
        # history then rebuilds over the first RUNNING_BATCHES − 1 updates
        self._running.extend(
            (float(x[0]), int(x[1]), float(x[2]))
            for x in extra.get("running_history", [])
            if len(x) == 3
        )
        self._staleness_used.extend(
            (float(t), int(c)) for t, c in extra.get("lookahead_staleness", [])
        )
        self._stalest.extend(int(x) for x in extra.get("stalest", []))
        saved = extra.get("update_timesteps", {})
        self.update_timesteps = {u: saved[str(u)] for u in sorted(map(int, saved))}
        if "obs_snapshot" in extra:
            m, s = extra["obs_snapshot"]
            self.obs_snapshot = (np.array(m, np.float32), np.array(s, np.float32))
        return self


def write_summary(run_dir: Path, summary: dict) -> None:
    """Write RUN_DIR/summary.json atomically."""
    tmp = run_dir / (SUMMARY + ".tmp")
    tmp.write_text(json.dumps(summary, indent=2) + "\n")
    os.replace(tmp, run_dir / SUMMARY)


def make_run_config(opts: LearnerOptions, incarnation: int, noise_digest: str) -> RunConfig:
    return RunConfig(
        run_id=opts.resolved_run_id,
        incarnation=incarnation,
        env_id=opts.env,
        env_kwargs={},
        policy_kind=opts.resolved_policy,
        hidden=tuple(opts.hidden),
        sigma=opts.sigma,
        method=opts.method,
        noise_seed=opts.noise_seed,
        noise_size=opts.noise_size,
        noise_digest=noise_digest,
        eval_episodes=opts.eval_episodes,
        eval_every=opts.eval_every,
        obs_clip=opts.obs_clip,
        obs_stat_every_s=1.0,
        max_staleness=opts.max_staleness,
        batch_size=opts.initial_batch_size,
    )


# ====================================================================== the service


class _Stop:
    def __init__(self) -> None:
        self.event = threading.Event()
        self.reason = ""

    def set(self, reason: str) -> None:
        if not self.event.is_set():
            self.reason = reason
        self.event.set()


def _env_facts(env_id: str) -> tuple[int, int, int | None]:
    import gymnasium as gym

    env = gym.make(env_id)
    try:
        obs_dim = int(np.prod(env.observation_space.shape))
        act_dim = int(np.prod(env.action_space.shape))
        return obs_dim, act_dim, env.spec.max_episode_steps if env.spec else None
    finally:
        env.close()


def serve(opts: LearnerOptions, *, stop: threading.Event | None = None) -> int:
    """Run the learner until the budget is spent or it is told to stop. Returns an exit code."""
    if not logging.getLogger().handlers:
        logging.basicConfig(
            level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s"
        )
    run_dir = opts.resolved_run_dir
    run_dir.mkdir(parents=True, exist_ok=True)
    ckpt = run_dir / CHECKPOINT
    obs_dim, act_dim, max_steps = _env_facts(opts.env)
    if ckpt.exists() and opts.resume:
        try:
            state = load_state(ckpt)
        except StateError as exc:
            log.error("cannot resume from %s: %s", ckpt, exc)
            return 2
        opts = _with_run_id(opts, state.run_id)
        learner = Learner.restore(opts, state, obs_dim, act_dim, max_steps)
        log.info(
            "resumed %s at update %d, %d timesteps",
            ckpt,
            learner.update,
            learner.batcher.budget_timesteps,
        )
    else:
        if ckpt.exists():
            log.error(
                "%s already holds a run; pass --resume to continue it, or choose another --run-dir",
                run_dir,
            )
            return 2
        if opts.resume:
            log.warning("no checkpoint in %s: starting a new run", run_dir)
        learner = Learner.create(opts, obs_dim, act_dim, max_steps)
    (run_dir / CONFIG).write_text(opts.to_toml())
    keys = Keys(learner.run_config.run_id)

    stop_flag = _Stop()
    if stop is not None:
        threading.Thread(
            target=lambda: (stop.wait(), stop_flag.set("stopped")), daemon=True
        ).start()
    old_handlers = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            old_handlers[sig] = signal.signal(
                sig, lambda s, f: stop_flag.set(signal.Signals(s).name)
            )

    from dfd.learner.transport import OBS, RESULTS, STATUS, open_learner_transport

    workers_proc: tuple[subprocess.Popen, threading.Thread] | None = None
    try:
        with open_learner_transport(
            keys,
            mode=opts.mode,
            listen=opts.listen,
            connect=opts.connect,
            config_file=opts.zenoh_config,
            multicast=opts.multicast,
        ) as transport:
            transport.set_config(encode_run_config(learner.run_config))
            keyframe = encode_theta(learner.theta_message(transport.worker_count))
            transport.publish_theta(keyframe, keyframe)
            log.info(
                "run %s: %s on %s, d=%d, listening on %s",
                keys.run_id,
                opts.method,
                opts.env,
                learner.spec.num_params,
                ",".join(opts.listen) or "-",
            )
            if opts.local_workers:
                workers_proc = _spawn_local_workers(opts, keys.run_id)
            _loop(learner, transport, run_dir, stop_flag, (RESULTS, OBS, STATUS))
            # tell workers the run is over (twice: a put may race a worker's subscription)
            end = json.dumps({"event": "end", "incarnation": learner.incarnation}).encode()
            transport.publish_control(end)
            time.sleep(0.2)
            transport.publish_control(end)
    finally:
        for sig, h in old_handlers.items():
            signal.signal(sig, h)
        if workers_proc is not None:
            _stop_local_workers(*workers_proc)
    return 0


def _with_run_id(opts: LearnerOptions, run_id: str) -> LearnerOptions:
    import dataclasses

    if opts.run_id and opts.run_id != run_id:
        log.warning("--run-id %s ignored: the checkpoint's run is %s", opts.run_id, run_id)
    return dataclasses.replace(opts, run_id=run_id, run_dir=opts.resolved_run_dir)


def _drain_into(learner: Learner, transport, msgs: list, now: float, kinds) -> None:
    """One inbox drain into the learner, in arrival order; each run of result messages at once."""
    RESULTS, OBS, _STATUS = kinds
    results: list[tuple[str, bytes, bytes | None]] = []
    for m in msgs:
        if m.kind == RESULTS:
            results.append((m.key, m.payload, m.attachment))
            continue
        if results:
            learner.ingest_result_messages(results, now)
            results = []
        if m.kind == OBS:
            learner.ingest_obs(m.payload, now)
        else:
            learner.ingest_status(m.key, m.payload, now)
    if results:
        learner.ingest_result_messages(results, now)
    for reason, n in transport.inbox.dropped().items():
        learner.rejected[reason] = n


def _loop(learner: Learner, transport, run_dir: Path, stop: _Stop, kinds) -> None:
    opts = learner.opts
    t0 = time.monotonic()
    metrics_path = run_dir / METRICS
    last_ckpt_update, last_ckpt_t = learner.update, time.monotonic()
    last_theta_t = time.monotonic()
    repeat_query: object | None = None  # under deltas: what the latest-θ query answers for θ_u
    evals: list[tuple[int, float]] = []  # completed since the last update row, oldest first
    rate = UpdateRate()
    last_status_t = -math.inf

    def refresh_status(now: float) -> None:
        rate.add(now, learner.update)
        wall = learner.wall_s_before + now - t0
        status = learner.learner_status(wall, rate, transport.worker_count)
        transport.set_learner_status(encode_learner_status(status))

    with (
        Progress(opts.progress, opts.total_timesteps) as progress,
        MetricsLog(
            metrics_path,
            append=True,
            tensorboard=opts.resolved_tensorboard_dir,
            timesteps=learner.batcher.budget_timesteps,
        ) as metrics,
    ):
        if metrics.tensorboard is not None:
            log.info(
                "TensorBoard scalars to %s (view: tensorboard --logdir %s)",
                metrics.tensorboard.logdir,
                opts.tensorboard,
            )
        while not stop.event.is_set():
            now = time.monotonic()
            if now - last_status_t >= LEARNER_STATUS_EVERY_S:
                refresh_status(now)
                last_status_t = now
            _drain_into(learner, transport, transport.inbox.drain(timeout=0.05), now, kinds)
            evals += [(u, mean) for u, mean, _n in learner.completed_evals()]
            while learner.ready() and learner.budget_left > 0:
                fields = learner.step()
                workers = transport.worker_count
                if learner.publish_due(workers):
                    payloads, query = learner.theta_payloads(workers)
                    for payload in payloads:
                        transport.publish_theta(payload, query)
                    if opts.keyframe_every > 1:
                        repeat_query = query
                    last_theta_t = time.monotonic()
                else:
                    learner.theta_skipped += 1
                wall = learner.wall_s_before + time.monotonic() - t0
                rows = learner.update_rows(fields, wall, evals, workers, time.monotonic())
                evals = []
                for row in rows:
                    metrics.write(row)
                progress.show(rows[-1])
                if (
                    learner.update - last_ckpt_update >= opts.checkpoint_every
                    and time.monotonic() - last_ckpt_t >= CHECKPOINT_MIN_INTERVAL_S
                ):
                    save_state(run_dir / CHECKPOINT, learner.to_state(wall))
                    last_ckpt_update, last_ckpt_t = learner.update, time.monotonic()
            if learner.budget_left <= 0:
                stop.set("budget")
            elif time.monotonic() - last_theta_t >= THETA_REPEAT_S:
                if repeat_query is not None:
                    transport.publish_theta(learner.beat(), repeat_query)
                else:
                    keyframe = encode_theta(learner.theta_message(transport.worker_count))
                    transport.publish_theta(keyframe, keyframe)
                last_theta_t = time.monotonic()
        if stop.reason != "budget":
            # Stopped from outside: what arrived since the last pass goes into the checkpoint's
            # pending results (a resumed run uses it), not away with the process.
            _drain_into(learner, transport, transport.inbox.drain(), time.monotonic(), kinds)
        wall = learner.wall_s_before + time.monotonic() - t0
        progress.close()  # what follows prints below the bar's last state
        evals += [(u, mean) for u, mean, _n in learner.completed_evals()]
        for row in learner.eval_rows(evals, final=True):
            metrics.write(row)
    save_state(run_dir / CHECKPOINT, learner.to_state(wall))
    summary = learner.summary(wall, stop.reason)
    write_summary(run_dir, summary)
    log_final_eval(summary)
    log.info(
        "run %s ended (%s): %s updates, %s timesteps, %s env steps/s, final eval %s",
        learner.run_config.run_id,
        stop.reason,
        fmt_count(learner.update),
        fmt_count(summary["timesteps"]),
        fmt_sig(summary["env_steps_per_s"]),
        describe_final_eval(summary),
    )


def describe_final_eval(summary: dict) -> str:
    """summary.json's final evaluation for a person: `2847.3 (mean of 5 evaluations in
    timesteps 2,000,000-3,000,000)`."""
    return (
        f"{fmt_return(summary['final_eval_return'])} (mean of {summary['final_eval_count']} "
        f"evaluations in timesteps {fmt_count(summary['final_eval_from_timesteps'])}-"
        f"{fmt_count(summary['final_eval_to_timesteps'])})"
    )


def log_final_eval(summary: dict) -> None:
    """A warning when the final evaluation averages fewer than MIN_EVALS evaluations."""
    if summary["final_eval_too_few"]:
        log.warning(
            "final eval: %d evaluation(s) in timesteps %s-%s, fewer than %d: %s",
            summary["final_eval_count"],
            fmt_count(summary["final_eval_from_timesteps"]),
            fmt_count(summary["final_eval_to_timesteps"]),
            MIN_EVALS,
            "no final eval"
            if summary["final_eval_return"] is None
            else "the mean of those is a weak estimate",
        )


def _spawn_local_workers(
    opts: LearnerOptions, run_id: str
) -> tuple[subprocess.Popen, threading.Thread]:
    """Start `dfd-worker --workers N` on this host (a separate program: the learner never imports
    the worker)."""
    cmd = [
        sys.executable,
        "-m",
        "dfd.worker",
        "--connect",
        opts.local_connect_endpoint,
        "--run-id",
        run_id,
        "--workers",
        str(opts.local_workers),
    ]
    if opts.envs_per_worker:
        cmd += ["--envs-per-worker", str(opts.envs_per_worker)]
    env = dict(os.environ)
    # The learner's own settings of these are for it, not for the workers it starts (the former
    # names too: the worker still reads them).
    for k in (
        "DFD_CONNECT",
        "DFD_RUN_ID",
        "DFD_WORKERS",
        "DFD_ENVS_PER_WORKER",
        "DFD_PROCS",
        "DFD_ENVS_PER_PROC",
        "DFD_ZENOH_CONFIG",
    ):
        env.pop(k, None)
    log.info("starting %d local worker process(es)", opts.local_workers)
    proc = subprocess.Popen(
        cmd,
        env=env,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    output = threading.Thread(
        target=_forward_lines, args=(proc.stdout,), name="local-workers-output", daemon=True
    )
    output.start()
    return proc, output


def _forward_lines(source) -> None:
    """Copy the local workers' output to this process's stderr line by line, so that it goes
    through a live progress bar (printed above it) instead of tearing it."""
    with source:
        for line in iter(source.readline, b""):
            try:
                sys.stderr.write(line.decode("utf-8", "replace"))
                sys.stderr.flush()
            except (OSError, ValueError):  # stderr closed: the output is lost, the pipe drained
                pass


def _stop_local_workers(
    proc: subprocess.Popen, output: threading.Thread, grace_s: float = 10.0
) -> None:
    try:
        proc.wait(timeout=grace_s)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    # their last lines (a rollout process of theirs may still hold the pipe: bounded)
    output.join(timeout=2.0)
