"""The study orders --batch-order split-length / split-random: of the oldest 2N results, one
half now and the other at the next update; by episode length, or at random."""

from __future__ import annotations

import numpy as np
import pytest

from dfd.learner.batcher import Batcher
from dfd.learner.options import LearnerOptions, OptionError
from dfd.protocol.records import Result, ResultColumns

LENGTHS = [50, 7, 300, 12, 90, 5, 41, 120, 33, 8]


def results(lengths: list[int], update: int = 0, first_seed: int = 0) -> ResultColumns:
    return ResultColumns.from_results(
        [Result(float(n), first_seed + i, n, update) for i, n in enumerate(lengths)]
    )


def test_split_length_gives_the_short_half_now_and_the_long_half_next() -> None:
    b = Batcher(5, order="split-length")
    b.add_columns(results(LENGTHS[:9]), 0)
    assert not b.ready(0)  # 9 < 2N: nothing yet, where arrival order would have a batch
    b.add_columns(results(LENGTHS[9:], first_seed=9), 0)
    assert b.ready(0)
    first = b.take(0)
    assert list(first.length_n) == sorted(LENGTHS)[:5]  # shortest first, in length order
    # the long half is due at the next update without any new result
    assert b.ready(1) and len(b.pending_results()) == 5
    second = b.take(1)
    assert list(second.length_n) == sorted(LENGTHS)[5:]
    assert sorted(first.seed_n.tolist() + second.seed_n.tolist()) == list(range(10))
    assert not b.ready(1) and b.taken == 10


def test_split_random_splits_the_same_results_without_regard_to_length() -> None:
    halves = []
    for _ in range(2):
        b = Batcher(5, order="split-random")
        b.add_columns(results(LENGTHS), 0)
        a = b.take(0)
        c = b.take(1)
        halves.append((a.seed_n.tolist(), c.seed_n.tolist()))
        assert sorted(a.seed_n.tolist() + c.seed_n.tolist()) == list(range(10))
    assert halves[0] == halves[1]  # deterministic
    # over many splits the first half is not the short one: mean lengths agree
    b = Batcher(5, order="split-random")
    short, long = [], []
    for k in range(200):
        b.add_columns(results(LENGTHS, update=k, first_seed=10 * k), k)
        short.append(b.take(k).length_n.mean())
        long.append(b.take(k).length_n.mean())
    by_length = np.mean(sorted(LENGTHS)[5:]) - np.mean(sorted(LENGTHS)[:5])  # 137 steps
    assert abs(np.mean(short) - np.mean(long)) < 15 < by_length


def test_new_results_wait_behind_the_held_half() -> None:
    b = Batcher(2, order="split-length")
    b.add_columns(results([9, 1, 8, 2]), 0)
    assert list(b.take(0).length_n) == [1, 2]
    b.add_columns(results([3, 4], first_seed=4), 1)
    assert list(b.take(1).length_n) == [8, 9]  # the held half, not the new short ones
    assert not b.ready(1)  # two pending: a split needs 2N again
    b.add_columns(results([5, 6], first_seed=6), 1)
    assert list(b.take(1).length_n) == [3, 4]


def test_split_orders_are_dfd_only() -> None:
    for order in ("split-length", "split-random"):
        with pytest.raises(ValueError, match="needs method dfd"):
            Batcher(4, method="fd", order=order)
        with pytest.raises(OptionError, match=f"--batch-order {order} needs --method dfd"):
            LearnerOptions(env="Hopper-v5", method="es", batch_order=order).validate()
        assert LearnerOptions(env="Hopper-v5", batch_order=order).validate().batch_order == order
