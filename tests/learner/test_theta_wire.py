"""What the learner publishes per update: a sign delta that reconstructs its θ bit for bit, a
keyframe every ``keyframe_every`` updates, and with ``keyframe_every = 1`` Adam's θ in full."""

from __future__ import annotations

import numpy as np
import pytest

from dfd.learner.options import LearnerOptions
from dfd.learner.service import Learner
from dfd.learner.state import load_state, save_state
from dfd.protocol.codec import ThetaMessage, decode_theta
from dfd.protocol.delta import Outcome, ThetaDelta, ThetaFollower, decode_theta_stream
from dfd.protocol.keys import Keys
from dfd.protocol.records import Result, encode_results, signed_seed

OBS_DIM, ACT_DIM, MAX_STEPS = 4, 1, 1000


def _opts(tmp_path, keyframe_every: int) -> LearnerOptions:
    return LearnerOptions(
        env="InvertedPendulum-v5",
        run_id="wire",
        run_dir=tmp_path,
        listen=("tcp/127.0.0.1:7447",),
        noise_size=2**20,
        batch_size=8,
        eval_episodes=0,
        keyframe_every=keyframe_every,
        seed=5,
    ).validate()


def _feed(learner: Learner, rng: np.random.Generator) -> None:
    d = learner.spec.num_params
    batch = [
        Result(
            float(rng.normal(50, 20)),
            signed_seed(learner.noise.sample_offset(rng, d), int(rng.choice([1, -1]))),
            int(rng.integers(1, MAX_STEPS + 1)),
            learner.update,
        )
        for _ in range(8)
    ]
    key = Keys("wire").results_for(learner.incarnation, "w0")
    learner.ingest_results(key, encode_results(batch))
    assert learner.ready()


def test_deltas_between_keyframes_reconstruct_the_learners_theta(tmp_path) -> None:
    learner = Learner.create(_opts(tmp_path, 4), OBS_DIM, ACT_DIM, MAX_STEPS)
    rng = np.random.default_rng(0)
    follower = ThetaFollower()
    first, keyframe = learner.theta_wire(1)
    assert first == keyframe and follower.feed(decode_theta(first)) is Outcome.ADVANCED
    for _ in range(20):
        _feed(learner, rng)
        fields = learner.step()
        payload, keyframe = learner.theta_wire(1)
        msg = decode_theta_stream(payload)
        assert isinstance(msg, ThetaMessage) == (learner.update % 4 == 0)
        if isinstance(msg, ThetaDelta):
            assert isinstance(keyframe, ThetaMessage) and keyframe.digest == msg.digest
            assert len(payload) < learner.spec.num_params * 4
        assert follower.feed(msg) is Outcome.ADVANCED
        assert follower.current.theta.tobytes() == learner.theta.tobytes()
        assert learner.window.get(learner.update).tobytes() == learner.theta.tobytes()
        lag = np.sqrt(np.mean((learner.theta_target.astype(np.float64) - learner.theta) ** 2))
        assert fields["theta_lag_rms"] == pytest.approx(lag)
    assert not np.array_equal(learner.theta_target, learner.theta)  # Adam's θ is its own


def test_a_restored_learner_keeps_adams_theta(tmp_path) -> None:
    opts = _opts(tmp_path, 500)
    learner = Learner.create(opts, OBS_DIM, ACT_DIM, MAX_STEPS)
    rng = np.random.default_rng(1)
    for _ in range(5):
        _feed(learner, rng)
        learner.step()
    save_state(tmp_path / "checkpoint.npz", learner.to_state(wall_s=1.0))
    state = load_state(tmp_path / "checkpoint.npz")
    back = Learner.restore(opts, state, OBS_DIM, ACT_DIM, MAX_STEPS)
    assert back.theta_target.tobytes() == learner.theta_target.tobytes()
    assert back.theta.tobytes() == learner.theta.tobytes()
    payload, _ = back.theta_wire(1)  # a new incarnation starts with a keyframe
    assert isinstance(decode_theta_stream(payload), ThetaMessage)


def test_keyframe_every_update_sends_adams_theta_exactly(tmp_path) -> None:
    learner = Learner.create(_opts(tmp_path, 1), OBS_DIM, ACT_DIM, MAX_STEPS)
    rng = np.random.default_rng(2)
    for _ in range(5):
        before = learner.theta.copy()
        _feed(learner, rng)
        learner.step()
        assert learner.theta_target is learner.theta  # Adam's θ, nothing carried over
        assert not np.array_equal(before, learner.theta)
        payload, keyframe = learner.theta_wire(1)
        assert payload == keyframe
        assert decode_theta(payload).theta.tobytes() == learner.theta.tobytes()
    assert learner.to_state(wall_s=0.0).theta_target is None
