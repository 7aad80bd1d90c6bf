"""Batches in episode-start order (--batch-order start): each θ's results are used together,
once every worker has moved past that θ."""

from __future__ import annotations

import numpy as np
import pytest

from dfd.learner.batcher import Batcher
from dfd.learner.options import LearnerOptions, OptionError
from dfd.learner.service import STATUS_FRESH_S, Learner
from dfd.protocol.records import Result, ResultColumns
from dfd.protocol.status import WorkerStatus, encode_status


def res(update: int, seed: int | None = 0, length: int = 10) -> Result:
    return Result(reward=float(seed or 0), seed=seed, length=length, update=update)


def cols(*updates: int, first_seed: int = 0) -> ResultColumns:
    return ResultColumns.from_results([res(u, seed=first_seed + i) for i, u in enumerate(updates)])


# ------------------------------------------------------------------------------ the batcher


def test_before_any_theta_is_closed_batches_are_in_arrival_order() -> None:
    b = Batcher(3, order="start")
    b.add_columns(cols(0, 0, 0, 0), 0)
    assert b.ready(0) and b.closed == -1
    assert list(b.take(0).seed_n) == [0, 1, 2] and len(b.pending_results()) == 1


def test_a_closed_theta_is_taken_whole_whatever_n_and_newer_results_wait() -> None:
    b = Batcher(3, order="start")
    b.add_columns(cols(0, 1, 0, 2, 1, 0, 1), 2)
    assert b.ready(2)  # seven pending, but nothing closed yet: arrival order would do
    b.close_through(0)
    assert b.released() == 3
    batch = b.take(2)
    assert list(batch.update_n) == [0, 0, 0] and list(batch.seed_n) == [0, 2, 5]
    assert [r.update for r in b.pending_results()] == [1, 2, 1, 1]
    assert not b.ready(2)  # θ_1 is not closed: its results wait, even four of them
    b.close_through(1)
    assert list(b.take(2).update_n) == [1, 1, 1]  # a batch of three θ_1 results, N or not
    b.close_through(0)  # never goes back
    assert b.closed == 1


def test_close_through_is_ignored_in_arrival_order() -> None:
    b = Batcher(2)
    b.add_columns(cols(0, 1, 0), 1)
    b.close_through(0)
    assert b.closed == -1 and list(b.take(1).seed_n) == [0, 1]


def test_start_order_needs_dfd() -> None:
    with pytest.raises(ValueError, match="dfd"):
        Batcher(4, method="fd", order="start")
    with pytest.raises(ValueError, match="order"):
        Batcher(4, order="finish")
    with pytest.raises(OptionError, match="--batch-order start needs --method dfd"):
        LearnerOptions(env="Hopper-v5", method="es", batch_order="start").validate()
    with pytest.raises(OptionError, match="--batch-order must be auto or one of"):
        LearnerOptions(env="Hopper-v5", batch_order="sorted").validate()


# ------------------------------------------------------------------------------ the learner


def make_learner(order: str = "start") -> Learner:
    opts = LearnerOptions(
        env="InvertedPendulum-v5",
        run_id="order",
        noise_size=2**16,
        hidden=(4,),
        batch_size=4,
        batch_order=order,
    ).validate()
    return Learner.create(opts, 4, 1, 1000)


def status(learner: Learner, worker: str, envs: int, now: float) -> None:
    s = WorkerStatus(busy=1.0, env_steps=0, rss=0, envs=envs, episodes=0)
    learner.ingest_status(f"dfd/order/status/{worker}", encode_status(s), now)


def step_to(learner: Learner, update: int) -> None:
    while learner.update < update:
        learner.ingest_records(None, cols(*[learner.update] * 4, first_seed=100), 0.0)
        learner.step()


def test_a_theta_closes_when_every_one_env_worker_has_reported_a_newer_one() -> None:
    lr = make_learner()
    step_to(lr, 2)
    lr.ingest_records("a", cols(1, first_seed=1), 1.0)
    lr.ingest_records("b", cols(0, 1, first_seed=2), 1.0)
    assert lr.batcher.closed == 0  # both have reported θ_1: no θ_0 episode of theirs runs
    lr.ingest_records("a", cols(2, first_seed=4), 1.0)
    assert lr.batcher.closed == 0  # b may still run a θ_1 episode
    lr.ingest_records("b", cols(1, 2, first_seed=5), 1.0)
    assert lr.batcher.closed == 1
    batch = lr.batcher.take(lr.update)  # every pending result of θ_0 and θ_1, none of θ_2
    assert batch.update_n.tolist() == [1, 0, 1, 1] and batch.seed_n.tolist() == [1, 2, 3, 5]
    assert [r.update for r in lr.batcher.pending_results()] == [2, 2]


