"""Evaluations as the learner reports them: the mean of every episode it asked for."""

from __future__ import annotations

from dfd.learner.options import LearnerOptions
from dfd.learner.service import Learner
from dfd.protocol.records import Result


def test_an_evaluation_waits_for_every_worker_process_it_asked() -> None:
    """θ_u with a quota of 3 to 4 worker processes (--eval-episodes 10): the learner reports the
    mean of all 12 episodes, not of the first 10 back."""
    opts = LearnerOptions(
        env="InvertedPendulum-v5",
        run_id="evals",
        noise_size=2**16,
        hidden=(4,),
        batch_size=4,
        eval_episodes=10,
        eval_every=1,
    ).validate()
    lr = Learner.create(opts, 4, 1, 1000)
    msg = lr.theta_message(4)
    assert msg.eval_quota == 3 and lr.evals.expected(lr.update) == 12
    evals = [Result(float(r), None, 10, lr.update) for r in range(12)]
    lr.ingest_records(None, evals[:10], 0.0)
    assert lr.completed_evals() == []
    lr.ingest_records(None, evals[10:], 0.0)
    assert lr.completed_evals() == [(0, 5.5, 12)]
