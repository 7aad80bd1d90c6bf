"""Batch formation, verdict accounting, the θ window and evaluation tracking."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dfd.learner.batcher import (
    BUDGET_VERDICTS,
    DEFAULT_MAX_STALENESS,
    VERDICTS,
    Batcher,
    EvalTracker,
    ThetaWindow,
    Verdict,
)
from dfd.learner.estimators import METHODS
from dfd.protocol.records import Result, ResultColumns

PER_RESULT_METHODS = tuple(m for m in METHODS if m != "ars")
"""Methods whose batches are any N results; ars batches antithetic pairs (test_ars.py)."""


def res(update: int, seed: int | None = 0, length: int = 10, reward: float = 1.0) -> Result:
    return Result(reward, seed, length, update)


# -- ThetaWindow ----------------------------------------------------------------------------


def test_window_keeps_the_last_max_staleness_plus_one_updates() -> None:
    window = ThetaWindow(max_staleness=3)
    assert window.oldest is None and window.newest is None and len(window) == 0
    thetas = {u: np.full(4, u, dtype=np.float32) for u in range(10)}
    for u in range(10):
        window.push(u, thetas[u])
        assert window.newest == u
        assert window.oldest == max(0, u - 3)
    assert window.updates() == [6, 7, 8, 9]
    assert 5 not in window and 6 in window
    with pytest.raises(KeyError):
        window.get(5)
    assert [u for u, _ in window] == [6, 7, 8, 9]
    for u, theta in window:
        np.testing.assert_array_equal(theta, thetas[u])


def test_window_evicts_by_update_number_across_gaps() -> None:
    window = ThetaWindow(max_staleness=5)
    for u in (0, 1, 3, 7, 8):
        window.push(u, np.zeros(2, dtype=np.float32))
    assert window.updates() == [3, 7, 8]


def test_window_stores_private_read_only_copies() -> None:
    window = ThetaWindow(2)
    theta = np.arange(5, dtype=np.float32)
    window.push(0, theta)
    theta[0] = 99.0
    assert window.get(0)[0] == 0.0
    with pytest.raises(ValueError):
        window.get(0)[1] = 5.0


@pytest.mark.parametrize(
    ("update", "theta", "match"),
    [
        (3, np.zeros(4, dtype=np.float32), "after update"),
        (5, np.zeros(4, dtype=np.float64), "float32"),
        (5, np.zeros((2, 2), dtype=np.float32), "float32"),
        (5, np.zeros(3, dtype=np.float32), "entries"),
        (5, np.array([0, 0, np.nan, 0], dtype=np.float32), "finite"),
    ],
)
def test_window_rejects_bad_pushes(update: int, theta: np.ndarray, match: str) -> None:
    window = ThetaWindow(2)
    window.push(3, np.zeros(4, dtype=np.float32))
    with pytest.raises(ValueError, match=match):
        window.push(update, theta)
    assert window.updates() == [3]


def test_window_arrays_round_trip() -> None:
    rng = np.random.default_rng(0)
    window = ThetaWindow(4)
    for u in range(7):
        window.push(u, rng.normal(size=6).astype(np.float32))
    updates, rows = window.to_arrays()
    assert updates.dtype == np.int64 and rows.dtype == np.float32 and rows.shape == (5, 6)
    again = ThetaWindow.from_arrays(4, updates, rows)
    assert again.updates() == window.updates()
    for u, theta in window:
        np.testing.assert_array_equal(again.get(u), theta)
    empty_updates, empty_rows = ThetaWindow(3).to_arrays()
    assert empty_updates.shape == (0,) and empty_rows.shape[0] == 0


# -- Batcher --------------------------------------------------------------------------------


@pytest.mark.parametrize("method", METHODS)
def test_verdicts_on_arrival(method: str) -> None:
    b = Batcher(batch_size=4, max_staleness=3, method=method)
    assert b.add(res(0), 10) is Verdict.STALE_DROPPED  # staleness 10 > 3
    assert b.add(res(11), 10) is Verdict.FUTURE_REJECTED
    assert b.add(res(11, seed=None), 10) is Verdict.FUTURE_REJECTED
    assert b.add(res(9, seed=None), 10) is Verdict.EVALUATION
    assert b.add(res(10), 10) is Verdict.ACCEPTED
    delayed = b.add(res(7), 10)  # staleness 3: inside the window
    assert delayed is (Verdict.ACCEPTED if method == "dfd" else Verdict.DISCARDED)
    assert b.add(res(6), 10) is Verdict.STALE_DROPPED


def test_budget_counts_every_spent_episode_but_evaluations_and_futures() -> None:
    b = Batcher(batch_size=2, max_staleness=2, method="fd")
    b.add(res(5, length=1), 5)  # accepted
    b.add(res(4, length=10), 5)  # discarded
    b.add(res(1, length=100), 5)  # stale
    b.add(res(5, seed=None, length=1000), 5)  # evaluation
    b.add(res(6, length=10000), 5)  # future
    assert b.budget_timesteps == 111
    assert b.timesteps[Verdict.EVALUATION] == 1000
    assert b.timesteps[Verdict.FUTURE_REJECTED] == 10000
    assert b.discarded_total == 2
    counters = b.counters()
    assert counters["accepted"] == 1 and counters["discarded_timesteps"] == 10
    assert BUDGET_VERDICTS == {
        Verdict.ACCEPTED,
        Verdict.DISCARDED,
        Verdict.STALE_DROPPED,
        Verdict.OVERFLOW_DROPPED,
    }


def test_take_returns_exactly_n_in_arrival_order_and_keeps_the_rest() -> None:
    b = Batcher(batch_size=3, max_staleness=5)
    arrivals = [res(0, seed=i) for i in range(8)]
    for r in arrivals[:2]:
        b.add(r, 0)
    assert not b.ready()
    with pytest.raises(RuntimeError, match="not ready"):
        b.take(0)
    for r in arrivals[2:]:
        b.add(r, 0)
    assert b.ready()
    assert b.take(0) == arrivals[:3]
    assert b.pending_results() == arrivals[3:]
    assert b.take(1) == arrivals[3:6]
    assert b.pending_results() == arrivals[6:]
    assert not b.ready()
    assert b.batches == 2 and b.taken == 6


def test_pending_results_leave_when_the_window_moves() -> None:
    b = Batcher(batch_size=3, max_staleness=2, method="dfd")
    old = [res(0, seed=i, length=5) for i in range(2)]
    for r in old:
        b.add(r, 0)
    b.add(res(2, seed=10), 2)  # θ_0 still in the window (staleness 2)
    assert len(b.pending_results()) == 3
    b.add(res(3, seed=11), 3)  # θ_0 leaves: both old results are dropped
    assert b.pending_results() == [res(2, seed=10), res(3, seed=11)]
    assert b.counts[Verdict.STALE_DROPPED] == 2
    assert b.counts[Verdict.ACCEPTED] == 2
    assert b.timesteps[Verdict.STALE_DROPPED] == 10
    assert not b.ready()


@pytest.mark.parametrize("method", ["fd", "es"])
def test_pending_results_become_discarded_for_fd_and_es(method: str) -> None:
    b = Batcher(batch_size=2, max_staleness=5, method=method)
    for i in range(3):
        b.add(res(0, seed=i), 0)
    assert b.take(0) == [res(0, seed=0), res(0, seed=1)]
    b.add(res(1, seed=7), 1)
    assert b.pending_results() == [res(1, seed=7)]  # the leftover of update 0 is discarded
    assert b.counts[Verdict.DISCARDED] == 1
    assert b.budget_timesteps == 40


def test_overflow_drops_the_oldest_and_counts_them() -> None:
    b = Batcher(batch_size=2, max_staleness=5, max_pending=4)
    for i in range(7):
        b.add(res(0, seed=i, length=3), 0)
    assert b.pending_results() == [res(0, seed=i, length=3) for i in range(3, 7)]
    assert b.counts[Verdict.OVERFLOW_DROPPED] == 3
    assert b.counts[Verdict.ACCEPTED] == 4
    assert b.budget_timesteps == 21
    assert Batcher(batch_size=5).max_pending == 64 * 5


def test_current_update_cannot_go_back() -> None:
    b = Batcher(batch_size=2)
    b.add(res(3), 3)
    with pytest.raises(ValueError, match="went back"):
        b.add(res(2), 2)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"batch_size": 0},
        {"batch_size": 4, "max_staleness": -1},
        {"batch_size": 4, "method": "ppo"},
        {"batch_size": 4, "max_pending": 3},
    ],
)
def test_bad_batcher_options(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        Batcher(**kwargs)


def test_restore_continues_exactly() -> None:
    rng = np.random.default_rng(1)
    updates, currents = rng.integers(0, 4, 40), np.sort(rng.integers(0, 5, 40))
    stream = [
        (res(int(u), seed=i, length=int(rng.integers(1, 50))), int(cur))
        for i, (u, cur) in enumerate(zip(updates, currents, strict=True))
        if u <= cur
    ]
    half = len(stream) // 2

    def drive(b: Batcher, part) -> list[list[Result]]:
        batches = []
        for r, cur in part:
            b.add(r, cur)
            if b.ready():
                batches.append(b.take(cur))
        return batches

    a = Batcher(batch_size=3, max_staleness=2)
    drive(a, stream[:half])
    b = Batcher(batch_size=3, max_staleness=2)
    b.restore(a.pending_results(), a.counters(), a.budget_timesteps)
    assert b.counters() == a.counters()
    assert drive(b, stream[half:]) == drive(a, stream[half:])
    assert b.counters() == a.counters()


def test_restore_rejects_inconsistent_checkpoints() -> None:
    b = Batcher(batch_size=2)
    with pytest.raises(ValueError, match="evaluation"):
        b.restore([res(0, seed=None)])
    with pytest.raises(ValueError, match="unknown"):
        b.restore([], {"batcher_accepted": 3})
    with pytest.raises(ValueError, match="disagrees"):
        b.restore([], {"accepted": 1, "accepted_timesteps": 5}, timesteps=6)


@settings(max_examples=60, deadline=None)
@given(
    method=st.sampled_from(PER_RESULT_METHODS),
    batch_size=st.integers(1, 5),
    max_staleness=st.integers(0, 3),
    events=st.lists(
        st.tuples(
            st.integers(0, 2),  # how far the current update advances before this arrival
            st.integers(-1, 5),  # staleness of the arrival (−1: a future update)
            st.booleans(),  # evaluation record
            st.integers(1, 9),  # length
            st.booleans(),  # try to take a batch after it
        ),
        max_size=60,
    ),
)
def test_accounting_invariants(method, batch_size, max_staleness, events) -> None:
    """Every result is counted once; batches hold exactly N usable results in arrival order;
    pending stays bounded; the budget is the timesteps of every non-evaluation, non-future
    arrival."""
    b = Batcher(batch_size, max_staleness, method, max_pending=2 * batch_size)
    current, arrival, spent = 0, [], 0
    order: dict[Result, int] = {}
    for i, (advance, staleness, is_eval, length, take) in enumerate(events):
        current += advance
        r = Result(float(i), None if is_eval else i, length, max(0, current - staleness))
        order[r] = i
        verdict = b.add(r, current)
        arrival.append(r)
        if r.update <= current and not is_eval:
            spent += length
        assert verdict is not Verdict.OVERFLOW_DROPPED
        assert len(b.pending_results()) <= b.max_pending
        if take and b.ready():
            batch = b.take(current)
            assert len(batch) == batch_size
            positions = [order[x] for x in batch]
            assert positions == sorted(positions)
            for x in batch:
                assert x.seed is not None
                assert 0 <= current - x.update <= max_staleness
                assert method == "dfd" or x.update == current
    assert sum(b.counts.values()) == len(arrival)
    assert b.budget_timesteps == spent
    assert sum(b.timesteps.values()) == sum(r.length for r in arrival)
    assert b.counts[Verdict.ACCEPTED] == b.taken + len(b.pending_results())


def test_default_window_is_documented() -> None:
    import dfd.learner.batcher as batcher
    from dfd.learner.options import LearnerOptions

    assert f"DEFAULT_MAX_STALENESS = {DEFAULT_MAX_STALENESS}." in (batcher.__doc__ or "")
    assert LearnerOptions().max_staleness == DEFAULT_MAX_STALENESS
    assert ThetaWindow().max_staleness == Batcher(1).max_staleness == DEFAULT_MAX_STALENESS


# -- EvalTracker ----------------------------------------------------------------------------


def test_eval_tracker_reports_complete_updates_once() -> None:
    t = EvalTracker()
    for u, reward in [(3, 1.0), (3, 2.0), (4, 5.0), (3, 3.0), (5, 7.0)]:
        t.add(res(u, seed=None, reward=reward))
    assert t.episodes(3) == 3 and t.updates() == [3, 4, 5]
    assert t.pop_complete(3, current_update=5) == [(3, [1.0, 2.0, 3.0])]
    assert t.add(res(3, seed=None)) == 0 and t.late == 1
    assert t.pop_complete(3, current_update=5) == []
    # update 4 is abandoned once it is older than max_age: reported with what it has
    assert t.pop_complete(3, current_update=25, max_age=20) == [(4, [5.0])]
    assert t.updates() == [5]


def test_eval_tracker_waits_for_every_episode_asked_for() -> None:
    t = EvalTracker(max_episodes=16)
    t.expect(2, 12)  # 4 worker processes with a quota of 3 for --eval-episodes 10
    t.expect(2, 8)  # a smaller figure later (fewer workers) does not lower it
    assert t.expected(2) == 12
    for i in range(10):  # the first back are the short episodes
        t.add(res(2, seed=None, reward=float(i)))
    assert t.pop_complete(10, current_update=3) == []
    t.add(res(2, seed=None, reward=100.0))
    t.add(res(2, seed=None, reward=200.0))
    assert t.pop_complete(10, current_update=3) == [(2, [*map(float, range(10)), 100.0, 200.0])]
    assert t.expected(2) is None
    t.expect(2, 12)  # a closed update is not reopened
    assert t.expected(2) is None
    t.expect(5, 40)  # capped at what is kept per update
    assert t.expected(5) == 16
    # an evaluation that never completes is still reported once it is older than max_age
    t.add(res(5, seed=None, reward=1.0))
    assert t.pop_complete(10, current_update=5 + 21, max_age=20) == [(5, [1.0])]


def test_eval_tracker_is_bounded() -> None:
    t = EvalTracker(max_updates=2, max_episodes=2)
    for _ in range(3):
        t.add(res(0, seed=None))
    assert t.episodes(0) == 2 and t.dropped == 1
    t.add(res(1, seed=None))
    t.add(res(2, seed=None))  # a third update pushes out update 0 and its 2 returns
    assert t.updates() == [1, 2] and t.dropped == 3
    assert t.add(res(0, seed=None)) == 0
    with pytest.raises(ValueError, match="evaluation"):
        t.add(res(1, seed=4))


def test_ready_accounts_for_results_leaving_the_window():
    """A backlog drained over consecutive updates: ready(u) must not promise stale results."""
    b = Batcher(batch_size=2, max_staleness=1, method="dfd")
    for i in range(6):
        b.add(Result(float(i), i, 10, 0), current_update=0)
    assert b.ready(0)
    assert len(b.take(0)) == 2
    assert b.ready(1) and len(b.take(1)) == 2
    # at update 2 the remaining results (from update 0) are two updates old: out of the window
    assert not b.ready(2)
    assert b.counts[Verdict.STALE_DROPPED] == 2


# -- the columnar pending store against a one-result-at-a-time reference -------------------------


class ReferenceBatcher:
    """The batch rule one Result at a time, as plainly as it can be written."""

    def __init__(self, batch_size: int, max_staleness: int, method: str, max_pending: int):
        self.n, self.max_staleness, self.method, self.max_pending = (
            batch_size,
            max_staleness,
            method,
            max_pending,
        )
        self.pending: list[Result] = []
        self.current = 0
        self.counts = dict.fromkeys(Verdict, 0)
        self.timesteps = dict.fromkeys(Verdict, 0)

    def fate(self, r: Result) -> Verdict:
        staleness = self.current - r.update
        if staleness > self.max_staleness:
            return Verdict.STALE_DROPPED
        if staleness > 0 and self.method != "dfd":
            return Verdict.DISCARDED
        return Verdict.ACCEPTED

    def count(self, r: Result, v: Verdict, sign: int = 1) -> None:
        self.counts[v] += sign
        self.timesteps[v] += sign * r.length

    def advance(self, current: int) -> None:
        self.current = current
        kept = []
        for r in self.pending:
            v = self.fate(r)
            if v is Verdict.ACCEPTED:
                kept.append(r)
            else:
                self.count(r, Verdict.ACCEPTED, -1)
                self.count(r, v)
        self.pending = kept

    def add(self, r: Result, current: int) -> Verdict:
        self.advance(current)
        if r.update > current:
            v = Verdict.FUTURE_REJECTED
        elif r.seed is None:
            v = Verdict.EVALUATION
        else:
            v = self.fate(r)
        self.count(r, v)
        if v is Verdict.ACCEPTED:
            self.pending.append(r)
        while len(self.pending) > self.max_pending:
            old = self.pending.pop(0)
            self.count(old, Verdict.ACCEPTED, -1)
            self.count(old, Verdict.OVERFLOW_DROPPED)
        return v

    def take(self, current: int) -> list[Result] | None:
        self.advance(current)
        if len(self.pending) < self.n:
            return None
        batch, self.pending = self.pending[: self.n], self.pending[self.n :]
        return batch


@pytest.mark.parametrize("method", PER_RESULT_METHODS)
@settings(max_examples=60, deadline=None)
@given(
    batch_size=st.integers(1, 5),
    max_staleness=st.integers(0, 4),
    messages=st.lists(
        st.tuples(
            st.integers(0, 2),  # how far the current update advances before this message
            st.lists(
                st.tuples(st.integers(-1, 6), st.booleans(), st.integers(1, 2**40)),
                min_size=1,
                max_size=12,
            ),  # (staleness, evaluation, length) of each record
            st.integers(0, 3),  # batches to try to take after it
        ),
        max_size=25,
    ),
)
def test_columns_match_one_result_at_a_time(method, batch_size, max_staleness, messages) -> None:
    """Whole messages through add_columns, and their records through add one by one, give the
    verdicts, counters, batches and pending results of the reference."""
    max_pending = 3 * batch_size
    b = Batcher(batch_size, max_staleness, method, max_pending=max_pending)
    one = Batcher(batch_size, max_staleness, method, max_pending=max_pending)  # `add` each
    ref = ReferenceBatcher(batch_size, max_staleness, method, max_pending)
    current, i = 0, 0
    for advance, records, takes in messages:
        current += advance
        rs = []
        for staleness, is_eval, length in records:
            rs.append(
                Result(float(i) / 3, None if is_eval else i, length, max(0, current - staleness))
            )
            i += 1
        codes = b.add_columns(ResultColumns.from_results(rs), current)
        want = [ref.add(r, current) for r in rs]
        assert [VERDICTS[c] for c in codes] == want == [one.add(r, current) for r in rs]
        for _ in range(takes):
            want = ref.take(current)
            assert b.ready(current) == one.ready(current) == (want is not None)
            if want is not None:
                assert b.take(current) == one.take(current) == want
        assert b.counts == one.counts == ref.counts
        assert b.timesteps == one.timesteps == ref.timesteps
        assert b.pending_results() == one.pending_results() == ref.pending
        assert list(b.pending_columns()) == ref.pending
    b.ready(current + 3)
    ref.advance(current + 3)
    assert b.counts == ref.counts and b.pending_results() == ref.pending
