"""Replayed θ updates: bit-exact reconstruction over a long update sequence, the arithmetic against
independent references (a Python float loop, BLAS, the learner's estimators and Adam), the wire
layouts, strict decoding, sizes, and the follower's rule (a worker holds only verified θ, and asks
for a state otherwise)."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dfd.learner.batcher import ThetaWindow
from dfd.learner.estimators import estimate
from dfd.learner.optim import SGD, Adam
from dfd.protocol.codec import ThetaMessage, encode_theta, theta_digest
from dfd.protocol.delta import Outcome
from dfd.protocol.errors import INT64_MAX, ProtocolError
from dfd.protocol.noise import NoiseTable
from dfd.protocol.records import Result, signed_seed
from dfd.protocol.replay import (
    MAX_REPLAY_RESULTS,
    MAX_WINDOW,
    REPLAY_FORMAT,
    STATE_FORMAT,
    MissingStateError,
    ReplayDelta,
    ReplayFollower,
    ReplayState,
    _state_digest,
    adam_step,
    apply_replay,
    decode_replay,
    decode_replay_stream,
    decode_state,
    encode_replay,
    encode_state,
    linear_gradient,
    sgd_step,
)
from tests.protocol.fuzz import mutate

D = 64
OBS = 3
INC = 2**62 + 11
WINDOW = 8
NOISE = NoiseTable.in_memory(seed=5, size=1 << 14)


class _Learner:
    """The learner's side: random batches (offsets, coefficients, delayed groups within the last
    WINDOW updates), each update produced by apply_replay and sealed with its digest. With
    ``check_optim`` it also steps dfd.learner.optim's Adam/SGD on the same gradient and checks
    that θ_{u+1} = float32(θ_u + step) is the same bits."""

    def __init__(
        self,
        seed: int,
        optimizer: str = "adam",
        incarnation: int = INC,
        d: int = D,
        check_optim: bool = False,
    ) -> None:
        self.rng = rng = np.random.default_rng(seed)
        self.optimizer = optimizer
        self.d = d
        # magnitudes from 1e-3 to 1e1, so float32 rounding of θ + step really happens
        theta = (rng.standard_normal(d) * 10.0 ** rng.uniform(-3, 1, d)).astype(np.float32)
        theta.flags.writeable = False
        self.msg = ThetaMessage(
            incarnation, 0, theta, np.zeros(OBS, np.float32), np.ones(OBS, np.float32), 5.0
        )
        self.window: dict[int, np.ndarray] = {}
        self.lr, self.beta1, self.beta2, self.eps = 0.01, 0.9, 0.999, 1e-8
        self.moments = (np.zeros(d), np.zeros(d)) if optimizer == "adam" else None
        self.t = 0
        self.opt: Adam | SGD | None = None
        if check_optim:
            self.opt = Adam(d, self.lr, self.beta1, self.beta2, self.eps)
            if optimizer == "sgd":
                self.opt = SGD(d, self.lr)
        self.replays: list[ReplayDelta] = []

    def state(self) -> ReplayState:
        m, v = self.moments if self.moments is not None else (None, None)
        return ReplayState(self.msg, self.optimizer, m, v, self.t, self.window)

    def next_delta(self) -> ReplayDelta:
        rng, u = self.rng, self.msg.update
        n = int(rng.integers(0, 20))
        offsets = rng.integers(0, NOISE.size - self.d, n, endpoint=True)
        coefs = rng.standard_normal(n) * 10.0 ** rng.uniform(-2, 1, n)
        candidates = np.arange(max(0, u - WINDOW + 1), u + 1)
        k = int(rng.integers(0, min(4, candidates.size) + 1))
        groups = np.sort(rng.choice(candidates, k, replace=False))
        mean, std = self.msg.obs_mean, self.msg.obs_std
        if u % 97 == 50:  # observation statistics move now and then
            mean = rng.normal(0, 1, OBS).astype(np.float32)
            std = rng.uniform(0.5, 2, OBS).astype(np.float32)
        t = self.t + 1
        adam = (
            {
                "beta1": self.beta1,
                "beta2": self.beta2,
                "eps": self.eps,
                "bc1": 1.0 - self.beta1**t,
                "bc2": 1.0 - self.beta2**t,
            }
            if self.optimizer == "adam"
            else {}
        )
        return ReplayDelta(
            incarnation=self.msg.incarnation,
            base_update=u,
            num_params=self.d,
            obs_mean=mean,
            obs_std=std,
            obs_clip=5.0,
            optimizer=self.optimizer,
            lr=self.lr,
            divisor=float(max(n, 1)),
            offsets=offsets,
            coefs=coefs,
            group_updates=groups,
            group_coefs=rng.standard_normal(k),
            eval_quota=int(u % 50 == 0),
            **adam,
        )

    def step(self) -> bytes:
        return self.apply(self.next_delta())

    def apply(self, delta: ReplayDelta) -> bytes:
        """θ_{u+1} from an unsealed replay of θ_u; the sealed replay's wire form."""
        nxt, moments = apply_replay(self.msg, delta, self.window, self.moments, NOISE, verify=False)
        if self.opt is not None:
            lookup = {**self.window, self.msg.update: self.msg.theta}
            grad = linear_gradient(
                self.msg.theta,
                lookup,
                NOISE,
                delta.offsets,
                delta.coefs,
                delta.group_updates,
                delta.group_coefs,
                delta.divisor,
            )
            step = self.opt.step(grad)
            expected = (self.msg.theta.astype(np.float64) + step).astype(np.float32)
            assert expected.tobytes() == nxt.theta.tobytes()
        delta = delta.sealed(nxt.digest)
        self.window[self.msg.update] = self.msg.theta
        for old in [j for j in self.window if nxt.update - j >= WINDOW]:
            del self.window[old]
        self.msg, self.moments, self.t = nxt, moments, self.t + 1
        self.replays.append(delta)
        return encode_replay(delta)


