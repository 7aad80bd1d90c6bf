"""`dfd-learner play` on a real run: a learner and a worker over Zenoh on 127.0.0.1 train Hopper-v5
for a small budget; then the command line plays the run's checkpoint.

What play promises, and how each is checked:
- it runs the run's θ with the mean action and the observation statistics broadcast with θ:
  the printed returns and lengths equal a rollout recomputed here from the checkpoint's arrays,
  with a forward pass written out in the test from the θ layout (W then b per layer, tanh), the
  policy kind taken from summary.json rather than from config.toml (which play reads);
- episode i starts from env.reset(seed=SEED + i);
- --video writes the episodes rendered offscreen: read back, an .mp4 has one frame after each reset
  and one per step, of height × width × 3, and rendering does not change a single return; a .gif
  shows its frames for whole hundredths of a second (every third frame of Hopper's 125 fps);
- a missing or garbled run directory, bad options and a machine without usable OpenGL each give
  one line `dfd-learner: error: ...` and exit code 2, and leave no video file behind.
"""

from __future__ import annotations

import io
import json
import math
import os
import re
import shutil
import subprocess
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from dfd.learner.state import load_state
from tests.integration.helpers import SMALL_NOISE, cli, free_port

ENV = "Hopper-v5"
HIDDEN = (8,)
TRAIN_S = 600.0
"""Bound on the training run: only a hang reaches it."""
PLAY_S = 300.0
EPISODE_RE = re.compile(r"^episode (\d+) \(seed (\d+)\): return (-?\d+\.\d), length (\d+)$")

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished real run: learner + 1 worker process over TCP, --batch-size 8 (so the policy is
    the paper's gaussian-mlp, whose mean action play must take), 15k timesteps."""
    root = tmp_path_factory.mktemp("play")
    run = root / "hopper"
    port = free_port()
    cmd = cli(
        "dfd-learner", "serve", "--env", ENV, "--local-workers", "1", "--envs-per-worker", "2",
        "--total-timesteps", "15000", "--batch-size", "8", "--hidden", ",".join(map(str, HIDDEN)),
        "--noise-size", str(SMALL_NOISE), "--eval-every", "2", "--eval-episodes", "2",
        "--run-dir", str(run), "--listen", f"tcp/127.0.0.1:{port}", "--progress", "log",
    )  # fmt: skip
    log = root / "learner.log"
    with log.open("w") as out:
        done = subprocess.run(
            cmd, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, timeout=TRAIN_S
        )
    assert done.returncode == 0, log.read_text()[-3000:]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["completed"] and summary["updates"] >= 5, summary
    return run


def _play(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        cli("dfd-learner", "play", *args),
        capture_output=True,
        text=True,
        stdin=subprocess.DEVNULL,
        timeout=PLAY_S,
        env=env,
    )


def _episodes(stdout: str) -> list[tuple[int, int, str, int]]:
    """(index, seed, return as printed, length) of each episode line."""
    out = []
    for line in stdout.splitlines():
        m = EPISODE_RE.match(line)
        if m:
            out.append((int(m[1]), int(m[2]), m[3], int(m[4])))
    return out


def _reference(run_dir: Path, seeds: list[int], max_steps: int = 0) -> list[tuple[float, int]]:
    """(return, length) per seed, recomputed from the checkpoint without dfd's policy code."""
    state = load_state(run_dir / "checkpoint.npz")
    kind = json.loads((run_dir / "summary.json").read_text())["policy"]
    mean_o, std_o = (np.array(x, np.float32) for x in json.loads(state.config)["obs_snapshot"])
    env = gym.make(ENV)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    sizes = [obs_dim, *HIDDEN, 2 * act_dim if kind == "gaussian-mlp" else act_dim]
    theta, at, layers = state.theta, 0, []
    for fan_in, fan_out in zip(sizes[:-1], sizes[1:], strict=True):
        W = theta[at : at + fan_in * fan_out].reshape(fan_in, fan_out)
        at += fan_in * fan_out
        layers.append((W, theta[at : at + fan_out]))
        at += fan_out
    assert at == theta.size, "θ does not have the layout the test expects"
    low = env.action_space.low.astype(np.float32)
    high = env.action_space.high.astype(np.float32)
    out = []
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        ret, length = 0.0, 0
        while True:
            x = (obs.astype(np.float64) - mean_o.astype(np.float64)) / std_o.astype(np.float64)
            h = np.clip(x, -5.0, 5.0).astype(np.float32)[None, :]
            for W, b in layers:
                h = np.tanh(h @ W + b)
            action = np.clip(h[0, :act_dim], low, high)  # gaussian-mlp: the means come first
            obs, reward, terminated, truncated, _ = env.step(action)
            ret += float(reward)
            length += 1
            if terminated or truncated or length == max_steps:
                break
        out.append((ret, length))
    env.close()
    return out


def _one_error_line(done: subprocess.CompletedProcess) -> str:
    assert done.returncode == 2, (done.returncode, done.stdout, done.stderr)
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("dfd-learner: error: "), done.stderr
    return lines[0]


def test_the_run_trained_its_policy_and_its_observation_statistics(run_dir: Path) -> None:
    """Guards the other tests: a θ of update 0 or identity statistics would make them weak."""
    state = load_state(run_dir / "checkpoint.npz")
    mean_o, std_o = json.loads(state.config)["obs_snapshot"]
    assert state.update >= 5
    assert np.abs(np.array(mean_o)).max() > 0.01 and np.abs(np.array(std_o) - 1).max() > 0.01


def test_play_prints_each_episode_of_the_mean_policy_and_their_mean(run_dir: Path) -> None:
    done = _play(str(run_dir), "--episodes", "3", "--seed", "7")
    assert done.returncode == 0, done.stderr
    printed = _episodes(done.stdout)
    expected = _reference(run_dir, [7, 8, 9])
    assert [(i, s) for i, s, _, _ in printed] == [(1, 7), (2, 8), (3, 9)]
    assert [(r, n) for _, _, r, n in printed] == [(f"{r:.1f}", n) for r, n in expected]
    returns = [r for r, _ in expected]
    lengths = [n for _, n in expected]
    mean_line = (
        f"mean of 3: return {np.mean(returns):.1f} ± {np.std(returns):.1f}, "
        f"length {np.mean(lengths):.1f}"
    )
    assert mean_line in done.stdout.splitlines()
    update = load_state(run_dir / "checkpoint.npz").update
    assert done.stdout.splitlines()[0].startswith(f"{ENV}: θ of update {update} from ")
    # the checkpoint file itself (beside its config.toml) plays the same episodes
    again = _play(str(run_dir / "checkpoint.npz"), "--episodes", "3", "--seed", "7")
    assert again.returncode == 0, again.stderr
    assert _episodes(again.stdout) == printed


def test_mp4_has_a_frame_per_step_of_the_requested_size(run_dir: Path, tmp_path: Path) -> None:
    video = tmp_path / "hopper.mp4"
    args = ("--episodes", "2", "--seed", "3", "--max-steps", "12")
    done = _play(str(run_dir), *args, "--video", str(video), "--width", "64", "--height", "48")
    assert done.returncode == 0, done.stderr
    expected = _reference(run_dir, [3, 4], max_steps=12)
    assert [(r, n) for _, _, r, n in _episodes(done.stdout)] == [
        (f"{r:.1f}", n) for r, n in expected
    ], "rendering changed an episode"
    import imageio.v2 as iio

    reader = iio.get_reader(video)
    try:
        frames = list(reader.iter_data())
        fps = reader.get_meta_data()["fps"]
    finally:
        reader.close()
    n_frames = sum(n + 1 for _, n in expected)
    assert len(frames) == n_frames
    assert all(f.shape == (48, 64, 3) and f.dtype == np.uint8 for f in frames)
    assert fps == pytest.approx(gym.make(ENV).metadata["render_fps"])
    assert f"video: {video}, {n_frames} frames of 64x48 at " in done.stdout
    assert len({f.tobytes() for f in frames}) > 1, "every frame is the same picture"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["hopper.mp4"]


def test_gif_keeps_every_third_frame_of_125_fps_at_whole_centiseconds(
    run_dir: Path, tmp_path: Path
) -> None:
    video = tmp_path / "hopper.gif"
    args = ("--episodes", "2", "--max-steps", "10", "--width", "40", "--height", "30")
    done = _play(str(run_dir), *args, "--video", str(video))
    assert done.returncode == 0, done.stderr
    lengths = [n for _, _, _, n in _episodes(done.stdout)]
    assert lengths == [n for _, n in _reference(run_dir, [0, 1], max_steps=10)]
    # 125 fps: every 3rd frame (0, 3, 6, 9 of an episode's 11), shown 2/100 s (50 fps)
    written = sum(math.ceil((n + 1) / 3) for n in lengths)
    assert f"video: {video}, {written} frames of 40x30 at 50 fps" in done.stdout
    import imageio.v3 as iio

    frames = iio.imread(video, index=None, mode="RGB", plugin="pillow")
    assert frames.ndim == 4 and frames.shape[1:] == (30, 40, 3)
    # Pillow merges a frame identical to the one before into its delay: the time shown is exact
    meta = [iio.immeta(video, index=i, plugin="pillow") for i in range(len(frames))]
    durations = [m["duration"] for m in meta]
    assert 1 <= len(frames) <= written and sum(durations) == 20 * written


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda run, tmp: tmp / "nothing-here", "no such run directory or checkpoint file"),
        (lambda run, tmp: tmp, "no checkpoint.npz"),
        (lambda run, tmp: _copy(run, tmp, drop="config.toml"), "no config.toml"),
        (lambda run, tmp: _copy(run, tmp, checkpoint=b"not a zip"), "not a readable learner"),
        (lambda run, tmp: _copy(run, tmp, checkpoint=_half(run)), "not a readable learner"),
        (lambda run, tmp: _copy(run, tmp, checkpoint=_npz(x=np.zeros(3))), "no 'meta' entry"),
        (lambda run, tmp: _copy(run, tmp, config='env = "Hopper-v5\n'), "not valid TOML"),
        (lambda run, tmp: _copy(run, tmp, config='env = "NoSuchEnv-v0"\n'), "cannot make env"),
        (lambda run, tmp: _copy(run, tmp, config=_config_with(run, "hidden = [16]")), "not of one"),
    ],
    ids=[
        "missing",
        "empty-dir",
        "no-config",
        "garbage-checkpoint",
        "truncated-checkpoint",
        "foreign-npz",
        "bad-toml",
        "unknown-env",
        "other-policy",
    ],
)
def test_a_missing_or_garbled_run_is_one_error_line(run_dir, tmp_path, make, message) -> None:
    error = _one_error_line(_play(str(make(run_dir, tmp_path))))
    assert message in error


