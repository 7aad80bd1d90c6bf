"""The learner checkpoint: exact round trip, atomic replacement, refusal of foreign files."""

from __future__ import annotations

import json
import os
import pickle
import zipfile
from pathlib import Path

import numpy as np
import pytest

from dfd.learner import state as state_mod
from dfd.learner.batcher import Batcher, ThetaWindow
from dfd.learner.optim import make_optimizer
from dfd.learner.state import LearnerState, StateError, load_state, restore_rng, save_state
from dfd.protocol.records import Result

D = 50


def build(rng_seed: int = 0):
    """A state taken from live objects mid-run, and those objects."""
    rng = np.random.default_rng(rng_seed)
    opt = make_optimizer("adam", D, 0.01)
    window = ThetaWindow(3)
    theta = rng.normal(size=D).astype(np.float32)
    window.push(0, theta)
    for u in range(1, 6):
        theta = (theta + opt.step(rng.normal(size=D))).astype(np.float32)
        window.push(u, theta)
    batcher = Batcher(batch_size=4, max_staleness=3)
    for i, u in enumerate([5, 4, 3, 5, 5, 2, 4]):
        seed = i * 1000 if i % 2 else -(i * 1000) - 1
        batcher.add(Result(float(rng.normal()) * 1e3, seed, int(rng.integers(1, 1001)), u), 5)
    batcher.add(Result(-0.0, None, 3, 5), 5)
    updates, rows = window.to_arrays()
    rng.normal(size=17)  # advance the stream a little
    s = LearnerState(
        run_id="hopper-α-1",
        incarnation=2**63 - 5,
        update=5,
        timesteps=batcher.budget_timesteps,
        theta=theta,
        optimizer_name="adam",
        optimizer_state=opt.state_dict(),
        window_updates=updates,
        window_thetas=rows,
        obs_count=12345.0,
        obs_mean=rng.normal(size=11),
        obs_m2=rng.uniform(size=11) * 1e4,
        rng_state=json.dumps(rng.bit_generator.state),
        counters=batcher.counters(),
        pending=batcher.pending_results(),
        config=json.dumps({"env_id": "Hopper-v5", "sigma": 0.02, "hidden": [64, 64]}),
        wall_s=1234.5678901234,
    )
    return s, rng, opt, batcher


def assert_same(a: LearnerState, b: LearnerState) -> None:
    for name in LearnerState.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape, name
            assert x.tobytes() == y.tobytes(), name
        elif name == "optimizer_state":
            assert x.keys() == y.keys()
            for k in x:
                if isinstance(x[k], np.ndarray):
                    assert x[k].dtype == y[k].dtype and x[k].tobytes() == y[k].tobytes(), k
                else:
                    assert type(x[k]) is type(y[k]) and x[k] == y[k], k
        else:
            assert type(x) is type(y) and x == y, name


def test_round_trip_is_exact_and_resumes_the_same_run(tmp_path: Path) -> None:
    s, rng, opt, batcher = build()
    path = tmp_path / "learner.npz"
    save_state(path, s)
    loaded = load_state(path)
    assert_same(s, loaded)
    assert [r.seed for r in loaded.pending] == [r.seed for r in s.pending]

    # the RNG continues the same stream
    resumed_rng = restore_rng(loaded.rng_state)
    np.testing.assert_array_equal(resumed_rng.normal(size=100), rng.normal(size=100))
    assert resumed_rng.integers(0, 2**62) == rng.integers(0, 2**62)

    # the optimizer continues identically
    resumed_opt = make_optimizer(loaded.optimizer_name, D, 0.5)
    resumed_opt.load_state_dict(loaded.optimizer_state)
    grads = np.random.default_rng(9).normal(size=(5, D))
    for g in grads:
        assert resumed_opt.step(g).tobytes() == opt.step(g).tobytes()

    # the window and the batcher pick up where they were
    window = ThetaWindow.from_arrays(3, loaded.window_updates, loaded.window_thetas)
    assert window.updates() == [2, 3, 4, 5]
    resumed = Batcher(batch_size=4, max_staleness=3)
    resumed.restore(loaded.pending, loaded.counters, loaded.timesteps)
    assert resumed.take(5) == batcher.take(5)
    assert resumed.counters() == batcher.counters()


def test_empty_window_and_pending_round_trip(tmp_path: Path) -> None:
    s, *_ = build()
    s.window_updates = np.zeros(0, dtype=np.int64)
    s.window_thetas = np.zeros((0, 0), dtype=np.float32)
    s.pending = []
    save_state(tmp_path / "s.npz", s)
    assert_same(s, load_state(tmp_path / "s.npz"))


def test_file_uses_no_pickles(tmp_path: Path) -> None:
    s, *_ = build()
    save_state(tmp_path / "s.npz", s)
    with np.load(tmp_path / "s.npz", allow_pickle=False) as archive:
        for name in archive.files:
            assert archive[name].dtype != object


def test_save_replaces_atomically_and_leaves_no_temp_files(tmp_path: Path) -> None:
    first, *_ = build(0)
    second, *_ = build(1)
    path = tmp_path / "learner.npz"
    save_state(path, first)
    save_state(path, second)
    assert_same(second, load_state(path))
    assert os.listdir(tmp_path) == ["learner.npz"]