def _same_theta(a: ThetaMessage | None, b: ThetaMessage) -> bool:
    assert a is not None
    return (
        (a.incarnation, a.update, a.eval_quota) == (b.incarnation, b.update, b.eval_quota)
        and np.array_equal(a.theta, b.theta)
        and a.theta.tobytes() == b.theta.tobytes()
        and a.obs_mean.tobytes() == b.obs_mean.tobytes()
        and a.obs_std.tobytes() == b.obs_std.tobytes()
        and a.digest == b.digest
    )


# ---------------------------------------------------------------------------- bit-exactness


def test_ten_thousand_updates_reconstruct_bit_for_bit() -> None:
    learner = _Learner(seed=3, check_optim=True)
    follower = ReplayFollower(NOISE, window=WINDOW)
    start = decode_replay_stream(encode_state(learner.state()))
    assert follower.feed(start) is Outcome.ADVANCED and not follower.state_wanted
    for _ in range(10_000):
        msg = decode_replay_stream(learner.step())
        assert isinstance(msg, ReplayDelta)
        assert follower.feed(msg) is Outcome.ADVANCED
        assert _same_theta(follower.current, learner.msg)
    assert follower.replays_applied == 10_000
    assert follower.mismatches == follower.gaps == follower.missing == 0
    assert follower.moments is not None and learner.moments is not None
    assert follower.moments[0].tobytes() == learner.moments[0].tobytes()
    assert follower.moments[1].tobytes() == learner.moments[1].tobytes()
    assert sorted(follower.window) == sorted(learner.window)
    # the run really exercised what it claims to: ν terms, empty batches, moving statistics
    assert sum(r.num_groups for r in learner.replays) > 10_000
    assert any(r.num_results == 0 for r in learner.replays)
    assert len({r.obs_mean.tobytes() for r in learner.replays}) > 50


def test_sgd_replays_reconstruct_bit_for_bit() -> None:
    learner = _Learner(seed=4, optimizer="sgd", check_optim=True)
    follower = ReplayFollower(NOISE, window=WINDOW)
    follower.feed(decode_state(encode_state(learner.state())))
    for _ in range(500):
        assert follower.feed(decode_replay(learner.step())) is Outcome.ADVANCED
        assert _same_theta(follower.current, learner.msg)
    assert follower.moments is None


def test_replay_matches_a_python_float_loop() -> None:
    """Every operation correctly rounded and in the documented order: a per-parameter loop in
    Python floats (C doubles, no fused multiply-add) gives the same bits."""
    rng = np.random.default_rng(8)
    d, u = 7, 5
    theta_u = (rng.standard_normal(d) * 10.0 ** rng.uniform(-3, 2, d)).astype(np.float32)
    window = {j: (theta_u + rng.standard_normal(d).astype(np.float32)) for j in (2, 4)}
    offsets = rng.integers(0, NOISE.size - d, 9)
    coefs = rng.standard_normal(9) * 10.0 ** rng.uniform(-3, 3, 9)
    groups, gcoefs = np.array([2, 4, 5]), rng.standard_normal(3)
    m0, v0 = rng.standard_normal(d), rng.uniform(0, 2, d)
    lr, b1, b2, eps, t = 0.03, 0.8, 0.99, 1e-6, 17
    delta = ReplayDelta(
        incarnation=1,
        base_update=u,
        num_params=d,
        obs_mean=np.zeros(1, np.float32),
        obs_std=np.ones(1, np.float32),
        obs_clip=5.0,
        optimizer="adam",
        lr=lr,
        divisor=9.0,
        offsets=offsets,
        coefs=coefs,
        group_updates=groups,
        group_coefs=gcoefs,
        beta1=b1,
        beta2=b2,
        eps=eps,
        bc1=1.0 - b1**t,
        bc2=1.0 - b2**t,
    )
    msg = ThetaMessage(1, u, theta_u, np.zeros(1, np.float32), np.ones(1, np.float32), 5.0)
    out, (m, v) = apply_replay(msg, delta, window, (m0, v0), NOISE, verify=False)
    thetas = {**window, u: theta_u}
    for j in range(d):
        acc = 0.0
        for o, a in zip(offsets.tolist(), coefs.tolist(), strict=True):
            acc = acc + a * float(NOISE.get(o, d)[j])
        for uk, b in zip(groups.tolist(), gcoefs.tolist(), strict=True):
            acc = acc - b * (float(theta_u[j]) - float(thetas[uk][j]))
        g = acc / 9.0
        mj = b1 * float(m0[j]) + (1.0 - b1) * g
        vj = b2 * float(v0[j]) + (1.0 - b2) * (g * g)
        step = lr * (mj / (1.0 - b1**t)) / (math.sqrt(vj / (1.0 - b2**t)) + eps)
        assert m[j] == mj and v[j] == vj
        assert out.theta[j].tobytes() == np.float32(float(theta_u[j]) + step).tobytes()


def test_linear_gradient_agrees_with_blas() -> None:
    rng = np.random.default_rng(2)
    d, n = 300, 50
    theta_u = rng.standard_normal(d).astype(np.float32)
    window = {3: rng.standard_normal(d).astype(np.float32), 6: theta_u, 1: theta_u * 2}
    offsets = rng.integers(0, NOISE.size - d, n)
    coefs = rng.standard_normal(n)
    groups, gcoefs = np.array([1, 3, 6]), rng.standard_normal(3)
    g = linear_gradient(theta_u, window, NOISE, offsets, coefs, groups, gcoefs, 40.0)
    eps32 = np.stack([NOISE.get(int(o), d) for o in offsets])
    nu = np.stack([theta_u.astype(np.float64) - window[int(u)] for u in groups])
    ref64 = (coefs @ eps32.astype(np.float64) - gcoefs @ nu) / 40.0
    scale = np.abs(ref64).max()
    assert np.abs(g - ref64).max() <= 1e-13 * scale
    # the estimators' form: float32 coefficients times float32 ε through BLAS
    ref32 = ((coefs.astype(np.float32) @ eps32).astype(np.float64) - gcoefs @ nu) / 40.0
    assert 0 < np.abs(g - ref32).max() <= 1e-6 * scale