def test_a_worker_with_k_envs_counts_its_oldest_of_the_last_k() -> None:
    lr = make_learner()
    status(lr, "a", envs=2, now=0.0)
    step_to(lr, 3)
    lr.ingest_records("dfd/order/results/0/a", cols(2, first_seed=1), 1.0)
    lr.ingest_records("dfd/order/results/0/a", cols(0, first_seed=2), 1.0)
    assert lr.batcher.closed == -1  # its last two are θ_2 and θ_0: a θ_0 episode was running
    lr.ingest_records("dfd/order/results/0/a", cols(2, first_seed=3), 1.0)
    assert lr.batcher.closed == -1  # last two θ_0, θ_2
    lr.ingest_records("dfd/order/results/0/a", cols(2, first_seed=4), 1.0)
    assert lr.batcher.closed == 1  # last two θ_2, θ_2: both envs have moved on


def test_a_worker_that_goes_quiet_is_waited_for_only_status_fresh_s() -> None:
    lr = make_learner()
    step_to(lr, 2)
    lr.ingest_records("a", cols(0, first_seed=1), 1.0)  # a runs a θ_0 episode, then leaves
    lr.ingest_records("b", cols(1, first_seed=2), 1.0)
    assert lr.batcher.closed == -1
    lr.ingest_records("b", cols(1, first_seed=3), 1.0 + STATUS_FRESH_S / 2)
    assert lr.batcher.closed == -1
    lr.ingest_records("b", cols(1, first_seed=4), 1.5 + STATUS_FRESH_S)
    assert lr.batcher.closed == 0


def test_evaluation_and_future_records() -> None:
    lr = make_learner()
    step_to(lr, 2)
    # an evaluation of θ_1 tells as much as a training result; a future update tells nothing
    lr.ingest_records("a", ResultColumns.from_results([res(1, seed=None)]), 1.0)
    lr.ingest_records("a", cols(7, first_seed=9), 1.0)
    assert lr.batcher.closed == 0
    assert lr.rejected["future_update"] == 1


def test_arrival_order_learner_does_not_track() -> None:
    lr = make_learner("arrival")
    step_to(lr, 2)
    lr.ingest_records("a", cols(1, first_seed=1), 1.0)
    assert lr.batcher.closed == -1 and not lr._bound


def test_one_env_workers_never_send_a_result_of_a_closed_theta() -> None:
    """Six one-env workers with random episode lengths, each episode started on the newest θ:
    once a θ is closed no result of it arrives any more, so each of its results enters the
    same batch, and none is used twice or lost."""
    rng = np.random.default_rng(3)
    lr = make_learner()
    taken: list[ResultColumns] = []
    take = lr.batcher.take

    def spy(current_update: int) -> ResultColumns:
        taken.append(take(current_update))
        return taken[-1]

    lr.batcher.take = spy  # type: ignore[method-assign]
    events = [(float(rng.exponential(1.0)), w, 0) for w in range(6)]  # (finish, worker, θ)
    seed = 0
    for _ in range(3000):
        events.sort()
        t, w, update = events.pop(0)
        assert update > lr.batcher.closed  # never a straggler of a closed θ
        lr.ingest_records(f"dfd/order/results/0/w{w}", cols(update, first_seed=seed), t * 1e-3)
        seed += 1
        while lr.ready() and lr.budget_left > 0:
            lr.step()
        events.append((t + float(rng.exponential(1.0)), w, lr.update))
    used = np.concatenate([b.seed_n for b in taken]).tolist()
    left = [r.seed for r in lr.batcher.pending_results()]
    assert sorted(used + left) == list(range(seed))
    whole = [b for b in taken if len(np.unique(b.update_n)) == 1]
    assert lr.update > 50 and len(whole) > 0.5 * len(taken)
