"""The delayed-data study (--study-delay K --study-delayed-fraction P, the paper's Fig. 2).

Every batch after the warm-up is exactly round(P·N) results of θ_{u−K} held back at the learner
and the rest of θ_u; naturally delayed results are discarded and counted; the held ones are
chosen at random (deterministically for a seed); the hold survives a checkpoint. The expected
compositions are counted here from the batches' own update numbers.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from dfd.learner.batcher import VERDICTS, StudyBatcher, Verdict, study_rng
from dfd.learner.final_eval import study_score
from dfd.learner.options import LearnerOptions, OptionError
from dfd.learner.service import Learner
from dfd.learner.state import load_state, save_state
from dfd.protocol.records import Result, ResultColumns

DISCARDED = VERDICTS.index(Verdict.DISCARDED)


class Feed:
    """Synthetic arrivals with a unique seed each (its arrival number), so that a batch says
    which results it took."""

    def __init__(self, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)
        self.n = 0
        self.lengths: dict[int, int] = {}

    def results(self, update: int, k: int) -> ResultColumns:
        out = []
        for _ in range(k):
            length = int(self.rng.integers(1, 1000))
            self.lengths[self.n] = length
            out.append(Result(float(self.rng.normal()), self.n, length, update))
            self.n += 1
        return ResultColumns.from_results(out)


def drive(b: StudyBatcher, updates: int, *, late: int = 3, seed: int = 0) -> list[ResultColumns]:
    """`updates` batches; before each, naturally delayed results (of θ_{u−1}, θ_{u−2}) mixed
    in with current ones, in small messages as workers send them."""
    feed = Feed(seed)
    batches = []
    offered = 0
    for u in range(updates):
        while not b.ready(u):
            if u >= 1 and late:
                lag = 2 if u >= 2 and feed.n % 2 else 1
                code = b.add_columns(feed.results(u - lag, late), u)
                offered += late
                assert set(code.tolist()) == {DISCARDED}
            b.add_columns(feed.results(u, 3), u)
            offered += 3
        batches.append(b.take(u))
        # every result has exactly one fate, and the accepted ones are taken, pending or held
        counts = b.counts
        assert sum(counts.values()) == offered
        assert counts[Verdict.ACCEPTED] == b.taken + len(b.pending_results())
    return batches


def composition(batch: ResultColumns, u: int) -> Counter[int]:
    """How far behind θ_u each result of the batch is: staleness → count."""
    return Counter((u - batch.update_n).tolist())


@pytest.mark.parametrize(
    ("k", "p"),
    [(1, 0.0), (1, 0.25), (1, 1.0), (2, 0.5), (4, 0.0), (8, 0.75), (8, 1.0)],
)
def test_every_batch_after_the_warm_up_is_exactly_nd_of_u_minus_k(k: int, p: float) -> None:
    n = 8
    b = StudyBatcher(n, k, p, max_staleness=10, rng=study_rng(1))
    n_d = round(p * n)
    batches = drive(b, 40)
    for u, batch in enumerate(batches):
        assert len(batch) == n
        if u < k:  # warm-up: all current
            assert composition(batch, u) == {0: n}, u
        else:
            want = {k: n_d, 0: n - n_d} if 0 < n_d < n else {k if n_d else 0: n}
            assert composition(batch, u) == want, u
    assert b.counts[Verdict.DISCARDED] > 0 and b.counts[Verdict.STALE_DROPPED] == 0


def test_the_warm_up_waits_for_n_plus_nd_and_holds_nd_of_them() -> None:
    b = StudyBatcher(8, 3, 0.5, rng=study_rng(0))
    feed = Feed()
    b.add_columns(feed.results(0, 11), 0)
    assert not b.ready(0)  # N + n_d = 12 current results are needed before θ_{u−K} exists
    b.add_columns(feed.results(0, 2), 0)
    assert b.ready(0)
    batch = b.take(0)
    assert len(batch) == 8 and set(batch.update_n.tolist()) == {0}
    held = b.held()
    assert list(held) == [0] and len(held[0]) == 4
    # the 12 first arrivals were split between the batch and the hold; the 13th waits
    assert sorted([*batch.seed_n.tolist(), *held[0].seed_n.tolist()]) == list(range(12))
    assert [r.seed for r in b.pending_results()] == [*held[0].seed_n.tolist(), 12]


def test_held_results_are_chosen_at_random_not_the_first_arrivals() -> None:
    n, k, p = 40, 2, 0.5
    n_d = round(p * n)
    b = StudyBatcher(n, k, p, rng=study_rng(7))
    feed = Feed()
    ranks = []
    for u in range(60):
        while not b.ready(u):
            b.add_columns(feed.results(u, 5), u)
        batch = b.take(u)
        held = b.held()[u].seed_n.tolist()
        # the results of θ_u this update took, in arrival order: the batch's current ones and
        # those held for u + K
        taken = sorted([*batch.seed_n[batch.update_n == u].tolist(), *held])
        assert len(taken) == (n + n_d if u < k else n)
        assert set(held) != set(taken[:n_d])
        if u >= k:
            ranks += [taken.index(s) for s in held]
    # a held result's arrival rank among the N taken is uniform over 0 .. N − 1 (mean 19.5;
    # the first arrivals would give 9.5)
    assert abs(float(np.mean(ranks)) - (n - 1) / 2) < 2.0


def test_the_choice_is_deterministic_for_a_seed_and_differs_between_seeds() -> None:
    def seeds(run_seed: int) -> list[list[int]]:
        b = StudyBatcher(10, 2, 0.3, rng=study_rng(run_seed))
        return [batch.seed_n.tolist() for batch in drive(b, 20)]

    assert seeds(124) == seeds(124)
    assert seeds(124) != seeds(125)


def test_naturally_delayed_results_are_discarded_on_arrival_and_while_they_wait() -> None:
    b = StudyBatcher(4, 1, 0.5, rng=study_rng(0))
    feed = Feed()
    b.add_columns(feed.results(0, 6), 0)
    b.take(0)  # warm-up: N + n_d = 6 taken, 4 in the batch and 2 held
    b.add_columns(feed.results(0, 3), 0)  # arrive while θ_1 is being made: pending
    assert b.add(Result(1.0, 99, 7, 0), 1) is Verdict.DISCARDED  # late on arrival
    # the three pending ones left when the batcher moved to update 1
    assert b.counts[Verdict.DISCARDED] == 4
    assert b.timesteps[Verdict.DISCARDED] == 7 + sum(feed.lengths[s] for s in (6, 7, 8))
    assert len(b.held()[0]) == 2 and len(b.pending_results()) == 2  # the hold stays
    # held results count in the budget from their arrival (accepted), not when they are used
    assert b.budget_timesteps == sum(feed.lengths.values()) + 7


def test_study_score_is_the_mean_of_the_last_50_evaluated_updates() -> None:
    evals = [(u, float(u)) for u in range(120)] + [(119, 1000.0)]  # θ_119 again: latest wins
    mean, count = study_score(evals)
    assert count == 50 and mean == pytest.approx((sum(range(70, 119)) + 1000.0) / 50)
    assert study_score([(3, 2.0), (1, 4.0)]) == (3.0, 2)
    assert study_score([]) == (None, 0)


# ------------------------------------------------------------------------------ the learner


def study_opts(**kw) -> LearnerOptions:
    base = {
        "env": "InvertedPendulum-v5",
        "run_id": "study",
        "noise_size": 2**16,
        "hidden": (4,),
        "batch_size": 8,
        "study_delay": 2,
        "study_delayed_fraction": 0.5,
        "eval_every": 1,
        "seed": 3,
    }
    base.update(kw)
    return LearnerOptions(**base).validate()


class LearnerFeed:
    """Results a worker could send a Learner: valid noise offsets, lengths within the env's."""

    def __init__(self, learner: Learner, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)
        self.d = learner.spec.num_params
        self.noise = learner.noise

    def results(self, update: int, k: int) -> list[Result]:
        return [
            Result(
                float(self.rng.normal()),
                self.noise.sample_offset(self.rng, self.d),
                int(self.rng.integers(1, 1000)),
                update,
            )
            for _ in range(k)
        ]


