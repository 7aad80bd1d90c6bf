"""The workers' normalizer: the θ messages carry the identity until the learner holds
OBS_STATS_MIN_COUNT observations, then the statistics of all of them, from the next update on."""

from __future__ import annotations

import numpy as np

from dfd.learner.service import OBS_STATS_MIN_COUNT, Learner
from dfd.protocol.normalizer import RunningStat, encode_obs_delta
from tests.learner.test_lr_warmup import feed, learner


def obs_delta(rng: np.random.Generator, n: int, dim: int) -> tuple[bytes, np.ndarray]:
    x = rng.normal(3.0, 2.0, (n, dim))
    stat = RunningStat(dim)
    stat.push_batch(x)
    return encode_obs_delta(stat), x


def test_theta_messages_carry_the_identity_until_enough_observations() -> None:
    lr: Learner = learner()
    dim = lr.spec.obs_dim
    rng = np.random.default_rng(0)
    seen = []
    below = OBS_STATS_MIN_COUNT - 1
    payload, x = obs_delta(rng, below, dim)
    lr.ingest_obs(payload)
    seen.append(x)
    feed(lr, 0)
    lr.step()
    msg = lr.theta_message(1)
    assert lr.obs_stat.count == below  # merged, but not yet what the workers normalize with
    assert np.array_equal(msg.obs_mean, np.zeros(dim, np.float32))
    assert np.array_equal(msg.obs_std, np.ones(dim, np.float32))
    payload, x = obs_delta(rng, 1, dim)
    lr.ingest_obs(payload)
    seen.append(x)
    assert np.array_equal(lr.theta_message(1).obs_mean, msg.obs_mean)  # until the next update
    feed(lr, 1)
    lr.step()
    msg = lr.theta_message(1)
    allx = np.concatenate(seen)
    assert len(allx) == OBS_STATS_MIN_COUNT
    np.testing.assert_allclose(msg.obs_mean, allx.mean(axis=0), rtol=1e-5)
    np.testing.assert_allclose(msg.obs_std, allx.std(axis=0), rtol=1e-4)
