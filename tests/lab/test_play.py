"""`dfd.lab.play` without a run: GIF timing, the choice of an OpenGL backend, play's options.

The backend choice is driven with a stand-in for the probe (which backends "render"), so its order
and its messages are checked on any machine; the probe itself runs for real on EGL, once as this
machine has it and once with EGL's vendor library hidden. tests/integration/test_play.py plays a
real run.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import pytest

from dfd.lab.play import (
    GIF_MAX_FPS,
    PlayError,
    check_mujoco_gl,
    choose_gl_backend,
    gif_timing,
    probe_gl,
)
from dfd.learner.options import OptionError, PlayOptions


@pytest.mark.parametrize(
    ("fps", "expected"),
    [(25, (1, 4)), (50, (1, 2)), (20, (1, 5)), (125, (3, 2)), (500, (10, 2)), (67, (2, 3))],
)
def test_gif_timing(fps: float, expected: tuple[int, int]) -> None:
    assert gif_timing(fps) == expected


@pytest.mark.parametrize("fps", [1, 10, 24, 30, 33.3, 60, 66.7, 100, 125, 240, 1000])
def test_gif_plays_at_most_50_fps_and_close_to_real_time(fps: float) -> None:
    k, delay_cs = gif_timing(fps)
    shown_fps = 100 / delay_cs
    assert delay_cs >= 2 and shown_fps <= GIF_MAX_FPS
    assert k == 1 or fps / (k - 1) > GIF_MAX_FPS  # no frame dropped that 50 fps could show
    # a kept frame is shown for its k steps within half a centisecond
    assert abs(delay_cs / 100 - k / fps) <= 0.005 or delay_cs == 2


def _probe(works: set[str], calls: list[str]):
    def probe(name: str) -> str | None:
        calls.append(name)
        return None if name in works else f"{name} is missing"

    return probe


def test_backend_egl_first_then_osmesa_when_mujoco_gl_is_unset() -> None:
    calls: list[str] = []
    assert choose_gl_backend({}, _probe({"egl", "osmesa"}, calls)) == "egl"
    assert calls == ["egl"]
    calls.clear()
    assert choose_gl_backend({}, _probe({"osmesa"}, calls)) == "osmesa"
    assert calls == ["egl", "osmesa"]


def test_no_backend_names_every_failure_and_what_to_install() -> None:
    with pytest.raises(PlayError) as err:
        choose_gl_backend({}, _probe(set(), []))
    message = str(err.value)
    assert "egl: egl is missing" in message and "osmesa: osmesa is missing" in message
    assert "libegl1" in message and "libosmesa6" in message and "\n" not in message


def test_a_given_backend_is_used_alone_and_must_work() -> None:
    calls: list[str] = []
    assert choose_gl_backend({"MUJOCO_GL": "OSMesa"}, _probe({"osmesa"}, calls)) == "osmesa"
    assert calls == ["osmesa"]
    with pytest.raises(PlayError, match="MUJOCO_GL=egl: egl is missing"):
        choose_gl_backend({"MUJOCO_GL": "egl"}, _probe({"osmesa"}, []))
    with pytest.raises(PlayError, match="cannot render frames"):
        choose_gl_backend({"MUJOCO_GL": "disable"}, _probe({"egl"}, []))


@pytest.mark.parametrize("value", ["bogus", "EGL2", "wgl"])
def test_a_mujoco_gl_that_breaks_import_mujoco_is_refused(value: str) -> None:
    with pytest.raises(PlayError, match="not a MuJoCo OpenGL backend"):
        check_mujoco_gl({"MUJOCO_GL": value})


@pytest.mark.parametrize("value", ["", "egl", "osmesa", "glfw", "disable", "0"])
def test_values_import_mujoco_accepts_pass(value: str) -> None:
    check_mujoco_gl({"MUJOCO_GL": value})


def test_probe_renders_with_egl_here_and_fails_without_its_driver() -> None:
    assert probe_gl("egl", os.environ) is None
    hidden = {**os.environ, "__EGL_VENDOR_LIBRARY_FILENAMES": "/nonexistent/egl.json"}
    why = probe_gl("egl", hidden)
    assert why is not None and "EGL" in why and "\n" not in why


def test_play_options_validate(tmp_path: Path) -> None:
    ok = PlayOptions(source=tmp_path, video=tmp_path / "a.gif", width=65, height=47)
    assert ok.validate() is ok
    bad = [
        PlayOptions(episodes=0),
        PlayOptions(max_steps=-1),
        PlayOptions(fps=math.inf),
        PlayOptions(width=0),
        PlayOptions(video=tmp_path / "a.webm"),
        PlayOptions(video=tmp_path / "a.mp4", width=65),
        PlayOptions(video=tmp_path / "missing" / "a.mp4"),
    ]
    for opts in bad:
        with pytest.raises(OptionError):
            opts.validate()
