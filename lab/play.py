"""`dfd-learner play`: run a run's policy as a worker evaluates it, print its episodes, record them.

The policy is θ of the run's checkpoint (the θ workers evaluate, the one ``eval_return`` measured)
acting with its mean action (paper appendix A.1: evaluation uses the mean), on observations
standardized and clipped exactly as a worker does for that θ (appendix A.2): with the mean and std
the learner broadcast with it (the checkpoint's ``obs_snapshot``) and the run's ``obs_clip``. The
network, the θ layout and the normalization are the protocol's own (:class:`~dfd.protocol.policy.
Policy`, :func:`~dfd.protocol.normalizer.normalize`); the env is ``gym.make(env_id)``, which the
worker's fast envs reproduce bit for bit (tests/worker/test_fastenv.py), so a return printed here
is one a worker would report for the same reset seed.

What the run directory must hold (the learner's contract, learner/state.py and learner/service.py):
``checkpoint.npz`` for θ and the observation statistics, ``config.toml`` for the env, the policy
kind and its hidden layers, and ``obs_clip``. Anything missing, garbled or inconsistent (a θ whose
length is not the policy's) is a :class:`PlayError` with a one-line message.

Video: the env renders ``rgb_array`` frames through MuJoCo's offscreen OpenGL, headless, with the
backend named by ``MUJOCO_GL`` or else the first of EGL and OSMesa that can render here. Each
candidate is tried in a child interpreter first: PyOpenGL binds its platform once per process, so
a backend that fails in this process could not be replaced by another one. Frames are the one after
each reset and one after every step, so an episode of T steps gives T + 1 of them (a .gif above 50
fps keeps every k-th: :func:`gif_timing`). Rendering is the cost: with Mesa's software renderer
(llvmpipe, no GPU) a MuJoCo frame takes a few tenths of a second whatever its size.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dfd.learner.options import LearnerOptions, OptionError, PlayOptions
from dfd.learner.service import CHECKPOINT, CONFIG
from dfd.learner.state import StateError, load_state
from dfd.protocol.errors import ProtocolError
from dfd.protocol.normalizer import RunningStat, normalize
from dfd.protocol.policy import Policy, PolicySpec

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = [
    "GIF_MAX_FPS",
    "Episode",
    "PlayError",
    "RunPolicy",
    "choose_gl_backend",
    "gif_timing",
    "load_run_policy",
    "play",
    "rollout",
]

GIF_MAX_FPS = 50.0
"""GIF delays are whole hundredths of a second and viewers slow any delay under 2 down to 10, so a
.gif plays at most 50 frames per second: above that it keeps every k-th frame of each episode."""

GL_CANDIDATES = ("egl", "osmesa")
"""Headless backends tried in this order when MUJOCO_GL is not set."""
GL_BACKENDS = ("egl", "osmesa", "glfw")
"""The MUJOCO_GL values gymnasium's MuJoCo renderer can use (glfw needs a display)."""
_MUJOCO_GL_ACCEPTED = (
    *GL_BACKENDS,
    "glx",
    "disable",
    "disabled",
    "off",
    "false",
    "0",
    "enable",
    "enabled",
    "on",
    "true",
    "1",
)
"""What ``import mujoco`` accepts in MUJOCO_GL on Linux; anything else makes the import fail."""

_GL_PROBE = (
    "import mujoco\n"
    "model = mujoco.MjModel.from_xml_string('<mujoco/>')\n"
    "renderer = mujoco.Renderer(model, 16, 16)\n"
    "renderer.render()\n"
    "renderer.close()\n"
)
GL_PROBE_TIMEOUT_S = 120.0


class PlayError(Exception):
    """Something `play` cannot do, with a one-line message a user can act on."""


@dataclass(frozen=True)
class RunPolicy:
    """A run's policy as its workers evaluate θ: everything a rollout needs."""

    env_id: str
    spec: PolicySpec
    theta_d: np.ndarray
    """float32 (d,): the checkpoint's θ."""
    obs_mean: np.ndarray
    """float32 (obs_dim,): the mean broadcast with θ."""
    obs_std: np.ndarray
    """float32 (obs_dim,): the std broadcast with θ."""
    obs_clip: float
    update: int
    """The update that made θ."""
    checkpoint: Path