@pytest.mark.parametrize("method", ["dfd", "es"])
def test_linear_gradient_reproduces_the_learners_estimate(method: str) -> None:
    """The coefficients the learner would send: a_i = σ s_i w_i in the used order, b_k the sum of
    w_i over the results of θ_{u_k}, divisor N (estimators.py: grad = (1/N) Σ w_i λ_i)."""
    rng = np.random.default_rng(5)
    d, u, sigma = 200, 6, 0.05
    window = ThetaWindow(WINDOW)
    thetas = {}
    for j in range(u + 1):
        thetas[j] = (rng.standard_normal(d) * 0.1).astype(np.float32)
        window.push(j, thetas[j])
    results = []
    for _ in range(60):
        uk = u if rng.random() < 0.5 else int(rng.integers(u - 4, u))
        offset = int(rng.integers(0, NOISE.size - d))
        sign = 1 if rng.random() < 0.5 else -1
        results.append(
            Result(float(rng.normal()), signed_seed(offset, sign), int(rng.integers(1, 99)), uk)
        )
    est = estimate(
        method, results, theta_u=thetas[u], update=u, window=window, noise=NOISE, sigma=sigma
    )
    used = [r for r in results if method == "dfd" or r.update == u]
    assert est.used == len(used)
    offsets = [r.seed if r.seed >= 0 else -r.seed - 1 for r in used]
    signs = np.array([1.0 if r.seed >= 0 else -1.0 for r in used])
    coefs = sigma * signs * est.weights_n
    ups = np.array([r.update for r in used])
    groups = np.unique(ups[ups != u]) if method == "dfd" else np.zeros(0, np.int64)
    gcoefs = np.array([est.weights_n[ups == g].sum() for g in groups])
    assert method == "es" or groups.size >= 3
    g = linear_gradient(thetas[u], window, NOISE, offsets, coefs, groups, gcoefs, est.used)
    scale = np.abs(est.grad).max()
    assert np.abs(g - est.grad).max() <= 1e-6 * scale


def test_adam_step_is_the_learners_adam_bit_for_bit() -> None:
    rng = np.random.default_rng(0)
    d = 33
    for lr, b1, b2, eps in [
        (0.01, 0.9, 0.999, 1e-8),
        (0.3, 0.5, 0.9, 1e-3),
        (0.02, 0.0, 0.99, 1e-8),
    ]:
        opt = Adam(d, lr=lr, beta1=b1, beta2=b2, eps=eps)
        m, v = np.zeros(d), np.zeros(d)
        for t in range(1, 1001):
            g = rng.standard_normal(d) * 10.0 ** rng.uniform(-6, 3, d)
            expected = opt.step(g)
            step, m, v = adam_step(
                g, m, v, lr=lr, beta1=b1, beta2=b2, eps=eps, bc1=1.0 - b1**t, bc2=1.0 - b2**t
            )
            assert step.tobytes() == expected.tobytes()
            assert m.tobytes() == opt.m.tobytes() and v.tobytes() == opt.v.tobytes()
    sgd = SGD(d, lr=0.07)
    g = rng.standard_normal(d)
    assert sgd_step(g, lr=0.07).tobytes() == sgd.step(g).tobytes()


def test_adam_step_leaves_its_inputs_alone() -> None:
    g, m, v = np.ones(4), np.full(4, 0.5), np.full(4, 2.0)
    adam_step(g, m, v, lr=0.1, beta1=0.9, beta2=0.99, eps=1e-8, bc1=0.1, bc2=0.01)
    assert m.tolist() == [0.5] * 4 and v.tolist() == [2.0] * 4


def test_linear_gradient_names_the_missing_theta_and_checks_offsets() -> None:
    theta = np.zeros(D, np.float32)
    with pytest.raises(MissingStateError, match="update 7") as info:
        linear_gradient(theta, {6: theta}, NOISE, [], [], [6, 7], [1.0, 1.0], 1.0)
    assert info.value.update == 7
    with pytest.raises(ProtocolError, match="outside a table"):
        linear_gradient(theta, {}, NOISE, [NOISE.size - D + 1], [1.0], [], [], 1.0)
    with pytest.raises(ProtocolError, match="outside a table"):
        linear_gradient(theta, {}, NOISE, [-1], [1.0], [], [], 1.0)
    with pytest.raises(ProtocolError, match="2 offsets but 1 coefs"):
        linear_gradient(theta, {}, NOISE, [0, 1], [1.0], [], [], 1.0)
    with pytest.raises(ProtocolError, match="divisor must be > 0"):
        linear_gradient(theta, {}, NOISE, [], [], [], [], 0.0)
    assert linear_gradient(theta, {}, NOISE, [NOISE.size - D], [2.0], [], [], 4.0).tolist() == (
        (NOISE.get(NOISE.size - D, D).astype(np.float64) * 2.0 / 4.0).tolist()
    )


def test_apply_checks_the_base_the_digest_and_the_moments() -> None:
    learner = _Learner(seed=1)
    base, window = learner.msg, dict(learner.window)
    learner.step()
    delta = learner.replays[-1]
    out, _ = apply_replay(base, delta, window, (np.zeros(D), np.zeros(D)), NOISE)
    assert _same_theta(out, learner.msg)
    with pytest.raises(MissingStateError, match="moments"):
        apply_replay(base, delta, window, None, NOISE)
    with pytest.raises(ProtocolError, match="unsealed"):
        apply_replay(_theta_at(3, 10), ReplayDelta(**_ok_fields()), {}, None, NOISE)
    other = ThetaMessage(INC, 1, base.theta, base.obs_mean, base.obs_std, 5.0)
    with pytest.raises(ProtocolError, match="applied to"):
        apply_replay(other, delta, window, (np.zeros(D), np.zeros(D)), NOISE)
    with pytest.raises(ProtocolError, match="digest"):
        apply_replay(base, delta.sealed(bytes(8)), window, (np.zeros(D), np.zeros(D)), NOISE)
    huge = ReplayDelta(**{**_ok_fields(), "coefs": np.array([1e308, 1e308]), "lr": 1e300})
    with pytest.raises(ProtocolError, match="non-finite"):
        apply_replay(
            _theta_at(3, huge.num_params),
            huge,
            {1: np.ones(10, np.float32)},
            None,
            NOISE,
            verify=False,
        )