def run_updates(learner: Learner, feed: LearnerFeed, updates: int) -> list[dict]:
    rows = []
    for _ in range(updates):
        while not learner.ready():
            u = learner.update
            learner.ingest_records("w", feed.results(u, 3))
            if u:
                learner.ingest_records("w", feed.results(u - 1, 1))  # naturally delayed
        rows.append(learner.step())
    return rows


def test_a_learners_metrics_show_the_composition() -> None:
    learner = Learner.create(study_opts(), 4, 1, 1000)
    rows = run_updates(learner, LearnerFeed(learner), 12)
    for u, row in enumerate(rows):
        want = (0, 0.0, 0.0) if u < 2 else (4, 0.5, 2 * 0.5)
        assert (row["delayed_count"], row["delayed_fraction"], row["mean_staleness"]) == want
        assert row["batch_size"] == 8
    summary = learner.summary(1.0, "budget")
    assert summary["study_delay"] == 2 and summary["study_delayed_fraction"] == 0.5
    assert summary["study_score"] is None and summary["study_score_count"] == 0
    assert summary["discarded"] == learner.batcher.counts[Verdict.DISCARDED] > 0


def test_a_checkpoint_keeps_the_hold_and_the_resumed_run_is_the_same(tmp_path: Path) -> None:
    opts = study_opts(study_delay=3)
    learner = Learner.create(opts, 4, 1, 1000)
    feed = LearnerFeed(learner)
    run_updates(learner, feed, 7)
    # Right after update 6 the batcher is still at 6: results of θ_6 that came after its batch
    # are pending until the batcher moves to 7. A checkpoint moves it first, so that every
    # saved result of an older θ is a held one.
    learner.batcher.add_columns(ResultColumns.from_results(feed.results(6, 2)), 6)
    discarded = learner.batcher.counts[Verdict.DISCARDED]
    early = learner.to_state(5.0)
    assert learner.batcher.counts[Verdict.DISCARDED] >= discarded + 2
    assert early.counters["batcher_discarded"] == learner.batcher.counts[Verdict.DISCARDED]
    assert sorted(Counter(early.pending.update_n.tolist()).items()) == [(4, 4), (5, 4), (6, 4)]
    # and now with results of θ_7 pending too
    learner.ingest_records("w", feed.results(learner.update, 2))
    before = learner.batcher.held()
    assert sorted(before) == [4, 5, 6] and all(len(v) == 4 for v in before.values())
    save_state(tmp_path / "c.npz", learner.to_state(10.0))
    state = load_state(tmp_path / "c.npz")
    resumed = Learner.restore(opts, state, 4, 1, 1000)
    after = resumed.batcher.held()
    assert sorted(after) == sorted(before)
    for j in before:
        assert after[j] == before[j] and after[j].update_n.tolist() == [j] * 4
    assert resumed.batcher.pending_results() == learner.batcher.pending_results()
    assert resumed.batcher.counters() == learner.batcher.counters()
    # the same arrivals give the same batches and θ: the study's random stream resumed too
    rows_a = run_updates(learner, LearnerFeed(learner, seed=9), 6)
    rows_b = run_updates(resumed, LearnerFeed(resumed, seed=9), 6)
    assert rows_a == rows_b
    assert np.array_equal(learner.theta, resumed.theta)


