"""The final evaluation: mean over the final 1M timesteps, or the last 5% when that is more."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dfd.learner.final_eval import MIN_EVALS, final_eval, final_span
from dfd.learner.options import LearnerOptions
from dfd.learner.service import Learner, describe_final_eval, log_final_eval

M = 1_000_000


@pytest.mark.parametrize(
    ("timesteps", "span"),
    [
        (300_000, (0, 300_000)),  # shorter than 1M: the whole run
        (M, (0, M)),  # exactly 1M: still the whole run
        (1_500_000, (500_000, 1_500_000)),  # the final 1M
        (20 * M, (19 * M, 20 * M)),  # 5% is exactly 1M
        (20 * M + 1, (19 * M, 20 * M + 1)),  # 5% is 1,000,000.05: rounded up to whole steps
        (50 * M, (47_500_000, 50 * M)),  # the paper's 50M runs: 5% = 2.5M covers more
        (0, (0, 0)),
    ],
)
def test_the_span(timesteps, span):
    assert final_span(timesteps) == span


def reference_mean(evals, lo, hi):
    """The rule written out: the plain mean of the returns whose timesteps are in [lo, hi]."""
    inside = [r for ts, r in evals if lo <= ts <= hi]
    return (float(np.mean(inside)) if inside else None), len(inside)


def test_a_short_run_averages_every_evaluation():
    evals = [(0, 10.0), (100_000, 20.0), (250_000, 60.0)]
    f = final_eval(evals, 300_000)
    assert (f.mean, f.count, f.from_timesteps, f.to_timesteps) == (30.0, 3, 0, 300_000)
    assert not f.too_few


def test_exactly_1m_includes_the_first_evaluation():
    evals = [(0, 1.0), (500_000, 2.0), (M, 3.0)]
    f = final_eval(evals, M)
    assert (f.mean, f.count) == (2.0, 3)


def test_the_final_1m_leaves_out_what_came_before():
    evals = [(499_999, 1000.0), (500_000, 1.0), (900_000, 2.0), (1_400_000, 3.0), (1_500_000, 6.0)]
    f = final_eval(evals, 1_500_000)
    assert (f.mean, f.count, f.from_timesteps) == (3.0, 4, 500_000)


def test_when_5_percent_covers_more_it_is_the_span():
    T = 50 * M
    evals = [(ts, float(ts // M)) for ts in range(0, T + 1, 250_000)]
    f = final_eval(evals, T)
    # the last 2.5M: 47.5M to 50M, 11 evaluations (every 250k, both ends included)
    assert (f.from_timesteps, f.to_timesteps, f.count) == (47_500_000, T, 11)
    assert f.mean == pytest.approx(reference_mean(evals, 47_500_000, T)[0])
    # not the final 1M only: that would leave 5 evaluations and a higher mean
    assert f.mean < reference_mean(evals, 49 * M, T)[0]


def test_fewer_than_three_is_said_and_none_is_none():
    f = final_eval([(0, 5.0), (2 * M, 7.0), (3 * M, 9.0)], 3 * M)
    assert (f.mean, f.count, f.too_few) == (8.0, 2, True)
    f = final_eval([(2_100_000, 5.0), (2_500_000, 7.0), (3 * M, 9.0)], 3 * M)
    assert (f.count, f.too_few) == (3, False) and MIN_EVALS == 3
    f = final_eval([(10, 5.0)], 3 * M)
    assert (f.mean, f.count, f.too_few) == (None, 0, True)
    assert final_eval([], 0).mean is None


def test_random_histories_against_the_written_out_rule():
    rng = np.random.default_rng(0)
    for _ in range(200):
        T = int(rng.integers(0, 80 * M))
        n = int(rng.integers(0, 40))
        stamps, returns = rng.integers(0, T + 1, n), rng.normal(size=n)
        evals = [(int(ts), float(r)) for ts, r in zip(stamps, returns, strict=True)]
        f = final_eval(evals, T)
        ref, count = reference_mean(evals, *final_span(T))
        assert f.count == count
        assert (f.mean is None) == (ref is None)
        if ref is not None:
            assert f.mean == pytest.approx(ref)


def _learner(tmp_path, timesteps: int, history) -> Learner:
    opts = LearnerOptions(
        env="InvertedPendulum-v5",
        run_id="fe",
        run_dir=tmp_path,
        policy="linear",
        noise_size=2**20,
        batch_size=8,
        progress="log",
    ).validate()
    learner = Learner.create(opts, 4, 1, 50)
    learner.batcher.load_counters({"accepted_timesteps": timesteps})
    learner.eval_history = list(history)
    return learner


def test_summary_says_what_it_averaged(tmp_path):
    history = [(u, u * 100_000, float(u)) for u in range(1, 31)]  # evaluations to 3M
    summary = _learner(tmp_path, 3 * M, history).summary(10.0, "budget")
    assert summary["final_eval_return"] == pytest.approx(np.mean(range(20, 31)))
    assert summary["final_eval_count"] == 11
    assert summary["final_eval_from_timesteps"] == 2 * M
    assert summary["final_eval_to_timesteps"] == 3 * M
    assert summary["final_eval_too_few"] is False
    json.dumps(summary)  # all of it goes into summary.json
    assert describe_final_eval(summary) == (
        "25.0 (mean of 11 evaluations in timesteps 2,000,000-3,000,000)"
    )


def test_too_few_is_a_field_and_a_warning(tmp_path, caplog):
    history = [(1, 100_000, 3.0), (29, 2_900_000, 198.59943943903437)]
    summary = _learner(tmp_path, 3 * M, history).summary(10.0, "SIGINT")
    assert summary["final_eval_return"] == pytest.approx(198.59943943903437)
    assert summary["final_eval_count"] == 1 and summary["final_eval_too_few"] is True
    with caplog.at_level("WARNING"):
        log_final_eval(summary)
    (rec,) = [r for r in caplog.records if r.levelname == "WARNING"]
    assert rec.getMessage() == (
        "final eval: 1 evaluation(s) in timesteps 2,000,000-3,000,000, fewer than 3: "
        "the mean of those is a weak estimate"
    )
    empty = _learner(tmp_path, 3 * M, history[:1]).summary(10.0, "SIGINT")
    assert empty["final_eval_return"] is None and empty["final_eval_count"] == 0
    caplog.clear()
    with caplog.at_level("WARNING"):
        log_final_eval(empty)
    assert "no final eval" in caplog.records[-1].getMessage()
    assert describe_final_eval(empty).startswith("- (mean of 0 evaluations")


def test_enough_evaluations_log_no_warning(tmp_path, caplog):
    history = [(u, u * 100_000, 1.0) for u in range(25, 31)]
    summary = _learner(tmp_path, 3 * M, history).summary(10.0, "budget")
    with caplog.at_level("WARNING"):
        log_final_eval(summary)
    assert not [r for r in caplog.records if r.levelname == "WARNING"]
