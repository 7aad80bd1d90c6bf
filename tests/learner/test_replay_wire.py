"""`--theta-delta replay`: between keyframes the learner publishes each update as an exact replay
(the batch's noise offsets and weights, the optimizer's scalars), and a follower that holds θ_u,
Adam's moments and the older θs recomputes θ_{u+1} bit for bit: the θ workers evaluate is the
optimizer's own, with delayed results, for every method, from the first θ or from a state
fetched mid-run, and after a restart."""

from __future__ import annotations

import numpy as np
import pytest

from dfd.learner.options import LearnerOptions, OptionError
from dfd.learner.service import STATE_WINDOW_MARGIN, Learner
from dfd.learner.state import load_state, save_state
from dfd.protocol.codec import ThetaMessage
from dfd.protocol.delta import Outcome
from dfd.protocol.keys import Keys
from dfd.protocol.records import Result, encode_results, signed_seed
from dfd.protocol.replay import ReplayDelta, ReplayFollower, decode_replay_stream, decode_state

OBS_DIM, ACT_DIM, MAX_STEPS = 4, 1, 1000
N = 8


def _opts(tmp_path, **kw) -> LearnerOptions:
    base = {
        "env": "InvertedPendulum-v5",
        "run_id": "replay",
        "run_dir": tmp_path,
        "listen": ("tcp/127.0.0.1:7447",),
        "noise_size": 2**20,
        "batch_size": N,
        "eval_episodes": 0,
        "keyframe_every": 25,
        "theta_delta": "replay",
        "seed": 5,
    }
    return LearnerOptions(**{**base, **kw}).validate()