@dataclass(frozen=True)
class Episode:
    seed: int
    """The seed of the episode's env.reset."""
    ret: float
    """The env's own return (the sum of its rewards, no training shift)."""
    length: int


def load_run_policy(source: Path) -> RunPolicy:
    """The policy of a run directory, or of a checkpoint file beside its config.toml."""
    source = Path(source)
    if source.is_dir():
        ckpt = source / CHECKPOINT
        if not ckpt.is_file():
            raise PlayError(
                f"{source}: no {CHECKPOINT} (not a run directory, or its learner has not "
                "written a checkpoint yet)"
            )
    elif source.exists():
        ckpt = source
    else:
        raise PlayError(f"{source}: no such run directory or checkpoint file")
    config_path = ckpt.parent / CONFIG
    if not config_path.is_file():
        raise PlayError(f"{ckpt.parent}: no {CONFIG} (the run's env and policy are read from it)")
    try:
        state = load_state(ckpt)
    except StateError as exc:  # its message names the file
        raise PlayError(_one_line(exc)) from None
    except OSError as exc:
        raise PlayError(f"{ckpt}: {_one_line(exc)}") from None
    opts = _read_run_options(config_path)

    env = _make_env(opts.env, where=str(config_path))
    try:
        try:
            spec = PolicySpec.from_spaces(
                opts.resolved_policy, env.observation_space, env.action_space, opts.hidden
            )
        except ProtocolError as exc:
            raise PlayError(f"{config_path}: {exc}") from None
    finally:
        env.close()
    if state.theta.shape != (spec.num_params,):
        raise PlayError(
            f"{ckpt}: θ has {state.theta.shape[0]} parameters, but {CONFIG}'s policy "
            f"({spec.kind} {_hidden_text(spec.hidden)} on {opts.env}) has {spec.num_params}: "
            "the two files are not of one run"
        )
    mean, std = _obs_stats(state, spec.obs_dim, ckpt)
    return RunPolicy(
        env_id=opts.env,
        spec=spec,
        theta_d=state.theta,
        obs_mean=mean,
        obs_std=std,
        obs_clip=opts.obs_clip,
        update=state.update,
        checkpoint=ckpt,
    )


def _read_run_options(path: Path) -> LearnerOptions:
    """The options of config.toml that say which policy θ fills (other keys are not needed)."""
    from dfd.learner.options import parse_batch_size, parse_int_list

    try:
        data = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise PlayError(f"{path}: {_one_line(exc)}") from None
    except tomllib.TOMLDecodeError as exc:
        raise PlayError(f"{path}: not valid TOML: {_one_line(exc)}") from None
    env = data.get("env")
    if not isinstance(env, str) or not env:
        raise PlayError(f"{path}: no env id (the key env)")
    d = LearnerOptions()
    try:
        obs_clip = data.get("obs-clip", d.obs_clip)
        if isinstance(obs_clip, bool) or not isinstance(obs_clip, (int, float)):
            raise OptionError(f"obs-clip must be a number, got {obs_clip!r}")
        if not 0 < obs_clip < math.inf:
            raise OptionError(f"obs-clip must be > 0, got {obs_clip!r}")
        policy = data.get("policy", d.policy)
        if not isinstance(policy, str):
            raise OptionError(f"policy must be a string, got {policy!r}")
        opts = LearnerOptions(
            env=env,
            policy=policy,
            batch_size=parse_batch_size(data.get("batch-size", d.batch_size)),
            hidden=parse_int_list(data.get("hidden", d.hidden)),
            obs_clip=float(obs_clip),
        )
        if opts.resolved_policy not in ("gaussian-mlp", "mlp", "linear"):
            raise OptionError(f"unknown policy {policy!r}")
    except (OptionError, TypeError, ValueError) as exc:
        raise PlayError(f"{path}: {_one_line(exc)}") from None
    return opts


