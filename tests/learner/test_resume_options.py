"""A restored learner takes its optimizer's moments from the checkpoint, its settings (--lr,
--adam-beta1) from the options it is restored with."""

from __future__ import annotations

import dataclasses

import numpy as np

from dfd.learner.service import Learner
from tests.learner.test_lr_warmup import feed, learner


def test_the_options_lr_and_beta1_replace_the_checkpoints() -> None:
    lr = learner()
    for u in range(3):
        feed(lr, u)
        lr.step()
    state = lr.to_state(1.0)
    same = Learner.restore(lr.opts, state, 4, 1, 1000)
    changed_opts = dataclasses.replace(lr.opts, lr=0.003, adam_beta1=0.5).validate()
    changed = Learner.restore(changed_opts, state, 4, 1, 1000)
    assert (same.optimizer.lr, same.optimizer.beta1) == (0.01, 0.9)
    assert (changed.optimizer.lr, changed.optimizer.beta1) == (0.003, 0.5)
    # the moments and the step count are the checkpoint's either way
    for back in (same, changed):
        assert back.optimizer.t == lr.optimizer.t == 3
        assert np.array_equal(back.optimizer.m, lr.optimizer.m)
        assert np.array_equal(back.optimizer.v, lr.optimizer.v)
    # the next step: the same one as the original learner's at its settings, a changed one at
    # the new settings (Adam's update written out from the checkpoint's moments)
    feed(lr, 3), feed(same, 3), feed(changed, 3)
    start = changed.theta_target.astype(np.float64)
    lr.step(), same.step(), changed.step()
    assert np.array_equal(same.theta, lr.theta)
    g = changed.last_estimate.grad
    m = 0.5 * state.optimizer_state["m"] + 0.5 * g
    v = 0.999 * state.optimizer_state["v"] + 0.001 * g * g
    want = 0.003 * (m / (1 - 0.5**4)) / (np.sqrt(v / (1 - 0.999**4)) + 1e-8)
    np.testing.assert_allclose(changed.theta_target - start, want, rtol=1e-4, atol=1e-9)
