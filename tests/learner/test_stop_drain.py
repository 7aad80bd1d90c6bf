"""A learner stopped from outside (SIGINT, SIGTERM) takes in what is still in its inbox before
it writes the checkpoint, so results that reached the process are kept for a resumed run."""

from __future__ import annotations

import json

import numpy as np

from dfd.learner.options import LearnerOptions
from dfd.learner.service import CHECKPOINT, Learner, _loop, _Stop
from dfd.learner.state import load_state
from dfd.learner.transport import OBS, RESULTS, STATUS, Inbox, Message
from dfd.protocol.keys import Keys
from dfd.protocol.records import Result, encode_results


class InboxOnly:
    """What the loop's shutdown path touches of the transport: its inbox."""

    def __init__(self) -> None:
        self.inbox = Inbox()
        self.worker_count = 0

    def set_learner_status(self, payload: bytes) -> None:
        pass  # what the learner_status queryable would answer: not this test's concern


def _learner(tmp_path) -> Learner:
    opts = LearnerOptions(
        env="InvertedPendulum-v5",
        run_id="stop",
        run_dir=tmp_path,
        noise_size=2**20,
        hidden=(8,),
        batch_size=50,
        eval_episodes=0,
        progress="log",
    ).validate()
    return Learner.create(opts, 4, 1, 1000)


def _fill(learner: Learner, transport: InboxOnly, n_messages: int) -> list[Result]:
    rng = np.random.default_rng(0)
    d = learner.spec.num_params
    key = Keys("stop").results_for(learner.incarnation, "w0")
    sent = []
    for _ in range(n_messages):
        rs = [
            Result(float(rng.normal()), learner.noise.sample_offset(rng, d), 20, 0)
            for _ in range(3)
        ]
        transport.inbox.put(Message(RESULTS, key, encode_results(rs)))
        sent += rs
    return sent


def test_a_stop_from_outside_checkpoints_what_the_inbox_held(tmp_path) -> None:
    learner = _learner(tmp_path)
    transport = InboxOnly()
    sent = _fill(learner, transport, 5)  # 15 results: fewer than N, so nothing is used
    stop = _Stop()
    stop.set("SIGINT")
    _loop(learner, transport, tmp_path, stop, (RESULTS, OBS, STATUS))
    state = load_state(tmp_path / CHECKPOINT)
    assert list(state.pending) == sent
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["timesteps"] == 20 * len(sent) and summary["stop_reason"] == "SIGINT"
    assert summary["results_by_worker"] == {"w0": len(sent)}
    assert len(transport.inbox) == 0
    # the per-worker figures come back with the run
    back = Learner.restore(learner.opts, state, 4, 1, 1000)
    assert back.results_by_worker == learner.results_by_worker == {"w0": len(sent)}
    assert back.staleness_by_worker == learner.staleness_by_worker
    assert list(back.batcher.pending_results()) == sent


def test_the_end_of_the_budget_takes_in_nothing_more(tmp_path) -> None:
    learner = _learner(tmp_path)
    transport = InboxOnly()
    _fill(learner, transport, 5)
    stop = _Stop()
    stop.set("budget")
    _loop(learner, transport, tmp_path, stop, (RESULTS, OBS, STATUS))
    assert list(load_state(tmp_path / CHECKPOINT).pending) == []
    assert len(transport.inbox) == 5
