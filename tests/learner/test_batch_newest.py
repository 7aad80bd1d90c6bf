"""--batch-order newest: arrival order while the learner keeps up; once two batches or more are
pending (it has fallen behind), the newest N, so a backlog never makes every result stale."""

from __future__ import annotations

import pytest

from dfd.learner.batcher import BEHIND_BATCHES, Batcher
from dfd.learner.options import LearnerOptions, OptionError
from dfd.learner.service import Learner
from dfd.learner.state import load_state, save_state
from dfd.protocol.records import Result, ResultColumns


def cols(*updates: int, first_seed: int = 0) -> ResultColumns:
    return ResultColumns.from_results(
        [Result(float(i), first_seed + i, 10, u) for i, u in enumerate(updates)]
    )


def test_below_two_batches_pending_it_is_arrival_order() -> None:
    a, n = Batcher(3), Batcher(3, order="newest")
    for b in (a, n):
        b.add_columns(cols(0, 0, 0, 0, 0), 0)  # five pending: fewer than 2 × 3
    assert list(n.take(0).seed_n) == list(a.take(0).seed_n) == [0, 1, 2]
    assert n.newest_batches == 0
    assert [r.seed for r in n.pending_results()] == [3, 4]


def test_behind_it_takes_the_newest_n_in_arrival_order_and_the_older_wait() -> None:
    b = Batcher(3, order="newest")
    b.add_columns(cols(0, 0, 1, 1, 2, 2, 2), 2)  # seven pending >= 2 × 3
    batch = b.take(2)
    assert list(batch.seed_n) == [4, 5, 6] and list(batch.update_n) == [2, 2, 2]
    assert b.newest_batches == 1
    assert [r.seed for r in b.pending_results()] == [0, 1, 2, 3]  # kept, not dropped
    assert b.counters()["newest_batches"] == 1
    # four left (< 6): the next batch is the oldest three again, and nothing was lost
    assert list(b.take(2).seed_n) == [0, 1, 2]
    assert b.newest_batches == 1
    c = b.counts
    assert b.taken == 6 and len(b.pending_results()) == 1 and sum(c.values()) == 7


def test_exactly_two_batches_pending_counts_as_behind() -> None:
    b = Batcher(4, order="newest")
    b.add_columns(cols(*[0] * (BEHIND_BATCHES * 4)), 0)
    assert list(b.take(0).seed_n) == [4, 5, 6, 7]


def test_the_older_results_still_leave_by_the_window_and_are_counted() -> None:
    b = Batcher(2, max_staleness=1, order="newest")
    b.add_columns(cols(0, 0, 0, 0, 0), 0)
    assert list(b.take(0).seed_n) == [3, 4]
    assert not b.ready(2)  # θ_0 left the window: the three older ones are stale, counted
    assert b.counters()["stale_dropped"] == 3 and len(b.pending_results()) == 0


def test_counter_survives_a_checkpoint(tmp_path) -> None:
    opts = LearnerOptions(
        env="InvertedPendulum-v5",
        run_id="newest",
        noise_size=2**16,
        hidden=(4,),
        batch_size=4,
        batch_order="newest",
    ).validate()
    lr = Learner.create(opts, 4, 1, 1000)
    lr.ingest_records(None, cols(*[0] * 9, first_seed=100), 0.0)
    lr.step()
    assert lr.batcher.newest_batches == 1
    assert lr.summary(1.0, "test")["newest_batches"] == 1
    assert lr.summary(1.0, "test")["batch_order"] == "newest"
    save_state(tmp_path / "c.npz", lr.to_state(1.0))
    state = load_state(tmp_path / "c.npz")
    assert state.counters["batcher_newest_batches"] == 1


def test_newest_is_for_dfd_fd_and_es_not_ars() -> None:
    for method in ("dfd", "fd", "es"):
        LearnerOptions(env="Hopper-v5", method=method, batch_order="newest").validate()
    with pytest.raises(OptionError, match="newest does not apply to --method ars"):
        LearnerOptions(env="Hopper-v5", method="ars", batch_order="newest").validate()
    with pytest.raises(ValueError, match="ars"):
        Batcher(4, method="ars", order="newest")
