"""learner/display.py: the bar on a terminal, plain lines elsewhere, and a terminal given back."""

from __future__ import annotations

import io
import logging

import pytest

from dfd.learner import display as display_mod
from dfd.learner.display import Progress

HIDE, SHOW = "\x1b[?25l", "\x1b[?25h"


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def rows(n: int, clock: Clock, *, steps_per_s: int = 100, evals: dict | None = None):
    """n metrics rows one second apart, `steps_per_s` timesteps each."""
    for u in range(1, n + 1):
        clock.t += 1.0
        ev = (evals or {}).get(u)
        yield {"update": u, "timesteps": u * steps_per_s, "eval_return": ev, "workers": 2}


@pytest.fixture
def root_handler():
    """A root log handler on a stream of the test's, removed afterwards."""
    stream = io.StringIO()
    handler = logging.StreamHandler(stream)
    handler.setFormatter(logging.Formatter("%(message)s"))
    root = logging.getLogger()
    old_level = root.level
    root.addHandler(handler)
    root.setLevel(logging.INFO)
    yield handler, stream
    root.removeHandler(handler)
    root.setLevel(old_level)


def test_log_mode_writes_a_plain_line_every_few_seconds(caplog):
    clock = Clock()
    caplog.set_level(logging.INFO, logger=display_mod.__name__)
    with Progress("log", 10_000, stream=io.StringIO(), clock=clock) as p:
        assert not p.bar
        for row in rows(12, clock, evals={3: 12.345}):
            p.show(row)
    lines = [r.getMessage() for r in caplog.records if r.name == display_mod.__name__]
    # rows at t = 1..12 s: shown at 1, 6 and 11 (every LOG_EVERY_S = 5 s)
    assert len(lines) == 3, lines
    assert lines[0] == "100/10,000 steps (1.0%), 1 updates, eval -, - env steps/s, 2 workers"
    assert lines[1] == "600/10,000 steps (6.0%), 6 updates, eval 12.3, 100 env steps/s, 2 workers"
    assert lines[2].startswith("1,100/10,000 steps (11.0%), 11 updates, eval 12.3, 100 env")


def test_auto_is_plain_lines_off_a_terminal():
    assert not Progress("auto", 10, stream=io.StringIO()).bar
    assert Progress("bar", 10, stream=io.StringIO()).bar
    with pytest.raises(ValueError, match="progress mode"):
        Progress("fancy", 10)


def test_the_rate_is_over_the_latest_seconds():
    clock = Clock()
    p = Progress("log", 10**9, stream=io.StringIO(), clock=clock)
    assert p.rate() is None
    for row in rows(30, clock, steps_per_s=100):
        p.show(row)
    assert p.rate() == pytest.approx(100.0)
    # then twice as fast: after a window's worth of rows only the new pace counts
    ts = 3000
    for _ in range(int(display_mod.RATE_WINDOW_S) + 2):
        clock.t += 1.0
        ts += 200
        p.show({"update": 99, "timesteps": ts, "eval_return": None, "workers": 2})
    assert p.rate() == pytest.approx(200.0)


def test_bar_draws_the_figures_prints_logs_above_and_gives_the_terminal_back(root_handler):
    handler, _ = root_handler
    screen = io.StringIO()
    handler.setStream(screen)  # the log handler writes where the bar is drawn, like stderr
    clock = Clock()
    with Progress("bar", 2_000, stream=screen, clock=clock) as p:
        assert p.bar
        for row in rows(12, clock, evals={4: 198.59943943903437}):
            p.show(row)
            if row["update"] == 5:
                logging.getLogger("dfd.test").info("a log line while the bar is up")
        assert handler.stream is not screen, "log lines must go through the bar's console"
    out = screen.getvalue()
    assert handler.stream is screen, "the handler's stream is put back"
    assert HIDE in out and out.rstrip("\n").endswith(SHOW), repr(out[-200:])
    assert "a log line while the bar is up" in out
    last = out[out.rfind("a log line") :]
    for text in ("1,200/2,000 steps", "12 updates", "eval 198.6", "100 env steps/s", "2 workers"):
        assert text in last, (text, last)
    assert "198.599" not in out


def test_bar_closes_when_the_run_fails(root_handler):
    handler, _ = root_handler
    screen = io.StringIO()
    handler.setStream(screen)
    clock = Clock()
    with (
        pytest.raises(RuntimeError, match="boom"),
        Progress("bar", 100, stream=screen, clock=clock) as p,
    ):
        for row in rows(3, clock):
            p.show(row)
        raise RuntimeError("boom")
    out = screen.getvalue()
    assert out.rstrip("\n").endswith(SHOW)
    assert handler.stream is screen
    p.close()  # a second close does nothing
    assert screen.getvalue() == out
