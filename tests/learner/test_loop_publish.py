"""Which θs the learner's loop puts on the wire when one pass completes several batches."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest

from dfd.learner.options import LearnerOptions
from dfd.learner.service import SUMMARY, Learner, _loop, _Stop
from dfd.learner.transport import OBS, RESULTS, STATUS, Inbox, Message
from dfd.protocol.codec import decode_theta
from dfd.protocol.delta import decode_delta
from dfd.protocol.keys import Keys
from dfd.protocol.records import Result, encode_results

KEYS = Keys("pub")
N = 8
BATCHES = 5


class Recorder:
    """The loop's side of a transport: a real inbox, and the θ payloads it was given."""

    def __init__(self) -> None:
        self.inbox = Inbox()
        self.worker_count = 1
        self.published: list[bytes] = []
        self.statuses: list[bytes] = []

    def publish_theta(self, payload: bytes, keyframe) -> None:
        self.published.append(payload)

    def set_learner_status(self, payload: bytes) -> None:
        self.statuses.append(payload)


def published_updates(payloads: list[bytes]) -> list[int]:
    """The update of each θ published, a repeat of the same θ (the loop's 2 s resend) once."""
    out: list[int] = []
    for p in payloads:
        try:
            u = decode_theta(p).update
        except Exception:
            u = decode_delta(p).base_update + 1
        if not out or out[-1] != u:
            out.append(u)
    return out


def learner_with_batches(tmp_path, rec: Recorder, seed: int, **kw) -> Learner:
    """A learner (InvertedPendulum, linear policy, N = N) and BATCHES complete batches of valid
    results waiting in `rec`'s inbox."""
    opts = LearnerOptions(
        env="InvertedPendulum-v5",
        run_id="pub",
        run_dir=tmp_path,
        policy="linear",
        noise_size=2**20,
        batch_size=N,
        total_timesteps=10 * N * BATCHES,
        progress="log",
        **kw,
    ).validate()
    learner = Learner.create(opts, 4, 1, 50)
    rng = np.random.default_rng(seed)
    d = learner.spec.num_params
    rs = [
        Result(float(rng.normal()), int(rng.integers(0, learner.noise.size - d)), 1, 0)
        for _ in range(N * BATCHES)
    ]
    rec.inbox.put(Message(RESULTS, KEYS.results_for(learner.incarnation, "w0"), encode_results(rs)))
    return learner


def run_one_pass(tmp_path, **kw) -> tuple[Learner, Recorder]:
    """BATCHES complete batches wait in the inbox when the loop starts, so its first pass makes
    all the updates; the loop is stopped once they are made."""
    rec = Recorder()
    learner = learner_with_batches(tmp_path, rec, 3, **kw)
    stop = _Stop()
    kinds = (RESULTS, OBS, STATUS)
    loop = threading.Thread(target=_loop, args=(learner, rec, tmp_path, stop, kinds))
    loop.start()
    try:
        while loop.is_alive() and not (tmp_path / "metrics.jsonl").exists():
            time.sleep(0.01)
        while loop.is_alive() and learner.update < BATCHES:
            time.sleep(0.01)
    finally:
        stop.set("SIGINT")
        loop.join(60)
    assert not loop.is_alive() and learner.update == BATCHES
    return learner, rec


def test_only_the_last_theta_of_a_pass_goes_out(tmp_path) -> None:
    learner, rec = run_one_pass(tmp_path, eval_episodes=0)
    assert published_updates(rec.published) == [BATCHES]
    assert decode_theta(rec.published[-1]).theta.tobytes() == learner.theta.tobytes()
    summary = json.loads((tmp_path / SUMMARY).read_text())
    assert summary["theta_skipped"] == BATCHES - 1


def test_a_theta_to_be_evaluated_still_goes_out(tmp_path) -> None:
    learner, rec = run_one_pass(tmp_path, eval_episodes=2, eval_every=2)
    assert published_updates(rec.published) == [2, 4, 5]
    quotas = [decode_theta(p).eval_quota for p in rec.published]
    assert quotas == [2, 2, 0]
    assert learner.theta_skipped == 2


@pytest.mark.parametrize("keyframe_every", [2, 3])
def test_deltas_go_out_after_every_update(tmp_path, keyframe_every: int) -> None:
    """A worker follows deltas one update at a time, so none may be left out."""
    learner, rec = run_one_pass(tmp_path, eval_episodes=0, keyframe_every=keyframe_every)
    assert published_updates(rec.published) == list(range(1, BATCHES + 1))
    assert learner.theta_skipped == 0