# ---------------------------------------------------------------------------- sizes


@pytest.mark.parametrize(
    ("d", "obs_dim", "n", "k", "bound"), [(5318, 11, 40, 3, 0.05), (11984, 105, 400, 8, 0.2)]
)
def test_replay_size(d: int, obs_dim: int, n: int, k: int, bound: float) -> None:
    rng = np.random.default_rng(0)
    u, t = 123_456, 123_457
    delta = ReplayDelta(
        incarnation=int(rng.integers(2**62, INT64_MAX)),
        base_update=u,
        num_params=d,
        obs_mean=rng.standard_normal(obs_dim).astype(np.float32),
        obs_std=rng.uniform(0.5, 2, obs_dim).astype(np.float32),
        obs_clip=5.0,
        optimizer="adam",
        lr=0.01,
        divisor=float(n),
        offsets=rng.integers(0, 2**26 - d, n),
        coefs=rng.standard_normal(n),
        group_updates=np.arange(u - k + 1, u + 1),
        group_coefs=rng.standard_normal(k),
        beta1=0.9,
        beta2=0.999,
        eps=1e-8,
        bc1=1.0 - 0.9**t,
        bc2=1.0 - 0.999**t,
        digest=bytes(8),
    )
    size = len(encode_replay(delta))
    assert size < bound * 4 * d
    assert 16 * n + 16 * k + 8 * obs_dim < size <= 16 * n + 16 * k + 8 * obs_dim + 120


# ---------------------------------------------------------------------------- the wire


def _ok_fields() -> dict:
    return {
        "incarnation": 1,
        "base_update": 3,
        "num_params": 10,
        "obs_mean": np.zeros(2, np.float32),
        "obs_std": np.ones(2, np.float32),
        "obs_clip": 5.0,
        "optimizer": "sgd",
        "lr": 0.5,
        "divisor": 2.0,
        "offsets": np.array([0, 7], np.int64),
        "coefs": np.array([1.5, -2.0]),
        "group_updates": np.array([1, 3], np.int64),
        "group_coefs": np.array([0.25, 4.0]),
    }


def _adam_fields() -> dict:
    adam = {"beta1": 0.9, "beta2": 0.999, "eps": 1e-8, "bc1": 0.1, "bc2": 0.001}
    return {**_ok_fields(), "optimizer": "adam", **adam, "digest": bytes(range(8))}


def _theta_at(update: int, d: int) -> ThetaMessage:
    return ThetaMessage(1, update, np.zeros(d, np.float32), np.zeros(2), np.ones(2), 5.0)


@st.composite
def replays(draw: st.DrawFn) -> ReplayDelta:
    d = draw(st.integers(1, 300))
    o = draw(st.integers(1, 8))
    n = draw(st.integers(0, 30))
    base = draw(st.integers(0, INT64_MAX - 1))
    groups = sorted(draw(st.sets(st.integers(max(0, base - 100), base), max_size=6)))
    finite = st.floats(allow_nan=False, allow_infinity=False)
    adam = draw(st.booleans())
    return ReplayDelta(
        incarnation=draw(st.integers(0, INT64_MAX)),
        base_update=base,
        num_params=d,
        obs_mean=np.array(draw(st.lists(st.floats(-1e6, 1e6), min_size=o, max_size=o))),
        obs_std=np.array(draw(st.lists(st.floats(1e-3, 1e6), min_size=o, max_size=o))),
        obs_clip=draw(st.floats(1e-3, 1e6)),
        optimizer="adam" if adam else "sgd",
        lr=draw(st.floats(1e-9, 1e3)),
        divisor=draw(st.floats(1e-3, 1e6)),
        offsets=np.array(draw(st.lists(st.integers(0, 2**32 - d), min_size=n, max_size=n))),
        coefs=np.array(draw(st.lists(finite, min_size=n, max_size=n))),
        group_updates=np.array(groups, np.int64),
        group_coefs=np.array(draw(st.lists(finite, min_size=len(groups), max_size=len(groups)))),
        beta1=draw(st.floats(0, 0.999)) if adam else 0.0,
        beta2=draw(st.floats(0, 0.999)) if adam else 0.0,
        eps=draw(st.floats(1e-12, 1)) if adam else 0.0,
        bc1=draw(st.floats(1e-6, 1)) if adam else 0.0,
        bc2=draw(st.floats(1e-6, 1)) if adam else 0.0,
        eval_quota=draw(st.integers(0, 100)),
        digest=draw(st.binary(min_size=8, max_size=8)),
    )


_SCALARS = ("incarnation", "base_update", "num_params", "obs_clip", "optimizer", "lr", "divisor")
_ADAM = ("beta1", "beta2", "eps", "bc1", "bc2", "eval_quota", "digest")
_ARRAYS = ("obs_mean", "obs_std", "offsets", "coefs", "group_updates", "group_coefs")


def _same(a: ReplayDelta, b: ReplayDelta) -> bool:
    return all(getattr(a, f) == getattr(b, f) for f in (*_SCALARS, *_ADAM)) and all(
        getattr(a, f).dtype == getattr(b, f).dtype
        and getattr(a, f).tobytes() == getattr(b, f).tobytes()
        for f in _ARRAYS
    )


@settings(max_examples=200)
@given(replays())
def test_round_trip_and_documented_layout(delta: ReplayDelta) -> None:
    data = encode_replay(delta)
    assert _same(decode_replay(data), delta)
    assert isinstance(decode_replay_stream(data), ReplayDelta)
    scalars = [delta.lr, delta.beta1, delta.beta2, delta.eps, delta.bc1, delta.bc2, delta.divisor]
    expected = msgpack.packb(
        [
            REPLAY_FORMAT,
            delta.incarnation,
            delta.base_update,
            delta.eval_quota,
            delta.obs_clip,
            delta.num_params,
            delta.obs_dim,
            0 if delta.optimizer == "adam" else 1,
            np.array(scalars, "<f8").tobytes(),
            delta.offsets.astype("<i8").tobytes(),
            delta.coefs.astype("<f8").tobytes(),
            delta.group_updates.astype("<i8").tobytes(),
            delta.group_coefs.astype("<f8").tobytes(),
            delta.obs_mean.astype("<f4").tobytes() + delta.obs_std.astype("<f4").tobytes(),
            delta.digest,
        ]
    )
    assert data == expected


