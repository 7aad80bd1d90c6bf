"""Adam and SGD as gradient ascent, against per-coordinate references; exact save/restore."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dfd.learner.optim import OPTIMIZERS, SGD, Adam, make_optimizer


def adam_reference(grads: np.ndarray, lr: float, b1: float, b2: float, eps: float) -> list:
    """Kingma & Ba (2015), Algorithm 1, one coordinate at a time, ascent (θ += step)."""
    d = grads.shape[1]
    m, v = [0.0] * d, [0.0] * d
    steps = []
    for t, g in enumerate(grads, start=1):
        step = []
        for j in range(d):
            m[j] = b1 * m[j] + (1 - b1) * g[j]
            v[j] = b2 * v[j] + (1 - b2) * g[j] ** 2
            m_hat = m[j] / (1 - b1**t)
            v_hat = v[j] / (1 - b2**t)
            step.append(lr * m_hat / (math.sqrt(v_hat) + eps))
        steps.append(step)
    return steps


@pytest.mark.parametrize(
    ("lr", "b1", "b2", "eps"), [(0.01, 0.9, 0.999, 1e-8), (0.3, 0.5, 0.9, 1e-3)]
)
def test_adam_matches_kingma_ba(lr: float, b1: float, b2: float, eps: float) -> None:
    rng = np.random.default_rng(0)
    grads = rng.normal(size=(60, 7)) * rng.uniform(1e-4, 10, size=7)
    opt = Adam(7, lr=lr, beta1=b1, beta2=b2, eps=eps)
    got = [opt.step(g) for g in grads]
    np.testing.assert_allclose(got, adam_reference(grads, lr, b1, b2, eps), rtol=1e-12)
    assert opt.t == 60


def test_adam_defaults_are_the_papers() -> None:
    opt = make_optimizer("adam", 3, 0.01)
    assert isinstance(opt, Adam)
    assert (opt.lr, opt.beta1, opt.beta2, opt.eps) == (0.01, 0.9, 0.999, 1e-8)


def test_adam_first_step_is_lr_times_the_sign() -> None:
    """Bias correction makes the first step η g / (|g| + ε): size η whatever the scale of g."""
    opt = Adam(4, lr=0.01)
    step = opt.step(np.array([1e-3, -5.0, 200.0, -1e-2]))
    np.testing.assert_allclose(step, [0.01, -0.01, 0.01, -0.01], rtol=1e-4)


@pytest.mark.parametrize("name", OPTIMIZERS)
def test_ascent_climbs_a_concave_quadratic(name: str) -> None:
    target = np.array([1.0, -2.0, 0.5])
    theta = np.zeros(3)
    opt = make_optimizer(name, 3, 0.05)
    for _ in range(400):
        theta += opt.step(-2 * (theta - target))  # ∇ of −‖θ − target‖²
    np.testing.assert_allclose(theta, target, atol=0.05)


def test_sgd_plain_and_heavy_ball() -> None:
    rng = np.random.default_rng(1)
    grads = rng.normal(size=(20, 5))
    plain = SGD(5, lr=0.1)
    for g in grads:
        np.testing.assert_array_equal(plain.step(g), 0.1 * g)
    heavy = SGD(5, lr=0.1, momentum=0.9)
    buf = np.zeros(5)
    for g in grads:
        buf = [0.9 * b + x for b, x in zip(buf, g, strict=True)]
        np.testing.assert_allclose(heavy.step(g), 0.1 * np.array(buf), rtol=1e-13)


@pytest.mark.parametrize(
    "make", [lambda: Adam(9, lr=0.02), lambda: SGD(9, lr=0.1, momentum=0.8), lambda: SGD(9)]
)
def test_restore_mid_run_continues_bit_for_bit(make) -> None:
    rng = np.random.default_rng(2)
    grads = rng.normal(size=(30, 9))
    a = make()
    for g in grads[:15]:
        a.step(g)
    saved = a.state_dict()
    tail_a = [a.step(g) for g in grads[15:]]
    b = make_optimizer(a.name, 9, 1.0)  # different lr: the state dict must bring it back
    b.load_state_dict(saved)
    tail_b = [b.step(g) for g in grads[15:]]
    for x, y in zip(tail_a, tail_b, strict=True):
        assert x.tobytes() == y.tobytes()
    assert b.state_dict().keys() == saved.keys()


def test_state_dict_is_a_snapshot() -> None:
    opt = Adam(3)
    opt.step(np.ones(3))
    saved = opt.state_dict()
    m = saved["m"].copy()
    opt.step(np.ones(3))
    np.testing.assert_array_equal(saved["m"], m)
    assert saved["t"] == 1
    for value in saved.values():
        assert isinstance(value, (np.ndarray, int, float))


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"m": np.zeros(4)}, "shape"),
        ({"m": np.zeros(3, dtype=np.float32)}, "float64"),
        ({"t": -1}, "non-negative"),
        ({"t": 1.5}, "int"),
        ({"lr": 0.0}, "lr"),
        ({"beta1": 1.0}, "beta1"),
        ({"v": -np.ones(3)}, "negative"),
        ({"extra": 1}, "keys"),
    ],
)
def test_load_state_dict_rejects_bad_state(change: dict, match: str) -> None:
    opt = Adam(3)
    opt.step(np.ones(3))
    before = opt.state_dict()
    with pytest.raises(ValueError, match=match):
        opt.load_state_dict({**before, **change})
    after = opt.state_dict()
    for key, value in before.items():
        np.testing.assert_array_equal(after[key], value)


def test_bad_gradients_and_names() -> None:
    opt = Adam(3)
    with pytest.raises(ValueError, match="shape"):
        opt.step(np.ones(4))
    with pytest.raises(ValueError, match="finite"):
        opt.step(np.array([1.0, np.nan, 0.0]))
    assert opt.t == 0
    with pytest.raises(ValueError, match="unknown optimizer"):
        make_optimizer("rmsprop", 3, 0.01)
    with pytest.raises(ValueError, match="momentum"):
        make_optimizer("sgd", 3, 0.01, momentum=1.0)