def _obs_stats(state: Any, obs_dim: int, ckpt: Path) -> tuple[np.ndarray, np.ndarray]:
    """The mean and std the learner sent with θ: its snapshot, or (checkpoints without one) the
    same derivation from the running moments (the initial 0 and 1 until it has two rows)."""
    try:
        extra = json.loads(state.config) if state.config else {}
        if isinstance(extra, dict) and "obs_snapshot" in extra:
            mean, std = (np.array(x, dtype=np.float32) for x in extra["obs_snapshot"])
        elif state.obs_count > 1:
            stat = RunningStat.from_moments(state.obs_count, state.obs_mean, state.obs_m2)
            mean, std = stat.mean.astype(np.float32), stat.std.astype(np.float32)
        else:
            mean, std = np.zeros(obs_dim, np.float32), np.ones(obs_dim, np.float32)
    except (ValueError, TypeError, ProtocolError) as exc:
        raise PlayError(f"{ckpt}: unreadable observation statistics: {_one_line(exc)}") from None
    if mean.shape != (obs_dim,) or std.shape != (obs_dim,):
        raise PlayError(
            f"{ckpt}: observation statistics of shape {mean.shape}, the env's observations "
            f"have {obs_dim} entries"
        )
    if not (np.isfinite(mean).all() and np.isfinite(std).all() and (std > 0).all()):
        raise PlayError(f"{ckpt}: observation statistics are not finite with std > 0")
    return mean, std


def rollout(
    policy: Policy,
    run: RunPolicy,
    env: Any,
    seed: int,
    max_steps: int = 0,
    on_frame: Callable[[np.ndarray], None] | None = None,
    frame_every: int = 1,
) -> Episode:
    """One episode of the mean action from ``env.reset(seed=seed)`` until it terminates, is
    truncated, or has run ``max_steps`` steps (0: no cap of its own).

    ``on_frame`` gets ``env.render()`` of frame i for i = 0, k, 2k, ... (k = ``frame_every``),
    frame 0 being the state after the reset and frame i the state after step i: an episode of T
    steps gives ⌈(T + 1) / k⌉ frames. Frames in between are not rendered at all."""
    obs, _ = env.reset(seed=seed)
    if on_frame is not None:
        on_frame(env.render())
    ret = 0.0
    length = 0
    while True:
        x = normalize(obs, run.obs_mean, run.obs_std, run.obs_clip)
        obs, reward, terminated, truncated, _ = env.step(policy.act(x, None))
        ret += float(reward)
        length += 1
        if on_frame is not None and length % frame_every == 0:
            on_frame(env.render())
        if terminated or truncated or length == max_steps:
            return Episode(seed=seed, ret=ret, length=length)


# ---------------------------------------------------------------------- OpenGL for rendering


def check_mujoco_gl(environ: dict[str, str] | os._Environ = os.environ) -> None:
    """PlayError if MUJOCO_GL holds a value with which ``import mujoco`` itself fails."""
    value = environ.get("MUJOCO_GL", "").strip().lower()
    if value and value not in _MUJOCO_GL_ACCEPTED:
        raise PlayError(
            f"MUJOCO_GL={environ['MUJOCO_GL']!r} is not a MuJoCo OpenGL backend "
            f"({', '.join(GL_BACKENDS)}); unset it to let play pick a headless one"
        )


def probe_gl(backend: str, environ: dict[str, str] | os._Environ = os.environ) -> str | None:
    """None if MuJoCo renders offscreen with MUJOCO_GL=backend here, else why not (one line)."""
    env = {**environ, "MUJOCO_GL": backend}
    try:
        done = subprocess.run(
            [sys.executable, "-c", _GL_PROBE],
            env=env,
            stdin=subprocess.DEVNULL,
            capture_output=True,
            text=True,
            timeout=GL_PROBE_TIMEOUT_S,
        )
    except subprocess.TimeoutExpired:
        return f"no frame within {GL_PROBE_TIMEOUT_S:.0f} s"
    if done.returncode == 0:
        return None
    lines = [ln.strip() for ln in done.stderr.splitlines() if ln.strip()]
    # The exception's own line: the last one that names an error (libraries log after it).
    for line in reversed(lines):
        if "Error" in line.split(":")[0] or "Exception" in line.split(":")[0]:
            return line
    return lines[-1] if lines else f"exit code {done.returncode}"