def test_constructor_validates() -> None:
    ReplayDelta(**_ok_fields())
    ReplayDelta(**_adam_fields())
    ReplayDelta(**{**_ok_fields(), "offsets": [], "coefs": [], "group_updates": []} | _no_groups())
    bad = [
        {"offsets": np.array([0, 1, 2])},
        {"offsets": np.array([0.0, 1.0])},
        {"offsets": np.array([-1, 0])},
        {"offsets": np.array([0, 2**32 - 9])},  # past the largest table for d = 10
        {"offsets": np.zeros((2, 1), np.int64)},
        {"coefs": np.array([1.0, np.nan])},
        {"coefs": np.array([1.0, np.inf])},
        {"coefs": np.array([1, 2])},  # ints
        {"group_updates": np.array([3, 1])},
        {"group_updates": np.array([1, 1])},
        {"group_updates": np.array([1, 4])},  # base_update is 3
        {"group_updates": np.array([-1, 3])},
        {"group_coefs": np.array([1.0])},
        {"divisor": 0.0},
        {"divisor": -1.0},
        {"divisor": math.inf},
        {"lr": 0.0},
        {"lr": math.nan},
        {"optimizer": "rmsprop"},
        {"optimizer": 0},
        {"beta1": 0.9},  # sgd carries no Adam scalars
        {"num_params": 0},
        {"base_update": INT64_MAX},
        {"digest": bytes(7)},
        {"digest": "01234567"},
        {"obs_std": np.array([1.0, 0.0])},
        {"obs_clip": 0.0},
        {"incarnation": -1},
        {"eval_quota": True},
    ]
    for change in bad:
        with pytest.raises(ProtocolError):
            ReplayDelta(**{**_ok_fields(), **change})
    adam_bad = [{"beta1": 1.0}, {"beta2": -0.1}, {"eps": 0.0}, {"bc1": 0.0}, {"bc2": 1.5}]
    for change in adam_bad:
        with pytest.raises(ProtocolError):
            ReplayDelta(**{**_adam_fields(), **change})


def _no_groups() -> dict:
    return {"group_updates": np.zeros(0, np.int64), "group_coefs": np.zeros(0)}


def test_arrays_are_read_only_copies() -> None:
    offsets = np.array([0, 7])
    delta = ReplayDelta(**{**_ok_fields(), "offsets": offsets})
    offsets[0] = 5
    assert delta.offsets.tolist() == [0, 7]
    with pytest.raises(ValueError, match="read-only"):
        delta.coefs[0] = 1.0


def test_malformed_replays_give_clear_errors() -> None:
    good = encode_replay(ReplayDelta(**_adam_fields()))
    fields = msgpack.unpackb(good)

    def with_(i: int, value: object) -> bytes:
        f = list(fields)
        f[i] = value
        return msgpack.packb(f)

    def scalars(j: int, x: float) -> bytes:
        s = np.frombuffer(fields[8], "<f8").copy()
        s[j] = x
        return with_(8, s.tobytes())

    n_big = MAX_REPLAY_RESULTS + 1
    oversized = list(fields)
    oversized[9], oversized[10] = bytes(8 * n_big), bytes(8 * n_big)
    cases = [
        (with_(0, 3), "format 3 is not supported"),
        (with_(0, STATE_FORMAT), "format 5 is not supported"),
        (with_(1, -1), "incarnation"),
        (with_(2, 1.0), "base_update must be an int"),
        (with_(5, 0), "d must be an int in"),
        (with_(6, 3), "obs must be 24 bytes"),
        (with_(7, 2), "optimizer must be an int in"),
        (with_(8, fields[8][:-8]), "scalars must be 56 bytes"),
        (scalars(0, math.nan), "lr must be a finite"),
        (scalars(3, math.inf), "eps must be a finite"),
        (scalars(6, 0.0), "divisor must be > 0"),
        (scalars(4, 0.0), r"bc1 must be in \(0, 1\]"),
        (with_(9, fields[9] + b"\x00"), "offsets must be a multiple of 8 bytes"),
        (with_(9, fields[9][:8]), "coefs must be 8 bytes"),
        (with_(9, np.array([0, -5], "<i8").tobytes()), "offsets must be in"),
        (with_(10, np.array([1.0, math.nan], "<f8").tobytes()), "coefs has non-finite"),
        (with_(11, np.array([3, 1], "<i8").tobytes()), "strictly increasing"),
        (with_(11, np.array([1, 4], "<i8").tobytes()), "strictly increasing"),
        (with_(12, fields[12][:8]), "2 group_updates but 1 group_coefs"),
        (with_(12, np.array([1.0, -math.inf], "<f8").tobytes()), "group_coefs has non-finite"),
        (with_(13, fields[13] + b"\x00"), "obs must be 16 bytes"),
        (with_(14, bytes(9)), "digest must be 8 bytes"),
        (with_(14, "digest"), "digest must be 8 bytes of bin"),
        (msgpack.packb(oversized), "offsets must be a multiple of 8 bytes, at most"),
        (msgpack.packb(fields[:14]), "expected an array of 15 fields"),
        (msgpack.packb([*fields, 0]), "expected an array of 15 fields"),
        (good + b"\x00", "trailing bytes"),
        (b"", "empty"),
    ]
    for data, message in cases:
        with pytest.raises(ProtocolError, match=message):
            decode_replay(data)
    for cut in range(len(good)):
        with pytest.raises(ProtocolError):
            decode_replay(good[:cut])
    for data, message in [(msgpack.packb([7, 1, 2]), "neither a keyframe"), (b"\xc1", "msgpack")]:
        with pytest.raises(ProtocolError, match=message):
            decode_replay_stream(data)
    with pytest.raises(ProtocolError, match="unsealed"):
        encode_replay(ReplayDelta(**_ok_fields()))


