"""The learner's own status: the update rate window, and what the loop hands its queryable."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from dfd.learner.options import LearnerOptions
from dfd.learner.progress import UpdateRate
from dfd.learner.service import Learner, _loop, _Stop
from dfd.learner.transport import OBS, RESULTS, STATUS, Message
from dfd.protocol.records import Result, encode_results
from dfd.protocol.status import decode_learner_status
from tests.integration.helpers import read_metrics
from tests.learner.test_loop_publish import BATCHES, KEYS, N, Recorder

WAIT_S = 120.0


def reference_rate(samples: list[tuple[float, int]], window_s: float) -> tuple[float, float]:
    """The rate between the newest sample and the newest one at least window_s older than it
    (or the oldest sample, if none is that old), by a scan over every sample."""
    t1, u1 = samples[-1]
    old = [s for s in samples if s[0] <= t1 - window_s]
    t0, u0 = old[-1] if old else samples[0]
    if t1 - t0 <= 0:
        return 0.0, 0.0
    return (u1 - u0) / (t1 - t0), t1 - t0


@given(
    st.lists(st.tuples(st.floats(0.0, 5.0), st.integers(0, 50)), min_size=1, max_size=60),
    st.floats(0.5, 20.0),
)
def test_update_rate_matches_a_scan_over_every_sample(steps, window_s: float) -> None:
    rate = UpdateRate(window_s)
    samples: list[tuple[float, int]] = []
    t, u = 0.0, 0
    for dt, du in steps:
        t, u = t + dt, u + du
        samples.append((t, u))
        rate.add(t, u)
        got, want = rate.rate(), reference_rate(samples, window_s)
        assert got == pytest.approx(want)


def test_update_rate_falls_to_zero_when_updates_stop() -> None:
    rate = UpdateRate(10.0)
    for t in range(11):
        rate.add(float(t), 5 * t)
    assert rate.rate() == pytest.approx((5.0, 10.0))
    for t in range(11, 22):
        rate.add(float(t), 50)
    assert rate.rate() == (0.0, pytest.approx(10.0))
    with pytest.raises(ValueError):
        rate.add(3.0, 50)


def test_the_loop_serves_the_update_and_timesteps_of_its_last_metrics_line(tmp_path) -> None:
    opts = LearnerOptions(
        env="InvertedPendulum-v5",
        run_id="pub",
        run_dir=tmp_path,
        policy="linear",
        noise_size=2**20,
        batch_size=N,
        total_timesteps=10 * N * BATCHES,
        eval_episodes=0,
        progress="log",
    ).validate()
    learner = Learner.create(opts, 4, 1, 50)
    rec = Recorder()
    rng = np.random.default_rng(3)
    d = learner.spec.num_params
    rs = [
        Result(float(rng.normal()), int(rng.integers(0, learner.noise.size - d)), 3, 0)
        for _ in range(N * BATCHES)
    ]
    rec.inbox.put(Message(RESULTS, KEYS.results_for(learner.incarnation, "w0"), encode_results(rs)))
    stop = _Stop()
    loop = threading.Thread(
        target=_loop, args=(learner, rec, tmp_path, stop, (RESULTS, OBS, STATUS))
    )
    loop.start()

    def latest():
        return decode_learner_status(rec.statuses[-1]) if rec.statuses else None

    try:
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline and not (latest() and latest().update == BATCHES):
            time.sleep(0.05)
    finally:
        stop.set("SIGINT")
        loop.join(60)
    assert not loop.is_alive()
    first, status = decode_learner_status(rec.statuses[0]), latest()
    assert (first.update, first.timesteps) == (0, 0)  # served from the loop's first pass
    assert status is not None and status.update == BATCHES
    row = [m for m in read_metrics(tmp_path) if m.get("update") == BATCHES]
    assert row and status.timesteps == row[0]["timesteps"] == 3 * N * BATCHES
    assert status.incarnation == learner.incarnation
    assert (status.env_id, status.method) == ("InvertedPendulum-v5", "dfd")
    assert status.total_timesteps == 10 * N * BATCHES and status.workers == 1
    # the BATCHES updates came between two refreshes, at least 1 s apart
    assert status.rate_window_s >= 1.0
    assert status.updates_per_s == pytest.approx(BATCHES / status.rate_window_s)
    assert status.eval_return is None and status.eval_update is None


def test_the_last_completed_evaluation_is_reported_with_its_timesteps() -> None:
    opts = LearnerOptions(
        env="InvertedPendulum-v5", run_id="ev", policy="linear", noise_size=2**20, batch_size=N
    ).validate()
    learner = Learner.create(opts, 4, 1, 50)
    learner.update = 9
    learner.update_timesteps[9] = 1234
    learner.eval_history += [(3, 400, 12.5), (7, 900, 20.25)]
    status = learner.learner_status(5.0, UpdateRate(), workers=2)
    assert (status.eval_return, status.eval_update, status.eval_timesteps) == (20.25, 7, 900)
    assert (status.update, status.timesteps, status.workers) == (9, 1234, 2)
    assert (status.updates_per_s, status.rate_window_s) == (0.0, 0.0)
