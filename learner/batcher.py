"""Batch formation, the window of past θ and evaluation returns (paper Section 3.2 and appendix).

The learner accepts results until there are at least N; any beyond N go back to the buffer for
the next update (appendix, Algorithmic Details). Results are used in arrival order. Every result
gets exactly one `Verdict`, which can change once while it waits (a pending result whose θ falls
out of the window becomes STALE_DROPPED; for fd/es one that becomes delayed is DISCARDED; the
oldest beyond `max_pending` become OVERFLOW_DROPPED). Counters record every fate, never a silent
drop. Timesteps of every result except evaluations and rejected futures count in the budget: they
were spent on the environment whether or not the gradient used them (the paper's FD accounting).

When results arrive faster than updates use them (the learner has fallen behind), the rule is:
at most `max_pending` results wait (DEFAULT_PENDING_FACTOR batches by default); a result that
would make more drops the *oldest* pending one, counted as OVERFLOW_DROPPED (its timesteps still
count in the budget). Batches are still taken in arrival order from what is kept, so updates go
on at the estimator's pace whatever the arrival rate, and memory stays
max_pending × 32 bytes. Pending results are held as numpy columns (`ResultColumns`), so that
`add_columns` takes a whole message at the cost of a few array operations, and a move to a newer
update scans the pending updates once (an array minimum) before dropping anything.

Batches in episode-start order (`order="start"`, dfd only). In arrival order, the results an
update takes are the episodes that happened to *finish* in its window: right after θ_k is
broadcast the short ones come back, the long ones one or more updates later, so each θ's
perturbations are split across batches by length, and a batch compares short episodes of one θ
with long ones of another. With many episodes in flight per result an update takes (E/N ≈ 1,
every result delayed) that removes the contrast between perturbations that survive and those
that fall within one θ's results. In start order a θ's results wait until all of them are back
and then enter one batch together. The caller says when that is (`close_through`: the learner
knows it from each worker's results, which come in the order the worker finished them); every
pending result of a closed θ is *released*, and an update takes all released results (whole θ,
however many). Before the first θ is closed, batches are taken in arrival order. The cost: a θ's
results are used only after its longest episode, so updates come about once per longest
episode duration, with batches as large as the episodes started meanwhile.

For ars a batch is `batch_size / 2` complete antithetic pairs of θ_u (ARS's N directions, both
halves of each): `ready` counts the pairs among the pending results and `take` hands out the first
pairs to complete, both halves in arrival order, leaving halves still waiting for their partner
pending. Those become DISCARDED when θ moves on, like any result of an older θ for fd/es.

The delayed-data study (`StudyBatcher`, the paper's Fig. 2) builds batches of a fixed
composition instead: round(P·N) results of θ_{u−K} held back at the learner, the rest of θ_u.

Default window, DEFAULT_MAX_STALENESS = 50. A result arrives about one episode after its θ was
broadcast, and in one mean episode duration a cluster running E episodes at once completes about
E/N updates, so an episode c times the mean length comes back stale by about c·E/N updates, plus
whatever θ propagation and the learner's own update time add. E counts every env in flight:
workers step several envs in lockstep per process, so 2 processes × 16 envs is E = 32 even on two
cores. On InvertedPendulum-v5 with E = 32 and N = 20, a good 1000-step episode among 15-step
failures came back ~25 updates late, and a window of 20 dropped exactly the best results. 50 keeps
those while older results are perturbations of a θ so far from θ_u that ν dominates λ and says
little about ∇R(θ_u). The paper's Fig. 2 studies delays of up to 8 updates; the authors' own code
kept 100 past θ (its CLI used 10). Memory is (max_staleness + 1)·d·4 bytes: 1 MB at d = 5.3k,
204 MB at d = 10⁶ (lower --max-staleness for very large policies).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Iterator, Mapping
from enum import Enum

import numpy as np

from dfd.learner.estimators import METHODS, antithetic_pairs
from dfd.protocol.records import Result, ResultColumns

DEFAULT_MAX_STALENESS = 50
DEFAULT_PENDING_FACTOR = 64
"""max_pending defaults to this many batches."""
DEFAULT_EVAL_UPDATES = 64
"""Distinct updates whose evaluation returns are tracked at once."""
DEFAULT_EVAL_EPISODES = 1024
"""Evaluation returns kept per update."""
ORDERS = ("arrival", "start", "newest", "merge", "split-length", "split-random")
"""How batches are formed: in arrival order; whole θ at a time once their episodes are back; in
arrival order while the learner keeps up and the newest N once it has fallen behind; or in
arrival order, every pending result (up to MERGE_MAX_BATCHES × N) in one update once behind.
Two study orders (dfd): split-length takes the oldest 2N, makes this update from the N shortest
episodes and the next from the N longest, so that each batch holds a slice of episode lengths,
as a many-worker cluster's arrival order does; split-random splits the same 2N at random (the
same staleness, no selection by length). The held half is the head of the pending results; which
half is held is not in a checkpoint, so a resumed learner splits its pending results anew."""
SPLIT_ORDERS = ("split-length", "split-random")
BEHIND_BATCHES = 2
"""order="newest" or "merge", by default: with this many batches or more pending, the learner is
behind (`Batcher(behind_batches=...)`, --behind-batches)."""
MERGE_MAX_BATCHES = 8
"""order="merge": the most results one update takes, in batches (bounds an update's time)."""


class ThetaWindow:
    """The float32 θ_u of the last `max_staleness + 1` updates, exactly as broadcast.

    Holds every u with newest − u <= max_staleness; updates are pushed in increasing order.
    Stored arrays are private read-only copies.
    """

    def __init__(self, max_staleness: int = DEFAULT_MAX_STALENESS) -> None:
        if max_staleness < 0:
            raise ValueError(f"max_staleness must be >= 0, got {max_staleness}")
        self._max_staleness = int(max_staleness)
        self._thetas: dict[int, np.ndarray] = {}

    @property
    def max_staleness(self) -> int:
        return self._max_staleness

    @property
    def oldest(self) -> int | None:
        return next(iter(self._thetas), None)

    @property
    def newest(self) -> int | None:
        return next(reversed(self._thetas), None)

    @property
    def dim(self) -> int | None:
        newest = self.newest
        return None if newest is None else self._thetas[newest].shape[0]

    def push(self, update: int, theta: np.ndarray) -> None:
        theta = np.asarray(theta)
        if theta.ndim != 1 or theta.dtype != np.float32:
            raise ValueError(
                f"θ must be a float32 vector, got {theta.dtype} of shape {theta.shape}"
            )
        newest = self.newest
        if newest is not None and update <= newest:
            raise ValueError(f"update {update} pushed after update {newest}")
        if update < 0:
            raise ValueError(f"update must be >= 0, got {update}")
        dim = self.dim
        if dim is not None and theta.shape[0] != dim:
            raise ValueError(f"θ has {theta.shape[0]} entries, the window holds {dim}")
        if not np.all(np.isfinite(theta)):
            raise ValueError(f"θ of update {update} is not finite")
        stored = theta.copy()
        stored.flags.writeable = False
        self._thetas[int(update)] = stored
        while self._thetas and next(iter(self._thetas)) < update - self._max_staleness:
            del self._thetas[next(iter(self._thetas))]

    def get(self, update: int) -> np.ndarray:
        """θ of `update`, read-only; KeyError if it is not in the window."""
        try:
            return self._thetas[update]
        except KeyError:
            raise KeyError(
                f"update {update} is not in the window [{self.oldest}, {self.newest}]"
            ) from None

    def __contains__(self, update: object) -> bool:
        return update in self._thetas

    def __len__(self) -> int:
        return len(self._thetas)

    def updates(self) -> list[int]:
        """The updates held, oldest first."""
        return list(self._thetas)

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        """(u, θ_u) from oldest to newest."""
        return iter(list(self._thetas.items()))

    def to_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(updates int64 (K,), θ rows float32 (K, d)) for a checkpoint."""
        updates = np.fromiter(self._thetas, dtype=np.int64, count=len(self._thetas))
        if not self._thetas:
            return updates, np.zeros((0, 0), dtype=np.float32)
        return updates, np.stack(list(self._thetas.values()))

    @classmethod
    def from_arrays(
        cls, max_staleness: int, updates: np.ndarray, thetas: np.ndarray
    ) -> ThetaWindow:
        updates = np.asarray(updates)
        thetas = np.asarray(thetas)
        if updates.ndim != 1 or thetas.ndim != 2 or thetas.shape[0] != updates.shape[0]:
            raise ValueError(
                f"window arrays disagree: updates {updates.shape}, θ rows {thetas.shape}"
            )
        window = cls(max_staleness)
        for u, theta in zip(updates.tolist(), thetas, strict=True):
            window.push(u, theta)
        return window


class Verdict(Enum):
    """The fate of one result at the learner."""

    ACCEPTED = "accepted"
    """Pending, or used in a batch."""
    EVALUATION = "evaluation"
    """An evaluation episode on θ_u itself (seed None); the caller hands it to an EvalTracker."""
    STALE_DROPPED = "stale_dropped"
    """Its θ is older than the window."""
    FUTURE_REJECTED = "future_rejected"
    """Claims an update the learner has not produced."""
    DISCARDED = "discarded"
    """fd/es/ars, and dfd in the delayed-data study: a perturbation of an earlier θ."""
    OVERFLOW_DROPPED = "overflow_dropped"
    """The oldest pending result, dropped because the learner fell behind."""


VERDICTS = tuple(Verdict)
"""Verdicts in code order: `Batcher.add_columns` returns indices into this tuple."""
_ACCEPTED, _EVALUATION, _STALE, _FUTURE, _DISCARDED, _OVERFLOW = (
    VERDICTS.index(v)
    for v in (
        Verdict.ACCEPTED,
        Verdict.EVALUATION,
        Verdict.STALE_DROPPED,
        Verdict.FUTURE_REJECTED,
        Verdict.DISCARDED,
        Verdict.OVERFLOW_DROPPED,
    )
)

assert _ACCEPTED == 0  # an all-zero verdict array means every result was accepted

BUDGET_VERDICTS = frozenset(
    {Verdict.ACCEPTED, Verdict.STALE_DROPPED, Verdict.DISCARDED, Verdict.OVERFLOW_DROPPED}
)
"""Verdicts whose timesteps count in the run's timestep budget."""


class EvalTracker:
    """Evaluation returns (episodes on θ_u itself, seed None) collected per update.

    The service asks for θ_u to be evaluated, and reports the mean return once enough episodes
    arrived (`pop_complete`): every episode it asked for (`expect`), not just the first ones to
    come back. Each worker process that gets θ_u's quota runs that many episodes, so W processes
    run W × quota ≥ --eval-episodes; the first to come back are the shortest, and on a task that
    ends episodes early (Hopper's falls) a mean of the first --eval-episodes of them is biased
    low — at W = 64 one-episode quotas it would be the 10 shortest of 64. An episode that never
    comes (its process left, or dropped a quota it had no slot for) delays the report until the
    update is max_age old, when it is made from what came.

    Memory is bounded: at most `max_updates` updates are tracked (the oldest is dropped first)
    and at most `max_episodes` returns are kept per update; every return not kept is counted in
    `dropped`. Once an update has been popped, later evaluations
    of it are counted in `late` and ignored, so each update is reported once.
    """

    def __init__(
        self, max_updates: int = DEFAULT_EVAL_UPDATES, max_episodes: int = DEFAULT_EVAL_EPISODES
    ) -> None:
        if max_updates < 1 or max_episodes < 1:
            raise ValueError("max_updates and max_episodes must be >= 1")
        self.max_updates = max_updates
        self.max_episodes = max_episodes
        self._returns: dict[int, list[float]] = {}
        self._expected: dict[int, int] = {}
        self._closed: deque[int] = deque(maxlen=max_updates)
        self.dropped = 0
        self.late = 0

    def add(self, result: Result) -> int:
        """Record an evaluation; returns the episodes now kept for its update (0 if not kept)."""
        if result.seed is not None:
            raise ValueError("EvalTracker takes evaluation records (seed None) only")
        u = result.update
        if u in self._closed:
            self.late += 1
            return 0
        returns = self._returns.get(u)
        if returns is None:
            if len(self._returns) >= self.max_updates:
                oldest = min(self._returns)
                if u < oldest:
                    self.dropped += 1
                    return 0
                self.dropped += len(self._returns.pop(oldest))
                self._closed.append(oldest)
            returns = self._returns[u] = []
        if len(returns) >= self.max_episodes:
            self.dropped += 1
            return len(returns)
        returns.append(float(result.reward))
        return len(returns)

    def expect(self, update: int, episodes: int) -> None:
        """θ_update's evaluation is complete once this many episodes are back (the largest of
        the values given; at most max_episodes)."""
        if update in self._closed or episodes < 1:
            return
        self._expected[update] = min(
            self.max_episodes, max(episodes, self._expected.get(update, 0))
        )
        if len(self._expected) > self.max_updates:
            del self._expected[min(self._expected)]

    def expected(self, update: int) -> int | None:
        return self._expected.get(update)

    def episodes(self, update: int) -> int:
        return len(self._returns.get(update, ()))

    def updates(self) -> list[int]:
        return sorted(self._returns)

    def returns(self, update: int) -> list[float]:
        return list(self._returns.get(update, ()))

    def pop_complete(
        self, episodes: int, current_update: int, max_age: int = DEFAULT_MAX_STALENESS
    ) -> list[tuple[int, list[float]]]:
        """(update, returns) for every update with all its expected episodes back (`expect`;
        `episodes` where nothing was said), and for every update older than current_update −
        max_age whatever it has (its missing episodes are not coming); oldest first, removed
        from the tracker."""
        done = [
            u
            for u in sorted(self._returns)
            if len(self._returns[u]) >= self._expected.get(u, episodes)
            or current_update - u > max_age
        ]
        out = []
        for u in done:
            self._expected.pop(u, None)
            out.append((u, self._returns.pop(u)))
            self._closed.append(u)
        return out


def auto_batch_size(envs_in_flight: int, per_env: float, minimum: int, even: bool = False) -> int:
    """N for --batch-size auto: max(minimum, ⌈per_env × envs in flight⌉), rounded up to even
    for es (antithetic pairs).

    In a cluster running E episodes at once, about E/N updates happen during one episode, so a
    result is about E/N updates stale and a share of the batch that grows with E/N was evaluated
    on an older θ (learner docs: docs/scaling.md). Tying N to E keeps that ratio fixed as workers
    join, as ES's batches grow with its workers.
    """
    if envs_in_flight < 0 or minimum < 1 or not per_env > 0:
        raise ValueError("envs_in_flight >= 0, minimum >= 1 and per_env > 0 are required")
    n = max(minimum, math.ceil(per_env * envs_in_flight - 1e-9))
    if even and n % 2:
        n += 1
    return n


class _PendingColumns:
    """A FIFO of training results (no evaluations) as numpy columns with room to append."""

    def __init__(self, capacity: int) -> None:
        self._alloc(max(16, capacity))
        self._head = self._tail = 0

    def _alloc(self, capacity: int) -> None:
        self._reward = np.empty(capacity, np.float64)
        self._seed = np.empty(capacity, np.int64)
        self._length = np.empty(capacity, np.int64)
        self._update = np.empty(capacity, np.int64)

    def __len__(self) -> int:
        return self._tail - self._head

    def view(self, stop: int | None = None) -> ResultColumns:
        """The first `stop` (default all) pending results; arrays alias the store."""
        h = self._head
        t = self._tail if stop is None else h + stop
        return ResultColumns(
            self._reward[h:t],
            self._seed[h:t],
            np.zeros(t - h, np.bool_),
            self._length[h:t],
            self._update[h:t],
        )

    def updates(self) -> np.ndarray:
        return self._update[self._head : self._tail]

    def lengths(self, stop: int) -> np.ndarray:
        return self._length[self._head : self._head + stop]

    def push(self, cols: ResultColumns) -> None:
        k = len(cols)
        if self._tail + k > self._reward.shape[0]:
            n = len(self)
            old = self.view()
            if n + k > self._reward.shape[0] // 2:
                self._alloc(2 * (n + k))
            for dst, src in zip(
                (self._reward, self._seed, self._length, self._update),
                (old.reward_n, old.seed_n, old.length_n, old.update_n),
                strict=True,
            ):
                dst[:n] = src  # forward copy: safe when dst and src share a buffer
            self._head, self._tail = 0, n
        t = self._tail
        self._reward[t : t + k] = cols.reward_n
        self._seed[t : t + k] = cols.seed_n
        self._length[t : t + k] = cols.length_n
        self._update[t : t + k] = cols.update_n
        self._tail = t + k

    def push_one(self, r: Result) -> None:
        if self._tail == self._reward.shape[0]:
            self.push(ResultColumns.from_results([r]))
            return
        t = self._tail
        self._reward[t], self._seed[t], self._length[t], self._update[t] = (
            r.reward,
            r.seed,
            r.length,
            r.update,
        )
        self._tail = t + 1

    def oldest_length(self) -> int:
        return int(self._length[self._head])

    def permute_head(self, order: np.ndarray) -> None:
        """Reorder the oldest len(order) results: position i gets the one that was at order[i]."""
        h, t = self._head, self._head + len(order)
        for col in (self._reward, self._seed, self._length, self._update):
            col[h:t] = col[h:t][order]

    def pop(self, k: int) -> ResultColumns:
        """The oldest `k` as a private copy, removed."""
        out = self.view(k).select(np.arange(k))
        self._head += k
        return out

    def pop_newest(self, k: int) -> ResultColumns:
        """The newest `k` (in arrival order) as a private copy, removed."""
        n = len(self)
        out = self.view().select(np.arange(n - k, n))
        self._tail -= k
        return out

    def drop(self, k: int) -> None:
        self._head += k

    def keep(self, mask: np.ndarray) -> None:
        """Keep only the pending results where `mask` is True, in order."""
        kept = self.view().select(mask)
        n = len(kept)
        h = self._head
        self._reward[h : h + n] = kept.reward_n
        self._seed[h : h + n] = kept.seed_n
        self._length[h : h + n] = kept.length_n
        self._update[h : h + n] = kept.update_n
        self._tail = h + n

    def clear(self) -> None:
        self._head = self._tail = 0


def _check_pairs(batch_size: int) -> None:
    if batch_size < 2 or batch_size % 2:
        raise ValueError(
            f"ars batches are antithetic pairs: batch_size must be even and >= 2, got {batch_size}"
        )


def _exact_sum(x_n: np.ndarray) -> int:
    """Σ x as a Python int, without int64 overflow for any valid lengths."""
    if x_n.size == 0:
        return 0
    if int(x_n.max()) <= np.iinfo(np.int64).max // x_n.size:
        return int(x_n.sum())
    return sum(x_n.tolist())


class Batcher:
    """Collects results into batches of exactly `batch_size` for the estimator of `method`.

    Pure bookkeeping: the caller passes the learner's current update to every call, which must
    never decrease.
    """

    def __init__(
        self,
        batch_size: int,
        max_staleness: int = DEFAULT_MAX_STALENESS,
        method: str = "dfd",
        max_pending: int | None = None,
        order: str = "arrival",
        behind_batches: int = BEHIND_BATCHES,
    ) -> None:
        if order not in ORDERS:
            raise ValueError(f"unknown order {order!r}; expected one of {ORDERS}")
        if order == "start" and method != "dfd":
            raise ValueError("order='start' needs method dfd (fd and es use current results only)")
        if order in SPLIT_ORDERS and method != "dfd":
            raise ValueError(f"order={order!r} needs method dfd (its second half is delayed)")
        if order in ("newest", "merge") and method == "ars":
            raise ValueError(f"order={order!r} does not apply to ars (its batches are pairs)")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if behind_batches < 1:
            raise ValueError(f"behind_batches must be >= 1, got {behind_batches}")
        if max_staleness < 0:
            raise ValueError(f"max_staleness must be >= 0, got {max_staleness}")
        if method not in METHODS:
            raise ValueError(f"unknown method {method!r}; expected one of {METHODS}")
        if max_pending is None:
            max_pending = DEFAULT_PENDING_FACTOR * batch_size
        if max_pending < batch_size:
            raise ValueError(f"max_pending ({max_pending}) must be >= batch_size ({batch_size})")
        if method == "ars":
            _check_pairs(batch_size)
        self.batch_size = batch_size
        self.max_staleness = max_staleness
        self.method = method
        self.max_pending = max_pending
        self._pending = _PendingColumns(2 * max_pending)
        self._held = False  # split orders: the head N is the second half of the last 2N
        self._current = 0
        self._counts = dict.fromkeys(Verdict, 0)
        self._timesteps = dict.fromkeys(Verdict, 0)
        self.batches = 0
        """Batches taken."""
        self.taken = 0
        """Results handed out in batches."""
        self.newest_batches = 0
        """order="newest": batches taken from the newest end because the learner was behind."""
        self.merged_batches = 0
        """order="merge": updates that took more than one batch because the learner was behind."""
        self.order = order
        self.behind_batches = int(behind_batches)
        """order="newest" or "merge": batches pending from which the learner counts as behind."""
        self._current_only = method != "dfd"
        """Whether a result of an older θ is DISCARDED (fd, es, ars; the study's batches)."""
        self._closed = -1
        """order="start": every update <= this is closed (its pending results are released)."""

    def resize(self, batch_size: int) -> None:
        """Use `batch_size` results per batch from the next `take` on; pending results stay.

        max_pending grows with it (never shrinks: nothing already accepted is dropped for it).
        """
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if self.method == "ars":
            _check_pairs(batch_size)
        self.batch_size = batch_size
        self.max_pending = max(self.max_pending, DEFAULT_PENDING_FACTOR * batch_size)

    # -- arrivals ---------------------------------------------------------------------------

    def add(self, result: Result, current_update: int) -> Verdict:
        self._advance(current_update)
        staleness = current_update - result.update
        if staleness < 0:
            verdict = Verdict.FUTURE_REJECTED
        elif result.seed is None:
            verdict = Verdict.EVALUATION
        elif staleness > self.max_staleness:
            verdict = Verdict.STALE_DROPPED
        elif staleness > 0 and self._current_only:
            verdict = Verdict.DISCARDED
        else:
            verdict = Verdict.ACCEPTED
            self._pending.push_one(result)
        self._counts[verdict] += 1
        self._timesteps[verdict] += result.length
        if len(self._pending) > self.max_pending:
            self._move(self._pending.oldest_length(), 1, Verdict.OVERFLOW_DROPPED)
            self._pending.drop(1)
        return verdict

    def add_columns(self, results: ResultColumns, current_update: int) -> np.ndarray:
        """`add` for each result in order; returns their verdicts as int8 indices into VERDICTS.

        Exactly what adding them one by one gives: the same verdicts, counters and pending
        results (overflow drops the oldest either way).
        """
        self._advance(current_update)
        update_n = results.update_n
        n = len(results)
        limit = 0 if self._current_only else self.max_staleness
        if (
            n
            and int(update_n.max()) <= current_update
            and current_update - int(update_n.min()) <= limit
            and not results.eval_n.any()
        ):  # the common message: every result accepted (a few array reductions)
            self._counts[Verdict.ACCEPTED] += n
            self._timesteps[Verdict.ACCEPTED] += _exact_sum(results.length_n)
            self._pending.push(results)
            self._trim()
            return np.zeros(n, np.int8)
        code = np.full(n, _ACCEPTED, np.int8)
        staleness = current_update - update_n
        code[staleness > self.max_staleness] = _STALE
        if self._current_only:
            code[(staleness > 0) & (staleness <= self.max_staleness)] = _DISCARDED
        code[results.eval_n] = _EVALUATION
        code[staleness < 0] = _FUTURE
        counts = np.bincount(code, minlength=len(VERDICTS))
        accepted = code == _ACCEPTED
        for c in np.flatnonzero(counts):
            v = VERDICTS[c]
            self._counts[v] += int(counts[c])
            mask = accepted if c == _ACCEPTED else code == c
            self._timesteps[v] += _exact_sum(results.length_n[mask])
        if counts[_ACCEPTED]:
            self._pending.push(
                results if counts[_ACCEPTED] == len(results) else results.select(accepted)
            )
        self._trim()
        return code

    def _trim(self) -> None:
        excess = len(self._pending) - self.max_pending
        if excess > 0:
            self._move(_exact_sum(self._pending.lengths(excess)), excess, Verdict.OVERFLOW_DROPPED)
            self._pending.drop(excess)

    def ready(self, current_update: int | None = None) -> bool:
        """Whether `take(current_update)` would return a batch (default: the last update seen).

        Moving to a newer update first drops pending results that left the window, so a
        backlog drained over many consecutive updates never promises a batch it cannot give.
        """
        if current_update is not None:
            self._advance(current_update)
        if self.method == "ars":
            return self._pairs()[0].size >= self.batch_size // 2
        if self.order == "start" and self._closed >= 0:
            return self.released() > 0
        if self.order in SPLIT_ORDERS:
            n = self.batch_size
            return len(self._pending) >= (n if self._held else 2 * n)
        return len(self._pending) >= self.batch_size

    def released(self) -> int:
        """order="start": pending results whose θ is closed (all pending in arrival order)."""
        if self.order == "arrival":
            return len(self._pending)
        return int(np.count_nonzero(self._pending.updates() <= self._closed))

    @property
    def closed(self) -> int:
        """order="start": the newest closed update (-1: none yet)."""
        return self._closed

    def close_through(self, update: int) -> None:
        """order="start": every episode evaluated on θ of `update` or older is back; their
        pending results are released (never undone: a later, smaller value is ignored)."""
        if self.order == "start":
            self._closed = max(self._closed, int(update))

    def take(self, current_update: int) -> ResultColumns:
        """Exactly `batch_size` results in arrival order; the rest stay for the next update.

        order="start": once a θ is closed, every released result (whole θ, however many);
        before, the arrival-order batch. order="newest": with `behind_batches` batches or more
        pending, the newest `batch_size` (in arrival order); older ones stay pending.
        order="merge": with `behind_batches` batches or more pending, the oldest pending results,
        all of them up to MERGE_MAX_BATCHES × `batch_size`, as one batch.
        A sequence of `Result` (held as columns, which the estimators read directly). For ars:
        the first `batch_size / 2` antithetic pairs to complete, both halves, in arrival order.
        """
        self._advance(current_update)
        if self.method == "ars":
            return self._take_pairs()
        if not self.ready():
            raise RuntimeError(
                f"batch not ready: {len(self._pending)} of {self.batch_size} results pending"
                + (f", {self.released()} released" if self._closed >= 0 else "")
            )
        if self.order == "start" and self._closed >= 0:
            mask = self._pending.updates() <= self._closed
            batch = self._pending.view().select(mask)
            self._pending.keep(~mask)
        elif self.order == "newest" and self._behind():
            batch = self._pending.pop_newest(self.batch_size)
            self.newest_batches += 1
        elif self.order == "merge" and self._behind():
            batch = self._pending.pop(min(len(self._pending), MERGE_MAX_BATCHES * self.batch_size))
            self.merged_batches += 1
        elif self.order in SPLIT_ORDERS:
            if not self._held:  # the oldest 2N: the first half now, the second next update
                two = 2 * self.batch_size
                if self.order == "split-length":
                    order = np.argsort(self._pending.view(two).length_n, kind="stable")
                else:
                    order = np.random.default_rng(self.batches).permutation(two)
                self._pending.permute_head(order)
            self._held = not self._held
            batch = self._pending.pop(self.batch_size)
        else:
            batch = self._pending.pop(self.batch_size)
        self.batches += 1
        self.taken += len(batch)
        return batch

    def _behind(self) -> bool:
        return len(self._pending) >= self.behind_batches * self.batch_size

    def _pairs(self) -> tuple[np.ndarray, np.ndarray]:
        return antithetic_pairs(self._pending.view().seed_n)

    def _take_pairs(self) -> ResultColumns:
        plus_k, minus_k = self._pairs()
        want = self.batch_size // 2
        if plus_k.size < want:
            raise RuntimeError(f"batch not ready: {plus_k.size} of {want} antithetic pairs pending")
        chosen = np.zeros(len(self._pending), dtype=bool)
        chosen[plus_k[:want]] = True
        chosen[minus_k[:want]] = True
        batch = self._pending.view().select(chosen)
        self._pending.keep(~chosen)
        self.batches += 1
        self.taken += len(batch)
        return batch

    # -- counters ---------------------------------------------------------------------------

    @property
    def current_update(self) -> int:
        return self._current

    @property
    def counts(self) -> dict[Verdict, int]:
        """Results per verdict; every result added is counted under exactly one."""
        return dict(self._counts)

    @property
    def timesteps(self) -> dict[Verdict, int]:
        return dict(self._timesteps)

    @property
    def discarded_total(self) -> int:
        """Results not used for a gradient although their timesteps count in the budget."""
        return sum(self._counts[v] for v in BUDGET_VERDICTS - {Verdict.ACCEPTED})

    @property
    def budget_timesteps(self) -> int:
        """Timesteps that count in the run's budget (BUDGET_VERDICTS)."""
        return sum(self._timesteps[v] for v in BUDGET_VERDICTS)

    def counters(self) -> dict[str, int]:
        """Flat counters for logs and checkpoints."""
        out: dict[str, int] = {}
        for v in Verdict:
            out[v.value] = self._counts[v]
            out[f"{v.value}_timesteps"] = self._timesteps[v]
        out["batches"] = self.batches
        out["taken"] = self.taken
        out["newest_batches"] = self.newest_batches
        out["merged_batches"] = self.merged_batches
        return out

    def load_counters(self, counters: Mapping[str, int]) -> None:
        """Restore counters written by `counters()` (missing keys are 0)."""
        known = set(self.counters())
        unknown = set(counters) - known
        if unknown:
            raise ValueError(f"unknown batcher counters: {sorted(unknown)}")
        for name, value in counters.items():
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise ValueError(f"counter {name!r} must be a non-negative int, got {value!r}")
        get = counters.get
        for v in Verdict:
            self._counts[v] = get(v.value, 0)
            self._timesteps[v] = get(f"{v.value}_timesteps", 0)
        self.batches = get("batches", 0)
        self.taken = get("taken", 0)
        self.newest_batches = get("newest_batches", 0)
        self.merged_batches = get("merged_batches", 0)

    # -- checkpointing ----------------------------------------------------------------------

    def pending_results(self) -> list[Result]:
        """The pending results in arrival order."""
        return list(self._pending.view())

    def pending_columns(self) -> ResultColumns:
        """`pending_results` as columns (a private copy)."""
        return self._pending.view().select(np.arange(len(self._pending)))

    def restore(
        self,
        pending: Iterable[Result],
        counters: Mapping[str, int] | None = None,
        timesteps: int | None = None,
    ) -> None:
        """Resume from a checkpoint: its pending results (arrival order) and `counters()`.

        `timesteps`, if given, is the checkpoint's budget and must equal the restored
        `budget_timesteps`. Pending results whose θ has left the window are dropped at the
        next `add`/`take`, like any other.
        """
        if not isinstance(pending, ResultColumns):
            pending = ResultColumns.from_results(list(pending))
        if pending.eval_n.any():
            raise ValueError("pending results cannot be evaluation records")
        if len(pending) > self.max_pending:
            raise ValueError(
                f"{len(pending)} pending results exceed max_pending {self.max_pending}"
            )
        if counters is not None:
            self.load_counters(counters)
        if timesteps is not None and timesteps != self.budget_timesteps:
            raise ValueError(
                f"checkpoint budget of {timesteps} timesteps disagrees with its counters "
                f"({self.budget_timesteps})"
            )
        self._pending.clear()
        self._pending.push(pending)

    # -- internals --------------------------------------------------------------------------

    def _advance(self, current_update: int) -> None:
        if current_update < self._current:
            raise ValueError(f"current update went back from {self._current} to {current_update}")
        if current_update == self._current:
            return
        self._current = current_update
        if not len(self._pending):
            return
        # Pending results are never of a future update, so only the oldest one decides
        # whether any leaves: the window (dfd) or any delay at all (fd/es, the study).
        update_n = self._pending.updates()
        limit = 0 if self._current_only else self.max_staleness
        if current_update - int(update_n.min()) <= limit:
            return
        staleness = current_update - update_n
        stale = staleness > self.max_staleness
        leaving = staleness > 0 if self._current_only else stale
        lengths = self._pending.view().length_n
        n_stale = int(stale.sum())
        if n_stale:
            self._move(_exact_sum(lengths[stale]), n_stale, Verdict.STALE_DROPPED)
        n_discarded = int(leaving.sum()) - n_stale
        if n_discarded:
            discarded = leaving & ~stale
            self._move(_exact_sum(lengths[discarded]), n_discarded, Verdict.DISCARDED)
        self._pending.keep(~leaving)

    def _move(self, timesteps: int, n: int, verdict: Verdict) -> None:
        """`n` accepted results of `timesteps` in total get `verdict` instead."""
        self._counts[Verdict.ACCEPTED] -= n
        self._timesteps[Verdict.ACCEPTED] -= timesteps
        self._counts[verdict] += n
        self._timesteps[verdict] += timesteps


STUDY_SEED_TAG = 0xF2
"""spawn_key of the study's random choice of held results:
np.random.SeedSequence(seed, spawn_key=(STUDY_SEED_TAG,)), a stream of its own, apart from θ's
initialisation (the run seed itself) and the simulator's (spawn keys 7 and 8)."""


def study_rng(seed: int) -> np.random.Generator:
    """The Generator that chooses the held results of a study run with this seed."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(STUDY_SEED_TAG,)))


class StudyBatcher(Batcher):
    """The paper's delayed-data study (Fig. 2): every batch after the warm-up is exactly
    n_d = round(P·N) results evaluated on θ_{u−K} and N − n_d results of θ_u.

    The delayed results are not naturally late ones: they were current when they arrived and
    were *held back at the learner* for exactly K updates. The rule, at update u:

    - a result of an older θ than θ_u (naturally delayed, on arrival or while it waits) is
      DISCARDED and counted, as for fd, so that the composition is exact;
    - u >= K: the first N current results in arrival order are taken; n_d of them, chosen at
      random, are held for update u + K, and the batch is the other N − n_d plus the n_d held
      since update u − K;
    - warm-up, u < K (no θ_{u−K} yet): the first N + n_d current results are taken; n_d of them,
      chosen at random, are held for u + K, and the other N make an all-current batch.

    The choice is random (`rng`, a Generator of its own, `study_rng`), not the first arrivals:
    right after an update those are the shortest episodes, and holding them would make the
    delayed part of every batch its short episodes. Held results are ACCEPTED when they arrive
    (their timesteps count in the budget then) and stay ACCEPTED: `pending_results` lists them
    with the pending ones, so every result still has one verdict and ACCEPTED = `taken` +
    pending + held. The estimator is dfd's, unchanged, with λ_i = σε_i + θ_{u−K} − θ_u, so
    K <= max_staleness keeps θ_{u−K} in the window. P = 0 gives all-current batches (fd's
    composition with dfd's estimator), P = 1 all-delayed ones.
    """

    def __init__(
        self,
        batch_size: int,
        delay: int,
        delayed_fraction: float,
        max_staleness: int = DEFAULT_MAX_STALENESS,
        *,
        rng: np.random.Generator,
        max_pending: int | None = None,
    ) -> None:
        if not (isinstance(delay, int) and 1 <= delay <= max_staleness):
            raise ValueError(
                f"delay must be between 1 and max_staleness ({max_staleness}), got {delay}"
            )
        if not 0.0 <= delayed_fraction <= 1.0:
            raise ValueError(f"delayed_fraction must be in [0, 1], got {delayed_fraction}")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        n_delayed = round(delayed_fraction * batch_size)
        if max_pending is None:
            max_pending = DEFAULT_PENDING_FACTOR * batch_size
        if max_pending < batch_size + n_delayed:
            raise ValueError(
                f"max_pending ({max_pending}) must be >= batch_size + the delayed results "
                f"({batch_size + n_delayed}): the warm-up waits for that many"
            )
        super().__init__(batch_size, max_staleness, "dfd", max_pending, "arrival")
        self._current_only = True
        self.delay = delay
        """K: the held results are used exactly this many updates after their θ."""
        self.delayed_fraction = float(delayed_fraction)
        """P: the share of each batch after the warm-up that is delayed."""
        self.n_delayed = n_delayed
        """n_d = round(P·N) (Python's round: halves to even)."""
        self.rng = rng
        self._held: dict[int, ResultColumns] = {}
        """θ's update → its n_d results held for update + K."""

    def resize(self, batch_size: int) -> None:
        if batch_size != self.batch_size:
            raise ValueError("the study's batches have a fixed N (a numeric --batch-size)")

    def held(self) -> dict[int, ResultColumns]:
        """θ's update → the results of it held back, to be used at update + K."""
        return dict(self._held)

    def _wanted(self) -> int:
        """Current results a batch at the current update takes from the pending ones."""
        return self.batch_size + (self.n_delayed if self._current < self.delay else 0)

    def ready(self, current_update: int | None = None) -> bool:
        if current_update is not None:
            self._advance(current_update)
        return len(self._pending) >= self._wanted()

    def released(self) -> int:
        return len(self._pending)

    def take(self, current_update: int) -> ResultColumns:
        """The batch of `current_update` by the study's rule (class docstring): the held
        results of θ_{u−K} first, then the current ones, each in arrival order."""
        self._advance(current_update)
        u = self._current
        want = self._wanted()
        if len(self._pending) < want:
            raise RuntimeError(
                f"batch not ready: {len(self._pending)} of {want} current results pending"
            )
        got = self._pending.pop(want)
        hold = np.zeros(want, dtype=bool)
        if self.n_delayed:
            hold[self.rng.choice(want, size=self.n_delayed, replace=False)] = True
            self._held[u] = got.select(hold)
        batch = got.select(~hold)
        if u >= self.delay and self.n_delayed:
            released = self._held.pop(u - self.delay, None)
            if released is None:
                raise RuntimeError(f"no results held for update {u} (of θ_{u - self.delay})")
            batch = _concat(released, batch)
        self.batches += 1
        self.taken += len(batch)
        return batch

    def pending_results(self) -> list[Result]:
        """The held results (by their θ's update, oldest first), then the pending ones in
        arrival order."""
        return list(self.pending_columns())

    def pending_columns(self) -> ResultColumns:
        """`pending_results` as columns (a private copy). Once the batcher has moved to the
        learner's update u, the pending results are all of θ_u and the held ones of older θ,
        which is how `restore` tells them apart."""
        parts = [self._held[j] for j in sorted(self._held)]
        return _concat(*parts, self._pending.view())

    def restore(
        self,
        pending: Iterable[Result],
        counters: Mapping[str, int] | None = None,
        timesteps: int | None = None,
        *,
        update: int | None = None,
    ) -> None:
        """`Batcher.restore` at the learner's `update` u: results of θ_u are pending, those of
        an older θ_j go back into the hold for update j + K. The hold must be what the rule
        leaves after update u − 1: exactly n_d results of each θ_j, u − K <= j < u."""
        if update is None:
            raise ValueError("a study batcher is restored at the checkpoint's update")
        cols = (
            pending
            if isinstance(pending, ResultColumns)
            else ResultColumns.from_results(list(pending))
        )
        if len(cols) and int(cols.update_n.max()) > update:
            raise ValueError(f"a pending result of an update after the checkpoint's {update}")
        older = cols.update_n < update
        held = cols.select(older)
        expected = range(max(0, update - self.delay), update) if self.n_delayed else range(0)
        updates_k, counts_k = np.unique(held.update_n, return_counts=True)
        found = dict(zip(updates_k.tolist(), counts_k.tolist(), strict=True))
        want = dict.fromkeys(expected, self.n_delayed)
        if found != want:
            raise ValueError(
                f"the checkpoint holds results of updates {found} (update: count); at update "
                f"{update} the study (delay {self.delay}, {self.n_delayed} delayed of "
                f"{self.batch_size}) holds {want}"
            )
        super().restore(cols.select(~older), counters, timesteps)
        self._held = {j: held.select(held.update_n == j) for j in expected}
        self._current = max(self._current, update)


def _concat(*parts: ResultColumns) -> ResultColumns:
    """Columns laid end to end (a private copy)."""
    if not parts:
        return ResultColumns.empty()
    return ResultColumns(
        *(
            np.concatenate([getattr(p, name) for p in parts])
            for name in ("reward_n", "seed_n", "eval_n", "length_n", "update_n")
        )
    )