def _decode_or_reject(data: bytes) -> object:
    try:
        msg = decode_replay_stream(data)
    except ProtocolError:
        return None
    assert isinstance(msg, (ReplayDelta, ReplayState, ThetaMessage))
    return msg


def test_single_byte_mutations_decode_or_raise_protocol_error() -> None:
    rng = np.random.default_rng(9)
    good = encode_replay(ReplayDelta(**_adam_fields()))
    decoded = 0
    for _ in range(600):
        data = bytearray(good)
        data[int(rng.integers(len(data)))] = int(rng.integers(256))
        try:
            msg = decode_replay(bytes(data))
        except ProtocolError:
            continue
        assert isinstance(msg, ReplayDelta)
        decoded += 1
        _decode_or_reject(bytes(data))
    assert 0 < decoded < 600  # coefficient bytes mutate into valid replays, headers do not


@st.composite
def mutated(draw: st.DrawFn) -> bytes:
    return mutate(draw, encode_replay(draw(replays())))


@settings(max_examples=300)
@given(mutated())
def test_mutated_replays_only_protocol_error(data: bytes) -> None:
    _decode_or_reject(data)


@settings(max_examples=500)
@given(st.binary(max_size=200))
def test_arbitrary_bytes_only_protocol_error(data: bytes) -> None:
    _decode_or_reject(data)
    for decode in (decode_replay, decode_state):
        try:
            decode(data)
        except ProtocolError:
            pass


# ---------------------------------------------------------------------------- the state


def _state(optimizer: str = "adam", window: int = 3, d: int = 20) -> ReplayState:
    rng = np.random.default_rng(1)
    u = 10
    msg = ThetaMessage(
        INC,
        u,
        rng.standard_normal(d).astype(np.float32),
        rng.standard_normal(2).astype(np.float32),
        rng.uniform(0.5, 2, 2).astype(np.float32),
        4.5,
        eval_quota=2,
    )
    win = {u - 1 - j: rng.standard_normal(d).astype(np.float32) for j in range(window)}
    if optimizer == "sgd":
        return ReplayState(msg, "sgd", t=9, window=win)
    return ReplayState(msg, "adam", rng.standard_normal(d), rng.uniform(0, 1, d), 9, win)


def _bytes_equal(x: np.ndarray | None, y: np.ndarray | None) -> bool:
    return x is not None and y is not None and x.tobytes() == y.tobytes()


def _same_state(a: ReplayState, b: ReplayState) -> bool:
    arrays_equal = all(
        (x is None and y is None)
        or (x is not None and y is not None and x.tobytes() == y.tobytes())
        for x, y in ((a.m, b.m), (a.v, b.v))
    )
    return (
        _same_theta(a.message, b.message)
        and a.message.obs_clip == b.message.obs_clip
        and (a.optimizer, a.t) == (b.optimizer, b.t)
        and arrays_equal
        and list(a.window) == list(b.window)
        and all(a.window[u].tobytes() == b.window[u].tobytes() for u in a.window)
    )


@pytest.mark.parametrize(("optimizer", "window"), [("adam", 3), ("sgd", 2), ("adam", 0)])
def test_state_round_trip_and_documented_layout(optimizer: str, window: int) -> None:
    state = _state(optimizer, window)
    data = encode_state(state)
    back = decode_state(data)
    assert _same_state(back, state)
    assert isinstance(decode_replay_stream(data), ReplayState)
    assert list(back.window) == sorted(back.window)
    msg = state.message
    ups = sorted(state.window)
    header = [STATE_FORMAT, INC, 10, 2, 4.5, 20, 2, 0 if optimizer == "adam" else 1, 9]
    blobs = [
        msg.theta.astype("<f4").tobytes(),
        msg.obs_mean.astype("<f4").tobytes() + msg.obs_std.astype("<f4").tobytes(),
        np.array(ups, "<i8").tobytes(),
        b"".join(state.window[u].astype("<f4").tobytes() for u in ups),
        b"" if optimizer == "sgd" else state.m.astype("<f8").tobytes() + state.v.tobytes(),
    ]
    assert data == msgpack.packb([*header, *blobs, _state_digest(tuple(header), blobs)])
    # raw arrays: the size is what they hold plus a small header
    raw = 4 * 20 * (1 + window) + 16 + 8 * window + (16 * 20 if optimizer == "adam" else 0)
    assert raw < len(data) < raw + 80


def test_state_accepts_the_learners_window_and_validates() -> None:
    good = _state()
    tw = ThetaWindow(4)
    for u, theta in good.window.items():
        tw.push(u, theta)
    state = ReplayState(good.message, "adam", good.m, good.v, 9, tw)
    assert _same_state(state, good)
    msg, m, v = good.message, good.m, good.v
    bad = [
        lambda: ReplayState(msg, "adam", None, v),
        lambda: ReplayState(msg, "adam", m, -v),
        lambda: ReplayState(msg, "adam", m[:-1], v),
        lambda: ReplayState(msg, "adam", m.astype(np.float32), v),
        lambda: ReplayState(msg, "adam", np.full_like(m, np.nan), v),
        lambda: ReplayState(msg, "sgd", m, v),
        lambda: ReplayState(msg, "adagrad"),
        lambda: ReplayState(msg, "sgd", t=-1),
        lambda: ReplayState(msg, "sgd", window={10: msg.theta}),  # not older than θ_u
        lambda: ReplayState(msg, "sgd", window={-1: msg.theta}),
        lambda: ReplayState(msg, "sgd", window={3: msg.theta[:-1]}),
        lambda: ReplayState(msg, "sgd", window={3: msg.theta.astype(np.float64)}),
        lambda: ReplayState(msg, "sgd", window={3: np.full_like(msg.theta, np.inf)}),
        lambda: ReplayState(msg, "sgd", window=[(3, msg.theta), (3, msg.theta)]),
        lambda: ReplayState(msg, "sgd", window=[3]),
    ]
    for make in bad:
        with pytest.raises(ProtocolError):
            make()
    big = ThetaMessage(INC, 1000, msg.theta, msg.obs_mean, msg.obs_std, 5.0)
    ReplayState(big, "sgd", window=dict.fromkeys(range(MAX_WINDOW), msg.theta))
    with pytest.raises(ProtocolError, match="over the limit of 256"):
        ReplayState(big, "sgd", window=dict.fromkeys(range(MAX_WINDOW + 1), msg.theta))


