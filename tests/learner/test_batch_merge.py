"""--batch-order merge: arrival order while the learner keeps up; once two batches or more are
pending (it has fallen behind), one update takes every pending result, oldest first, up to
MERGE_MAX_BATCHES batches, so a backlog costs one update's fixed cost instead of one per batch."""

from __future__ import annotations

import json

import pytest

from dfd.lab.sim import CostModel, SimOptions, simulate
from dfd.learner.batcher import BEHIND_BATCHES, MERGE_MAX_BATCHES, Batcher
from dfd.learner.options import LearnerOptions, OptionError
from dfd.learner.service import Learner
from dfd.learner.state import load_state, save_state
from dfd.protocol.records import Result, ResultColumns


def cols(*updates: int, first_seed: int = 0) -> ResultColumns:
    return ResultColumns.from_results(
        [Result(float(i), first_seed + i, 10, u) for i, u in enumerate(updates)]
    )


def test_below_two_batches_pending_it_is_arrival_order() -> None:
    a, m = Batcher(3), Batcher(3, order="merge")
    for b in (a, m):
        b.add_columns(cols(0, 0, 0, 0, 0), 0)  # five pending: fewer than 2 × 3
    assert list(m.take(0).seed_n) == list(a.take(0).seed_n) == [0, 1, 2]
    assert m.merged_batches == 0
    assert [r.seed for r in m.pending_results()] == [3, 4]


def test_behind_it_takes_every_pending_result_in_arrival_order() -> None:
    b = Batcher(3, order="merge")
    b.add_columns(cols(0, 0, 1, 1, 2, 2, 2), 2)  # seven pending >= 2 × 3
    assert b.ready(2)
    batch = b.take(2)
    assert list(batch.seed_n) == list(range(7)) and list(batch.update_n) == [0, 0, 1, 1, 2, 2, 2]
    assert b.merged_batches == 1 and b.counters()["merged_batches"] == 1
    assert b.taken == 7 and not b.pending_results() and not b.ready(2)
    assert sum(b.counts.values()) == 7


def test_exactly_two_batches_pending_counts_as_behind() -> None:
    b = Batcher(4, order="merge")
    b.add_columns(cols(*[0] * (BEHIND_BATCHES * 4)), 0)
    assert len(b.take(0)) == BEHIND_BATCHES * 4


def test_a_larger_backlog_is_taken_oldest_first_in_capped_updates() -> None:
    n = 2
    b = Batcher(n, order="merge")
    total = MERGE_MAX_BATCHES * n + 3
    b.add_columns(cols(*[0] * total), 0)
    first = b.take(0)
    assert list(first.seed_n) == list(range(MERGE_MAX_BATCHES * n))  # the cap, oldest first
    rest = b.take(0)  # 3 left: one batch of n, arrival order again
    assert list(rest.seed_n) == [MERGE_MAX_BATCHES * n, MERGE_MAX_BATCHES * n + 1]
    assert b.merged_batches == 1 and len(b.pending_results()) == 1


def test_the_older_results_still_leave_by_the_window_and_are_counted() -> None:
    b = Batcher(2, max_staleness=1, order="merge")
    b.add_columns(cols(0, 0, 0, 1, 1), 1)
    b.take(1)  # all five, merged
    b.add_columns(cols(1, 1, 1, 1), 1)
    assert not b.ready(3)  # θ_1 left the window: the four pending are stale, counted
    assert b.counters()["stale_dropped"] == 4 and len(b.pending_results()) == 0


def test_the_update_and_the_summary_use_the_merged_batch(tmp_path) -> None:
    opts = LearnerOptions(
        env="InvertedPendulum-v5",
        run_id="merge",
        noise_size=2**16,
        hidden=(4,),
        batch_size=4,
        batch_order="merge",
    ).validate()
    lr = Learner.create(opts, 4, 1, 1000)
    lr.ingest_records(None, cols(*[0] * 9, first_seed=100), 0.0)
    fields = lr.step()
    assert fields["batch_size"] == 9 and lr.update == 1 and not lr.ready()
    summary = lr.summary(1.0, "test")
    assert summary["merged_batches"] == 1 and summary["batch_order"] == "merge"
    save_state(tmp_path / "c.npz", lr.to_state(1.0))
    assert load_state(tmp_path / "c.npz").counters["batcher_merged_batches"] == 1