def _feed(learner: Learner, rng: np.random.Generator, floor: int = 0) -> None:
    """A batch of N results, dfd's mixed with results of θs up to 3 updates old (none before
    update `floor`); es and ars get antithetic pairs of θ_u."""
    d = learner.spec.num_params
    method = learner.opts.method
    batch = []
    if method in ("es", "ars"):
        for _ in range(N // 2):
            off = learner.noise.sample_offset(rng, d)
            for sign in (1, -1):
                r = float(rng.normal(50, 20))
                batch.append(Result(r, signed_seed(off, sign), 50, learner.update))
    else:
        oldest = max(floor, learner.update - 3)
        for _ in range(N):
            u = int(rng.integers(oldest, learner.update + 1)) if method == "dfd" else learner.update
            off = learner.noise.sample_offset(rng, d)
            batch.append(
                Result(
                    float(rng.normal(50, 20)),
                    signed_seed(off, int(rng.choice([1, -1]))),
                    int(rng.integers(1, MAX_STEPS + 1)),
                    u,
                )
            )
    key = Keys("replay").results_for(learner.incarnation, "w0")
    learner.ingest_results(key, encode_results(batch))
    assert learner.ready()


def _follower(learner: Learner) -> ReplayFollower:
    return ReplayFollower(learner.noise, learner.opts.max_staleness + 1)


def _state(query) -> object:
    assert callable(query)
    return decode_state(query())


@pytest.mark.parametrize(
    ("method", "kw"),
    [
        ("dfd", {}),
        ("dfd", {"reference": "cohort"}),
        ("dfd", {"lr_warmup": 20}),
        ("fd", {}),
        ("es", {}),
        ("ars", {}),
    ],
)
def test_replays_reconstruct_the_learners_theta_bit_for_bit(tmp_path, method, kw) -> None:
    learner = Learner.create(_opts(tmp_path, method=method, **kw), OBS_DIM, ACT_DIM, MAX_STEPS)
    rng = np.random.default_rng(0)
    follower = _follower(learner)
    payloads, query = learner.theta_payloads(1)
    assert len(payloads) == 1 and isinstance(decode_replay_stream(payloads[0]), ThetaMessage)
    assert follower.feed(_state(query)) is Outcome.ADVANCED and follower.replayable
    delayed = 0
    for _ in range(60):
        _feed(learner, rng)
        learner.step()
        delayed += learner.last_estimate.delayed
        payloads, query = learner.theta_payloads(1)
        msgs = [decode_replay_stream(p) for p in payloads]
        assert isinstance(msgs[0], ReplayDelta)
        assert len(msgs) == (2 if learner.update % 25 == 0 else 1)  # + the keyframe
        if method != "ars":  # ars: a 4-parameter linear policy, smaller than any header
            assert len(payloads[0]) < 0.1 * 4 * learner.spec.num_params  # vs raw float32 θ
        assert follower.feed(msgs[0]) is Outcome.ADVANCED
        if len(msgs) == 2:
            assert isinstance(msgs[1], ThetaMessage)
            assert follower.feed(msgs[1]) is Outcome.STALE  # already there: still replayable
        cur = follower.current
        assert cur.update == learner.update
        assert cur.theta.tobytes() == learner.theta.tobytes()
        assert cur.digest == learner.theta_message(1).digest
        assert learner.theta_target is learner.theta  # the optimizer's θ, nothing trails
    assert follower.replays_applied == 60 and follower.mismatches == follower.missing == 0
    if method == "dfd":
        assert delayed > 60  # the ν terms were exercised


def test_replay_follows_the_same_training_as_full_theta(tmp_path) -> None:
    """Replay changes only the last bits of each step (fixed-order float64 sums instead of
    BLAS): over 40 updates θ stays within float32 rounding noise of the full-θ learner's."""
    a = Learner.create(_opts(tmp_path / "a"), OBS_DIM, ACT_DIM, MAX_STEPS)
    b = Learner.create(_opts(tmp_path / "b", keyframe_every=1), OBS_DIM, ACT_DIM, MAX_STEPS)
    assert a.replaying and not b.replaying
    ra, rb = np.random.default_rng(3), np.random.default_rng(3)
    for _ in range(40):
        _feed(a, ra)
        _feed(b, rb)
        a.step()
        b.step()
    diff = np.abs(a.theta.astype(np.float64) - b.theta.astype(np.float64)).max()
    moved = np.abs(a.theta.astype(np.float64) - a.window.get(a.window.oldest)).max()
    assert 0 < moved and diff < 1e-4 * max(1.0, np.abs(a.theta).max())


def test_a_late_joiner_starts_from_a_state_and_a_gap_asks_for_one(tmp_path) -> None:
    learner = Learner.create(_opts(tmp_path), OBS_DIM, ACT_DIM, MAX_STEPS)
    rng = np.random.default_rng(1)
    for _ in range(10):
        _feed(learner, rng)
        learner.step()
    payloads, query = learner.theta_payloads(1)
    state = _state(query)
    # as far back as the stalest result lately (3 updates) plus the margin, not all 50
    depth = max(e for e in learner._stalest) + STATE_WINDOW_MARGIN
    assert depth == 3 + STATE_WINDOW_MARGIN
    assert list(state.window) == list(range(learner.update - depth, learner.update))
    follower = _follower(learner)
    assert follower.feed(decode_replay_stream(payloads[0])) is Outcome.BUFFERED  # no state yet
    assert follower.state_wanted
    assert follower.feed(state) is Outcome.ADVANCED and not follower.state_wanted
    lost = None
    for i in range(12):
        _feed(learner, rng)
        learner.step()
        payloads, query = learner.theta_payloads(1)
        if i == 4:
            lost = payloads[0]  # never arrives
            continue
        follower.feed(decode_replay_stream(payloads[0]))
    assert lost is not None and follower.state_wanted and follower.gaps == 1
    assert follower.current.update == 14  # stuck before the lost update, not past it unverified
    assert follower.feed(_state(query)) is Outcome.ADVANCED
    assert follower.current.theta.tobytes() == learner.theta.tobytes()
    _feed(learner, rng)
    learner.step()
    payloads, _ = learner.theta_payloads(1)
    assert follower.feed(decode_replay_stream(payloads[0])) is Outcome.ADVANCED
    assert follower.current.theta.tobytes() == learner.theta.tobytes()


def test_a_restored_learner_replays_from_its_checkpointed_moments(tmp_path) -> None:
    opts = _opts(tmp_path)
    learner = Learner.create(opts, OBS_DIM, ACT_DIM, MAX_STEPS)
    rng = np.random.default_rng(2)
    for _ in range(6):
        _feed(learner, rng)
        learner.step()
    save_state(tmp_path / "checkpoint.npz", learner.to_state(wall_s=1.0))
    back = Learner.restore(
        opts, load_state(tmp_path / "checkpoint.npz"), OBS_DIM, ACT_DIM, MAX_STEPS
    )
    payloads, query = back.theta_payloads(1)
    assert isinstance(decode_replay_stream(payloads[0]), ThetaMessage)  # a new incarnation's θ
    follower = _follower(back)
    assert follower.feed(_state(query)) is Outcome.ADVANCED
    first = back.update  # this incarnation's results are of its own θs only
    for _ in range(5):
        _feed(back, rng, floor=first)
        back.step()
        payloads, _ = back.theta_payloads(1)
        assert follower.feed(decode_replay_stream(payloads[0])) is Outcome.ADVANCED
        assert follower.current.theta.tobytes() == back.theta.tobytes()


def test_keyframe_every_1_sends_theta_in_full_whatever_the_delta(tmp_path) -> None:
    learner = Learner.create(_opts(tmp_path, keyframe_every=1), OBS_DIM, ACT_DIM, MAX_STEPS)
    _feed(learner, np.random.default_rng(4))
    learner.step()
    payloads, query = learner.theta_payloads(1)
    assert payloads == [query] and isinstance(decode_replay_stream(payloads[0]), ThetaMessage)


def test_a_bad_theta_delta_is_refused() -> None:
    with pytest.raises(OptionError, match="--theta-delta must be one of sign, replay"):
        LearnerOptions(theta_delta="xor").validate()


def test_a_replay_reaching_past_the_states_window_ends_in_a_new_state(tmp_path) -> None:
    """The state carries the θs recent batches reached back to; a result staler than that makes
    the follower miss a θ, ask for a state again, and the next state covers it."""
    learner = Learner.create(_opts(tmp_path), OBS_DIM, ACT_DIM, MAX_STEPS)
    rng = np.random.default_rng(6)
    d = learner.spec.num_params
    key = Keys("replay").results_for(learner.incarnation, "w0")

    def batch_of(updates: list[int]) -> bytes:
        return encode_results(
            [Result(float(rng.normal(50, 20)), learner.noise.sample_offset(rng, d), 30, u)
             for u in updates]
        )  # fmt: skip

    for _ in range(12):  # current results only: the state's window is the margin
        learner.ingest_results(key, batch_of([learner.update] * N))
        learner.step()
    _, query = learner.theta_payloads(1)
    follower = _follower(learner)
    follower.feed(_state(query))
    assert len(follower.window) == STATE_WINDOW_MARGIN
    old = learner.update - STATE_WINDOW_MARGIN - 3  # older than the follower holds
    learner.ingest_results(key, batch_of([old] * 2 + [learner.update] * (N - 2)))
    learner.step()
    payloads, query = learner.theta_payloads(1)
    assert follower.feed(decode_replay_stream(payloads[0])) is Outcome.BUFFERED
    assert follower.missing == 1 and follower.state_wanted
    state = _state(query)
    assert old in state.window  # the stalest result is now in the recent record
    assert follower.feed(state) is Outcome.ADVANCED
    assert follower.current.theta.tobytes() == learner.theta.tobytes()