def choose_gl_backend(
    environ: dict[str, str] | os._Environ = os.environ,
    probe: Callable[[str], str | None] | None = None,
) -> str:
    """The MUJOCO_GL backend to render with: MUJOCO_GL's own if set (it must work), else the
    first of :data:`GL_CANDIDATES` that renders here. PlayError, naming each failure, if none."""
    probe = probe or (lambda name: probe_gl(name, environ))
    check_mujoco_gl(environ)
    given = environ.get("MUJOCO_GL", "").strip().lower()
    if given:
        if given not in GL_BACKENDS:
            raise PlayError(
                f"--video: MUJOCO_GL={environ['MUJOCO_GL']!r} cannot render frames; use one of "
                f"{', '.join(GL_BACKENDS)}, or unset it"
            )
        why = probe(given)
        if why is not None:
            raise PlayError(f"--video: no offscreen OpenGL with MUJOCO_GL={given}: {why}")
        return given
    failures = []
    for name in GL_CANDIDATES:
        why = probe(name)
        if why is None:
            return name
        failures.append(f"{name}: {why}")
    raise PlayError(
        "--video: no offscreen OpenGL here (" + "; ".join(failures) + "); install EGL "
        "(Debian: libegl1 libegl-mesa0) or OSMesa (libosmesa6), or set MUJOCO_GL"
    )


# ---------------------------------------------------------------------- video files


def gif_timing(fps: float) -> tuple[int, int]:
    """(k, delay in hundredths of a second): a .gif of an env at ``fps`` keeps every k-th frame,
    shown for the delay, so that it plays at about real time and at most :data:`GIF_MAX_FPS`."""
    k = max(1, math.ceil(fps / GIF_MAX_FPS - 1e-9))
    delay_cs = max(2, round(100.0 * k / fps))
    return k, delay_cs