def test_a_checkpoint_of_another_study_is_refused(tmp_path: Path) -> None:
    learner = Learner.create(study_opts(), 4, 1, 1000)
    run_updates(learner, LearnerFeed(learner), 5)
    state = learner.to_state(1.0)
    with pytest.raises(ValueError, match="the checkpoint holds results of updates"):
        Learner.restore(study_opts(study_delay=4), state, 4, 1, 1000)


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"method": "fd"}, "--study-delay needs --method dfd, not fd"),
        ({"batch_size": "auto"}, "--study-delay needs a numeric --batch-size"),
        ({"study_delay": 9, "max_staleness": 8}, "--study-delay 9 must be at most --max-staleness"),
        ({"batch_order": "newest"}, "--study-delay needs --batch-order arrival, not newest"),
        ({"study_delayed_fraction": 1.5}, "--study-delayed-fraction must be between 0 and 1"),
        ({"study_delayed_fraction": -0.1}, "--study-delayed-fraction must be between 0 and 1"),
        ({"study_delay": 0, "study_delayed_fraction": 0.5}, "needs --study-delay K"),
        ({"study_delay": -1}, "--study-delay must be a whole number of updates >= 0"),
    ],
)
def test_study_options_are_checked(kw: dict, message: str) -> None:
    with pytest.raises(OptionError, match=message):
        study_opts(**kw)


def test_valid_study_options_pass_and_the_default_is_off() -> None:
    assert not LearnerOptions().validate().study
    assert study_opts(study_delay=8, study_delayed_fraction=1.0).study
    assert study_opts(study_delay=1, study_delayed_fraction=0.0).study