def test_malformed_states_give_clear_errors() -> None:
    good = encode_state(_state())
    fields = msgpack.unpackb(good)

    def resealed(i: int, value: object) -> bytes:
        f = list(fields)
        f[i] = value
        f[14] = _state_digest(tuple(f[:9]), f[9:14])
        return msgpack.packb(f)

    def flipped(i: int) -> bytes:
        f = list(fields)
        b = bytearray(f[i])
        b[len(b) // 2] ^= 0x10
        f[i] = bytes(b)
        return msgpack.packb(f)

    ups = np.frombuffer(fields[11], "<i8")
    cases = [
        (flipped(9), "digest does not match"),  # θ
        (flipped(12), "digest does not match"),  # window θs
        (flipped(13), "digest does not match"),  # moments
        (resealed(2, 7), "window update must be an int in"),  # window θs not older than θ_u
        (resealed(11, ups[::-1].tobytes()), "strictly increasing"),
        (resealed(11, bytes(8 * (MAX_WINDOW + 1))), "at most 2048"),
        (resealed(12, fields[12][:-4]), "window_thetas must be 240 bytes, got 236"),
        (resealed(13, fields[13][:-8]), "moments must be 320 bytes"),
        (resealed(13, np.full(40, np.nan, "<f8").tobytes()), "non-finite"),
        (resealed(7, 1), "moments must be 0 bytes"),
        (resealed(9, np.full(20, np.inf, "<f4").tobytes()), "non-finite"),
        (resealed(5, 0), "d must be an int in"),
        (resealed(8, -1), "t must be an int"),
        (resealed(0, REPLAY_FORMAT), "format 4 is not supported"),
        (msgpack.packb(fields[:14]), "expected an array of 15 fields"),
        (good + b"\x00", "trailing bytes"),
    ]
    for data, message in cases:
        with pytest.raises(ProtocolError, match=message):
            decode_state(data)


def test_mutated_states_are_rejected_or_unchanged() -> None:
    rng = np.random.default_rng(4)
    state = _state()
    good = encode_state(state)
    for _ in range(400):
        data = bytearray(good)
        i = int(rng.integers(len(data)))
        data[i] = (data[i] + int(rng.integers(1, 256))) % 256
        try:
            back = decode_state(bytes(data))
        except ProtocolError:
            continue
        assert _same_state(back, state)  # a mutation that decodes changed nothing that counts


@st.composite
def mutated_states(draw: st.DrawFn) -> bytes:
    state = _state(draw(st.sampled_from(["adam", "sgd"])), draw(st.integers(0, 4)))
    return mutate(draw, encode_state(state))


@settings(max_examples=200)
@given(mutated_states())
def test_fuzzed_states_only_protocol_error(data: bytes) -> None:
    _decode_or_reject(data)


# ---------------------------------------------------------------------------- the follower


def _run(n: int, seed: int = 1, incarnation: int = INC) -> tuple[_Learner, list, list]:
    """A learner after n updates: the encoded replays and the state before each of them (states[i]
    is at update i, states[n] the last)."""
    learner = _Learner(seed=seed, incarnation=incarnation)
    states, data = [learner.state()], []
    for _ in range(n):
        data.append(learner.step())
        states.append(learner.state())
    return learner, data, states


def test_follower_needs_a_state_first_and_buffers_replays_until_then() -> None:
    learner, data, states = _run(4)
    f = ReplayFollower(NOISE, window=WINDOW)
    assert f.state_wanted and f.current is None and not f.replayable
    assert f.feed(decode_replay(data[0])) is Outcome.BUFFERED
    assert f.feed(decode_replay(data[1])) is Outcome.BUFFERED
    assert f.current is None and f.state_wanted and f.gaps == 0
    assert f.feed(states[0]) is Outcome.ADVANCED  # the state, then the buffered replays on it
    assert not f.state_wanted and f.current is not None and f.current.update == 2
    assert _same_theta(f.current, states[2].message)
    assert f.feed(decode_replay(data[2])) is Outcome.ADVANCED and f.current.update == 3
    assert f.feed(decode_replay(data[1])) is Outcome.STALE
    assert f.feed(states[1]) is Outcome.STALE  # an older state changes nothing
    assert f.feed(decode_replay(data[3])) is Outcome.ADVANCED
    assert _same_theta(f.current, learner.msg)


def test_follower_dropped_replay_asks_for_a_state_and_catches_up() -> None:
    learner, data, states = _run(30)
    f = ReplayFollower(NOISE, window=WINDOW)
    f.feed(decode_state(encode_state(states[0])))
    for b in data[:10]:
        assert f.feed(decode_replay(b)) is Outcome.ADVANCED
    held = f.current
    # data[10] is lost: data[11] does not follow update 10
    assert f.feed(decode_replay(data[11])) is Outcome.BUFFERED
    assert f.state_wanted and f.gaps == 1 and f.current is held
    for b in data[12:20]:
        assert f.feed(decode_replay(b)) is Outcome.BUFFERED
    assert f.gaps == 1 and f.current is held
    # the state the learner answers with is at update 15: replays 15→16 ... 19→20 drain
    assert f.feed(decode_state(encode_state(states[15]))) is Outcome.ADVANCED
    assert not f.state_wanted and f.current.update == 20
    assert _same_theta(f.current, states[20].message)
    for b in data[20:]:
        assert f.feed(decode_replay(b)) is Outcome.ADVANCED
    assert _same_theta(f.current, learner.msg)
    assert f.mismatches == f.missing == 0


def test_follower_rejects_a_replay_whose_reconstruction_does_not_match() -> None:
    learner, data, states = _run(6)
    f = ReplayFollower(NOISE, window=WINDOW)
    f.feed(states[0])
    for b in data[:3]:
        f.feed(decode_replay(b))
    held = f.current
    fields = msgpack.unpackb(data[3])
    assert len(fields[10]) >= 8  # the replay has a coefficient to corrupt
    coefs = bytearray(fields[10])
    # a_0's sign bit: a valid message, a wrong θ (a flip of its lowest bit may be absorbed when
    # θ_{u+1} is rounded to float32: the θ is then the learner's, only m and v differ by an ulp)
    coefs[7] ^= 0x80
    fields[10] = bytes(coefs)
    corrupt = decode_replay(msgpack.packb(fields))
    assert f.feed(corrupt) is Outcome.MISMATCH
    assert f.mismatches == 1 and f.state_wanted and f.current is held
    assert f.feed(decode_replay(data[4])) is Outcome.BUFFERED
    assert f.feed(states[4]) is Outcome.ADVANCED  # the state at 4; buffered 4→5 applies
    assert f.current.update == 5 and _same_theta(f.current, states[5].message)
    assert f.feed(decode_replay(data[5])) is Outcome.ADVANCED
    assert _same_theta(f.current, learner.msg)


def test_follower_late_joiner_starts_mid_run() -> None:
    learner, data, states = _run(40)
    f = ReplayFollower(NOISE, window=WINDOW)
    for b in data[:25]:  # what it hears before its state query is answered
        f.feed(decode_replay(b))
    assert f.feed(decode_state(encode_state(states[21]))) is Outcome.ADVANCED
    assert f.current.update == 25 and f.states == 1
    for b in data[25:]:
        assert f.feed(decode_replay(b)) is Outcome.ADVANCED
    assert _same_theta(f.current, learner.msg)
    assert f.replays_applied == 40 - 21


def test_follower_new_incarnation_needs_its_state() -> None:
    old, old_data, _ = _run(5)
    new, new_data, new_states = _run(3, seed=2, incarnation=INC + 1)
    f = ReplayFollower(NOISE, window=WINDOW)
    f.feed(old.state())
    assert f.feed(decode_replay(new_data[1])) is Outcome.BUFFERED
    assert f.state_wanted and f.gaps == 1 and f.current.incarnation == INC
    # a new learner's state at update 1 is not "older" than the old learner's update 5
    assert f.feed(new_states[1]) is Outcome.ADVANCED
    assert f.current.incarnation == INC + 1 and f.current.update == 2
    assert f.feed(decode_replay(new_data[2])) is Outcome.ADVANCED
    assert _same_theta(f.current, new.msg)
    assert f.feed(decode_replay(old_data[4])) is Outcome.BUFFERED  # the old learner's last word


def test_follower_missing_window_theta_asks_for_a_state() -> None:
    learner = _Learner(seed=6)
    for _ in range(10):
        learner.step()
    # a state without its window: a replay that looks back cannot be replayed from it
    assert learner.moments is not None
    bare = ReplayState(learner.msg, "adam", *learner.moments, learner.t, {})
    full = learner.state()
    f = ReplayFollower(NOISE, window=WINDOW)
    assert f.feed(bare) is Outcome.ADVANCED and f.replayable
    delta = learner.next_delta()
    while not (delta.num_groups and delta.group_updates[0] < delta.base_update):
        delta = learner.next_delta()  # drawn, not applied: the learner stays at update 10
    data = learner.apply(delta)
    held = f.current
    assert f.feed(decode_replay(data)) is Outcome.BUFFERED
    assert f.missing == 1 and f.state_wanted and f.current is held
    # the state of the same update brings the window; the buffered replay then applies
    assert f.feed(full) is Outcome.ADVANCED
    assert _same_theta(f.current, learner.msg)
    assert not f.state_wanted and f.replays_applied == 1


def test_follower_window_is_bounded() -> None:
    learner, data, states = _run(30)
    f = ReplayFollower(NOISE, window=3)
    f.feed(states[20])
    assert sorted(f.window) == [18, 19]  # the state's 7 older θs, trimmed to the last 3 updates
    applied = 0
    for b in data[20:]:
        applied += f.feed(decode_replay(b)) is Outcome.ADVANCED
        assert sorted(f.window) == [f.current.update - 2, f.current.update - 1][-len(f.window) :]
    assert f.missing > 0 and applied < 10  # replays reaching back 3 or more cannot apply


def test_follower_keyframe_is_evaluable_but_wants_a_state() -> None:
    learner, data, states = _run(6)
    f = ReplayFollower(NOISE, window=WINDOW)
    f.feed(states[0])
    f.feed(decode_replay(data[0]))
    key = decode_replay_stream(encode_theta(states[3].message))
    assert isinstance(key, ThetaMessage)
    assert f.feed(key) is Outcome.ADVANCED
    assert f.current is key and f.state_wanted and not f.replayable
    assert f.feed(states[3].message) is Outcome.STALE
    assert f.feed(decode_replay(data[3])) is Outcome.BUFFERED
    assert f.feed(decode_replay(data[4])) is Outcome.BUFFERED
    assert f.feed(states[3]) is Outcome.ADVANCED  # same update, now replayable: 3→4, 4→5 drain
    assert f.replayable and f.current.update == 5
    assert _same_theta(f.current, states[5].message)


def test_follower_buffer_is_bounded_to_the_newest() -> None:
    learner, data, states = _run(10)
    f = ReplayFollower(NOISE, window=WINDOW, max_buffered=3)
    for b in data:
        f.feed(decode_replay(b))
    assert f.feed(states[7]) is Outcome.ADVANCED  # state at 7; 7→8, 8→9, 9→10 were kept
    assert f.current.update == 10 and _same_theta(f.current, learner.msg)


def test_digest_is_the_keyframes() -> None:
    learner, _, states = _run(2)
    last = learner.replays[-1]
    assert last.digest == theta_digest(learner.msg.theta, last.obs_mean, last.obs_std)
    assert last.digest == states[2].message.digest