class _VideoFile:
    """Frames into a temporary file beside ``path``, renamed onto it by :meth:`finish`."""

    def __init__(self, path: Path, fps: float) -> None:
        self.path = path
        self.suffix = path.suffix.lower()
        self.tmp = path.with_name(f".{path.stem}.part{self.suffix}")
        self.frames = 0
        """Frames written to the file."""
        self.shape: tuple[int, ...] | None = None
        if self.suffix == ".gif":
            self.keep_every, delay_cs = gif_timing(fps)
            self.fps = 100.0 / delay_cs
            self._delay_ms = 10 * delay_cs
            self._gif: list[np.ndarray] = []
            self._writer = None
        else:
            import imageio.v2 as iio

            self.keep_every = 1
            self.fps = fps
            self._writer = iio.get_writer(
                self.tmp,
                format="FFMPEG",
                mode="I",
                fps=fps,
                codec="libx264",
                macro_block_size=2,  # the size is even (checked): frames are never rescaled
                ffmpeg_log_level="error",
            )

    def add(self, frame: Any) -> None:
        if self.shape is None:
            if not (
                isinstance(frame, np.ndarray)
                and frame.ndim == 3
                and frame.shape[2] == 3
                and frame.dtype == np.uint8
            ):
                got = getattr(frame, "shape", type(frame).__name__)
                raise PlayError(f"--video: the env rendered {got}, not an RGB frame")
            self.shape = frame.shape
        if self._writer is not None:
            self._writer.append_data(frame)
        else:
            self._gif.append(frame.copy())
        self.frames += 1

    def finish(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        else:
            import imageio.v3 as iio

            iio.imwrite(
                self.tmp,
                self._gif,
                plugin="pillow",
                extension=".gif",
                duration=self._delay_ms,
                loop=0,
            )
            self._gif = []
        os.replace(self.tmp, self.path)

    def discard(self) -> None:
        try:
            if self._writer is not None:
                self._writer.close()
        except Exception:  # already failing: the first error is the one reported
            pass
        self.tmp.unlink(missing_ok=True)


def _check_video_libraries(suffix: str) -> None:
    need = ["imageio"] + (["imageio_ffmpeg"] if suffix == ".mp4" else [])
    missing = [m for m in need if importlib.util.find_spec(m) is None]
    if missing:
        raise PlayError(
            f"--video needs {' and '.join(m.replace('_', '-') for m in missing)}: "
            "pip install 'dfd[video]'"
        )


# ---------------------------------------------------------------------- the command


def play(opts: PlayOptions, *, echo: Callable[[str], None]) -> list[Episode]:
    """Run ``opts.episodes`` episodes of the run's mean policy; ``echo`` gets the report's lines
    (one per episode as it ends, then the mean, then the video). PlayError for what a user must
    fix."""
    check_mujoco_gl()
    run = load_run_policy(opts.source)
    video_path = Path(opts.video) if opts.video is not None else None
    backend = None
    if video_path is not None:
        _check_video_libraries(video_path.suffix.lower())
        if _is_mujoco(run.env_id):
            backend = choose_gl_backend()
            os.environ["MUJOCO_GL"] = backend  # gymnasium's renderer reads it when it starts
        env = _make_env(
            run.env_id,
            where="--video",
            render_mode="rgb_array",
            width=opts.width,
            height=opts.height,
        )
    else:
        env = _make_env(run.env_id, where=str(run.checkpoint.parent / CONFIG))
    video = None
    try:
        policy = Policy(run.spec, run.theta_d, env.action_space.low, env.action_space.high)
        echo(
            f"{run.env_id}: θ of update {run.update} from {run.checkpoint} "
            f"({run.spec.kind} {_hidden_text(run.spec.hidden)}, mean action)"
        )
        if video_path is not None:
            fps = opts.fps or float(env.metadata.get("render_fps") or 0) or 30.0
            try:
                video = _VideoFile(video_path, fps)
            except Exception as exc:  # imageio raises its own types for a writer it cannot open
                raise PlayError(f"--video {video_path}: {_one_line(exc)}") from None
        episodes = []
        for i in range(opts.episodes):
            try:
                ep = rollout(
                    policy,
                    run,
                    env,
                    opts.seed + i,
                    opts.max_steps,
                    video.add if video is not None else None,
                    video.keep_every if video is not None else 1,
                )
            except PlayError:
                raise
            except Exception as exc:
                if video is not None and video.shape is None:  # the first render failed
                    raise PlayError(
                        f"--video: {run.env_id} cannot render: {_one_line(exc)}"
                    ) from None
                raise
            episodes.append(ep)
            echo(f"episode {i + 1} (seed {ep.seed}): return {ep.ret:.1f}, length {ep.length}")
        returns = [e.ret for e in episodes]
        lengths = [e.length for e in episodes]
        echo(
            f"mean of {len(episodes)}: return {np.mean(returns):.1f} ± {np.std(returns):.1f}, "
            f"length {np.mean(lengths):.1f}"
        )
        if video is not None:
            try:
                video.finish()
            except Exception as exc:  # a full disk, or an encoder that gave up
                raise PlayError(f"--video {video_path}: {_one_line(exc)}") from None
            h, w = video.shape[:2] if video.shape else (opts.height, opts.width)
            via = f", MUJOCO_GL={backend}" if backend else ""
            echo(f"video: {video_path}, {video.frames} frames of {w}x{h} at {video.fps:g} fps{via}")
            video = None
        return episodes
    finally:
        if video is not None:
            video.discard()
        env.close()


def _make_env(env_id: str, *, where: str, **kwargs: Any) -> Any:
    import gymnasium as gym

    try:
        return gym.make(env_id, **kwargs)
    except Exception as exc:  # gymnasium raises many types for unknown ids and bad kwargs
        raise PlayError(f"{where}: cannot make env {env_id!r}: {_one_line(exc)}") from None


def _is_mujoco(env_id: str) -> bool:
    """Whether ``env_id`` is a MuJoCo env (rendered through MUJOCO_GL)."""
    import gymnasium as gym

    spec = gym.spec(env_id)
    entry = spec.entry_point if isinstance(spec.entry_point, str) else ""
    return "mujoco" in entry


def _hidden_text(hidden: tuple[int, ...]) -> str:
    return ",".join(map(str, hidden)) if hidden else "no hidden layer"


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text or type(exc).__name__