def test_the_simulator_charges_an_update_for_the_results_it_used(tmp_path) -> None:
    """A merged update costs update_base_s + (its results) × update_per_result_s of virtual time:
    with a learner far slower than its workers, merging makes more of the budget per second."""
    cost = CostModel(
        step_s_by_k={1: 1e-4}, update_base_s=0.05, update_per_result_s=1e-3, latency_s=1e-3
    )

    def run(order: str) -> dict:
        lo = LearnerOptions(
            env="Hopper-v5", run_id=order, noise_size=2**16, hidden=(4,),
            batch_size=4, total_timesteps=20_000, eval_episodes=0, batch_order=order,
            run_dir=tmp_path / order, progress="log",
        ).validate()  # fmt: skip
        return simulate(SimOptions(learner=lo, workers=16, envs_per_worker=1, cost=cost))

    arrival, merged = run("arrival"), run("merge")
    assert merged["merged_batches"] > 0 and arrival["merged_batches"] == 0
    rows = [json.loads(x) for x in (tmp_path / "merge" / "metrics.jsonl").read_text().splitlines()]
    sizes = [r["batch_size"] for r in rows if "batch_size" in r]
    assert max(sizes) > 4 and all(4 <= s <= MERGE_MAX_BATCHES * 4 for s in sizes)
    # the learner is always behind here: each update starts when the last one is done, so the
    # virtual time between update rows is that update's own cost (rows round wall_s to 1 ms)
    upd = [r for r in rows if "batch_size" in r]
    gaps = [
        (b["wall_s"] - a["wall_s"], cost.update_s(b["batch_size"]))
        for a, b in zip(upd, upd[1:], strict=False)
    ]
    assert all(gap >= want - 1.5e-3 for gap, want in gaps)
    merged_gaps = [(g, w) for (g, w), r in zip(gaps, upd[1:], strict=True) if r["batch_size"] > 4]
    assert merged_gaps and sum(abs(g - w) <= 1.5e-3 for g, w in merged_gaps) >= len(merged_gaps) / 2
    assert merged["updates"] < arrival["updates"]
    assert merged["sim"]["virtual_s"] < arrival["sim"]["virtual_s"]


def test_merge_is_for_dfd_fd_and_es_not_ars() -> None:
    for method in ("dfd", "fd", "es"):
        LearnerOptions(env="Hopper-v5", method=method, batch_order="merge").validate()
    with pytest.raises(OptionError, match="merge does not apply to --method ars"):
        LearnerOptions(env="Hopper-v5", method="ars", batch_order="merge").validate()
    with pytest.raises(ValueError, match="ars"):
        Batcher(4, method="ars", order="merge")


@pytest.mark.parametrize(
    "kw, want",
    [
        ({}, "merge"),  # the defaults: dfd, --batch-size auto
        ({"batch_size": 40}, "arrival"),  # a number is the paper's learner
        ({"method": "fd"}, "arrival"),
        ({"method": "es"}, "arrival"),
        ({"method": "ars"}, "arrival"),
        ({"batch_order": "newest"}, "newest"),
        ({"batch_order": "arrival"}, "arrival"),
    ],
)
def test_what_auto_resolves_to(kw: dict, want: str) -> None:
    opts = LearnerOptions(env="Hopper-v5", **kw).validate()
    assert opts.resolved_batch_order == want


def test_the_default_learner_merges_a_backlog() -> None:
    """Under the defaults a learner two batches behind takes them in one update, and the summary
    names the order it used."""
    opts = LearnerOptions(
        env="InvertedPendulum-v5", run_id="auto", noise_size=2**16, hidden=(4,)
    ).validate()
    lr = Learner.create(opts, 4, 1, 1000)
    n = lr.batcher.batch_size
    lr.ingest_records(None, cols(*[0] * (BEHIND_BATCHES * n + 3), first_seed=100), 0.0)
    assert lr.step()["batch_size"] == BEHIND_BATCHES * n + 3
    assert lr.summary(1.0, "test")["batch_order"] == "merge"
    paper = LearnerOptions(
        env="InvertedPendulum-v5", run_id="n40", noise_size=2**16, hidden=(4,), batch_size=40
    ).validate()
    lr = Learner.create(paper, 4, 1, 1000)
    lr.ingest_records(None, cols(*[0] * 83, first_seed=100), 0.0)
    assert lr.step()["batch_size"] == 40
    assert lr.summary(1.0, "test")["batch_order"] == "arrival"


@pytest.mark.parametrize("order", ["merge", "newest"])
def test_behind_batches_sets_how_big_a_backlog_counts_as_behind(order: str) -> None:
    n = 3
    b = Batcher(n, order=order, behind_batches=4)
    b.add_columns(cols(*[0] * (4 * n - 1)), 0)  # one short of four batches: arrival order
    assert list(b.take(0).seed_n) == [0, 1, 2]
    assert b.merged_batches == b.newest_batches == 0
    b.add_columns(cols(*[0] * 4, first_seed=100), 0)  # 4 n pending now
    batch = b.take(0)
    if order == "merge":
        assert len(batch) == 4 * n and b.merged_batches == 1
    else:
        assert list(batch.seed_n) == [101, 102, 103] and b.newest_batches == 1


def test_the_learner_passes_behind_batches_to_its_batcher() -> None:
    opts = LearnerOptions(
        env="InvertedPendulum-v5", run_id="bb", noise_size=2**16, hidden=(4,), behind_batches=3
    ).validate()
    lr = Learner.create(opts, 4, 1, 1000)
    n = lr.batcher.batch_size
    lr.ingest_records(None, cols(*[0] * (2 * n + 1), first_seed=100), 0.0)
    assert lr.step()["batch_size"] == n  # two batches waiting are not "behind" at 3
    lr.ingest_records(None, cols(*[0] * (2 * n), first_seed=500), 0.0)
    assert lr.step()["batch_size"] == 3 * n + 1  # now 3 n + 1: merged


@pytest.mark.parametrize("bad", [0, -1, 2.5, True])
def test_behind_batches_must_be_a_whole_number_from_one(bad) -> None:
    with pytest.raises(OptionError, match="--behind-batches must be a whole number >= 1"):
        LearnerOptions(env="Hopper-v5", behind_batches=bad).validate()
    with pytest.raises(ValueError, match="behind_batches"):
        Batcher(4, order="merge", behind_batches=0)