def test_failed_save_keeps_the_old_checkpoint(tmp_path: Path, monkeypatch) -> None:
    old, *_ = build(0)
    new, *_ = build(1)
    path = tmp_path / "learner.npz"
    save_state(path, old)

    def fail(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(state_mod.os, "replace", fail)
    with pytest.raises(OSError, match="disk full"):
        save_state(path, new)
    monkeypatch.undo()
    assert_same(old, load_state(path))
    assert os.listdir(tmp_path) == ["learner.npz"]


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"theta": np.zeros(D)}, "float32"),
        ({"window_thetas": np.zeros((4, D + 1), dtype=np.float32)}, "dimension"),
        ({"window_updates": np.array([0, 2, 1, 3])}, "increasing"),
        ({"config": "{not json"}, "config"),
        ({"rng_state": json.dumps({"bit_generator": "Mersenne"})}, "bit generator"),
        ({"counters": {"accepted": 1.5}}, "counter"),
        ({"optimizer_state": {"m": np.array(["x"])}}, "numeric"),
        ({"update": -1}, "update"),
        ({"last_grad": np.zeros(D + 1)}, "last_grad"),
        ({"last_grad": np.full(D, np.nan)}, "last_grad"),
        ({"last_grad": np.zeros(D, np.float32)}, "last_grad"),
    ],
)
def test_invalid_state_is_not_saved(tmp_path: Path, change: dict, match: str) -> None:
    s, *_ = build()
    for key, value in change.items():
        setattr(s, key, value)
    with pytest.raises(StateError, match=match):
        save_state(tmp_path / "s.npz", s)
    assert os.listdir(tmp_path) == []


def test_pickled_object_arrays_are_refused(tmp_path: Path) -> None:
    s, *_ = build()
    save_state(tmp_path / "good.npz", s)
    with np.load(tmp_path / "good.npz", allow_pickle=False) as archive:
        arrays = {name: archive[name] for name in archive.files}
    arrays["theta"] = np.array([{"payload": "would run on load"}], dtype=object)
    np.savez(tmp_path / "evil.npz", **arrays)  # savez pickles object arrays
    with pytest.raises(StateError, match="pickle"):
        load_state(tmp_path / "evil.npz")


def test_a_plain_pickle_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "state.pkl"
    path.write_bytes(pickle.dumps({"theta": [1.0, 2.0]}))
    with pytest.raises(StateError):
        load_state(path)


def test_foreign_and_corrupt_files_are_refused(tmp_path: Path) -> None:
    s, *_ = build()
    good = tmp_path / "good.npz"
    save_state(good, s)
    data = good.read_bytes()

    cases = {
        "empty": b"",
        "garbage": b"definitely not a checkpoint" * 10,
        "truncated": data[: len(data) // 2],
    }
    flipped = bytearray(data)
    with zipfile.ZipFile(good) as z:
        info = z.getinfo("theta.npy")
    middle = info.header_offset + 30 + len(info.filename) + 128 + info.file_size // 2
    flipped[middle] ^= 0xFF
    cases["flipped byte"] = bytes(flipped)
    for name, content in cases.items():
        path = tmp_path / f"{name}.npz"
        path.write_bytes(content)
        with pytest.raises(StateError):
            load_state(path)

    np.savez(tmp_path / "other.npz", weights=np.zeros(3))
    with pytest.raises(StateError, match="meta"):
        load_state(tmp_path / "other.npz")
    np.save(tmp_path / "bare.npy", np.zeros(3))
    with pytest.raises(StateError, match="single array"):
        load_state(tmp_path / "bare.npy")
    with pytest.raises(FileNotFoundError):
        load_state(tmp_path / "missing.npz")


def rewrite(src: Path, dst: Path, **changes) -> None:
    with np.load(src, allow_pickle=False) as archive:
        arrays = {name: archive[name] for name in archive.files}
    arrays.update(changes)
    arrays = {k: v for k, v in arrays.items() if v is not None}
    np.savez(dst, allow_pickle=False, **arrays)


def test_inconsistent_files_are_refused(tmp_path: Path) -> None:
    s, *_ = build()
    good = tmp_path / "good.npz"
    save_state(good, s)
    with np.load(good, allow_pickle=False) as archive:
        meta = json.loads(str(archive["meta"]))
    bad_meta = {
        "format": {**meta, "format": "something-else"},
        "version": {**meta, "version": 99},
        "keys": {k: v for k, v in meta.items() if k != "wall_s"},
        "type": {**meta, "incarnation": "seven"},
    }
    for name, m in bad_meta.items():
        rewrite(good, tmp_path / f"{name}.npz", meta=np.array(json.dumps(m)))
    rewrite(good, tmp_path / "dtype.npz", theta=np.zeros(D))
    rewrite(good, tmp_path / "missing.npz", obs_m2=None)
    rewrite(good, tmp_path / "extra.npz", surprise=np.zeros(1))
    rewrite(good, tmp_path / "pending.npz", pending_length=np.zeros(2, dtype=np.int64))
    # the right shape, but a length of 0 is not a valid result
    zero_lengths = np.zeros(len(s.pending), dtype=np.int64)
    rewrite(good, tmp_path / "result.npz", pending_length=zero_lengths)
    expected = {
        "format": "format tag",
        "version": "version",
        "keys": "keys",
        "type": "incarnation",
        "dtype": "theta",
        "missing": "missing entry",
        "extra": "unexpected entry",
        "pending": "pending",
        "result": "pending result",
    }
    for name, match in expected.items():
        with pytest.raises(StateError, match=match):
            load_state(tmp_path / f"{name}.npz")