def _copy(run: Path, tmp: Path, *, drop=None, checkpoint=None, config=None) -> Path:
    dst = tmp / "copy"
    shutil.copytree(run, dst)
    if drop:
        (dst / drop).unlink()
    if checkpoint is not None:
        (dst / "checkpoint.npz").write_bytes(checkpoint)
    if config is not None:
        (dst / "config.toml").write_text(config)
    return dst


def _half(run: Path) -> bytes:
    data = (run / "checkpoint.npz").read_bytes()
    return data[: len(data) // 2]


def _npz(**arrays: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _config_with(run: Path, line: str) -> str:
    key = line.split("=")[0].strip()
    kept = [x for x in (run / "config.toml").read_text().splitlines() if not x.startswith(key)]
    return "\n".join([*kept, line]) + "\n"


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--episodes", "0"), "--episodes must be >= 1"),
        (("--video", "out.avi"), "--video must end in .mp4 or .gif"),
        (("--video", "out.mp4", "--width", "65"), "must be even for .mp4"),
        (("--video", "no/such/dir/out.gif"), "no directory"),
        (("--fps", "-1"), "--fps must be > 0"),
    ],
)
def test_bad_options_are_one_error_line(run_dir, tmp_path, args, message) -> None:
    done = subprocess.run(
        cli("dfd-learner", "play", str(run_dir), *args),
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=PLAY_S,
    )
    assert message in _one_error_line(done)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("extra_env", "message"),
    [
        ({"MUJOCO_GL": "bogus"}, "MUJOCO_GL='bogus' is not a MuJoCo OpenGL backend"),
        # EGL with no vendor library to load: what a machine without a GL driver sees
        (
            {"MUJOCO_GL": "egl", "__EGL_VENDOR_LIBRARY_FILENAMES": "/nonexistent/egl.json"},
            "no offscreen OpenGL with MUJOCO_GL=egl",
        ),
    ],
    ids=["invalid-name", "egl-without-driver"],
)
def test_no_usable_opengl_is_one_error_line(run_dir, tmp_path, extra_env, message) -> None:
    video = tmp_path / "out.mp4"
    done = _play(str(run_dir), "--video", str(video), env={**os.environ, **extra_env})
    assert message in _one_error_line(done)
    assert list(tmp_path.iterdir()) == []