@pytest.mark.parametrize(
    ("workers", "every", "quota"),
    [(1, 5, 10), (2, 5, 5), (10, 5, 1), (11, 10, 1), (64, 35, 1), (1000, 500, 1)],
)
def test_evaluation_cadence_stretches_with_more_workers_than_episodes(
    workers: int, every: int, quota: int
) -> None:
    """Each worker process asked runs ≥ 1 episode, so beyond --eval-episodes workers the learner
    evaluates less often: about --eval-episodes episodes per --eval-every updates at any W."""
    opts = LearnerOptions(
        env="InvertedPendulum-v5",
        run_id="ev",
        policy="linear",
        noise_size=2**20,
        batch_size=N,
        eval_episodes=10,
        eval_every=5,
    ).validate()
    learner = Learner.create(opts, 4, 1, 50)
    asked = []
    for u in range(2 * every + 1):
        learner.update = u
        q = learner.eval_quota(workers)
        if q:
            asked.append(u)
            assert q == quota and q * workers >= 10
    assert asked == [0, every, 2 * every]
    if workers > 10:  # eval episodes per update stay ≤ --eval-episodes / --eval-every
        assert quota * workers / every <= 10 / 5


class KeepingRecorder(Recorder):
    """A Recorder that also keeps what the latest-θ query would answer with each put."""

    def __init__(self) -> None:
        super().__init__()
        self.queries: list[object] = []

    def publish_theta(self, payload: bytes, keyframe) -> None:
        super().publish_theta(payload, keyframe)
        self.queries.append(keyframe)


@pytest.mark.parametrize(
    ("keyframe_every", "theta_delta"), [(1, "sign"), (500, "sign"), (500, "replay")]
)
def test_an_idle_learner_repeats_theta_or_beats(
    tmp_path, monkeypatch, keyframe_every: int, theta_delta: str
) -> None:
    """With no update for THETA_REPEAT_S, θ_u goes out again: in full every update, its keyframe;
    under deltas a beat naming θ_u (incarnation, update, digest), never a keyframe that would
    replace the query's replay state, nor the delta or replay again."""
    import dfd.learner.service as service
    from dfd.protocol.beat import decode_beat
    from dfd.protocol.replay import ReplayDelta, decode_replay_stream

    monkeypatch.setattr(service, "THETA_REPEAT_S", 0.05)
    rec = KeepingRecorder()
    learner = learner_with_batches(
        tmp_path, rec, 5, eval_episodes=0, keyframe_every=keyframe_every, theta_delta=theta_delta
    )
    stop = _Stop()
    loop = threading.Thread(
        target=_loop, args=(learner, rec, tmp_path, stop, (RESULTS, OBS, STATUS))
    )
    loop.start()
    try:
        deadline = time.monotonic() + 120
        while loop.is_alive() and learner.update < BATCHES and time.monotonic() < deadline:
            time.sleep(0.01)
        made = len(rec.published)  # the pass's θs: no repeat before BATCHES updates were made
        while loop.is_alive() and len(rec.published) < made + 3 and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        stop.set("SIGINT")
        loop.join(60)
    assert not loop.is_alive() and learner.update == BATCHES
    repeats, answers = rec.published[made:], rec.queries[made:]
    assert len(repeats) >= 3
    if keyframe_every == 1:
        for p in repeats:
            msg = decode_theta(p)
            assert msg.update == BATCHES and msg.theta.tobytes() == learner.theta.tobytes()
        return
    last, last_answer = rec.published[made - 1], rec.queries[made - 1]
    digest = learner._theta_msg(0).digest
    for p in repeats:
        beat = decode_beat(p)
        assert (beat.incarnation, beat.update, beat.digest) == (
            learner.incarnation,
            BATCHES,
            digest,
        )
        assert len(p) < 40
    assert all(a is last_answer for a in answers)  # the query still answers as it did
    if theta_delta == "replay":
        msg = decode_replay_stream(last)
        assert isinstance(msg, ReplayDelta) and msg.base_update == BATCHES - 1
        assert callable(last_answer)  # the replay state, not a keyframe
    else:
        assert decode_delta(last).base_update == BATCHES - 1
