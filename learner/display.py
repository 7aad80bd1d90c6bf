"""The live progress of a run: a rich progress bar on a terminal, plain log lines elsewhere.

`--progress auto` draws the bar when stderr is a terminal and logs a line every
`LOG_EVERY_S` seconds otherwise (a file, a pipe, `docker logs`); `bar` draws it anyway, `log`
never does. The bar counts timesteps against the budget and shows the updates made, the last
evaluation, the env steps per second over the last `RATE_WINDOW_S` seconds and the workers.

While the bar is up, the process's log lines (and anything written to sys.stderr, such as the
output of local workers that the learner forwards) are printed above it, and the terminal is
given back as it was found (cursor shown, bar ended with a newline) however the run ends:
`Progress` is a context manager and closes in every path.
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Callable
from typing import Any, TextIO

from dfd.learner.figures import fmt_count, fmt_return, fmt_sig
from dfd.learner.progress import RATE_WINDOW_S, UpdateRate

log = logging.getLogger(__name__)

LOG_EVERY_S = 5.0
"""Seconds between two plain progress lines."""
BAR_EVERY_S = 0.25
"""Seconds between two updates of the bar's figures (rich redraws it on its own thread)."""

MODES = ("auto", "bar", "log")


class Progress:
    """Shows metrics rows (`update`, `timesteps`, `eval_return`, `workers`) as they are made."""

    def __init__(
        self,
        mode: str,
        total: int,
        *,
        stream: TextIO | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"progress mode must be one of {', '.join(MODES)}, not {mode!r}")
        self.stream = sys.stderr if stream is None else stream
        self.bar = mode == "bar" or (mode == "auto" and _isatty(self.stream))
        self.force_terminal = mode == "bar"
        self.total = total
        self.clock = clock
        self.updates = 0
        self.timesteps = 0
        self.workers = 0
        self.last_eval: float | None = None
        self._rate = UpdateRate(RATE_WINDOW_S)  # of timesteps: env steps per second
        self._last_shown = float("-inf")
        self._rich: Any = None
        self._task: Any = None
        self._rerouted: list[tuple[logging.StreamHandler, Any]] = []
        self._proxy: Any = None

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> Progress:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self) -> None:
        if not self.bar or self._rich is not None:
            return
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            TaskProgressColumn,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )
        from rich.progress import Progress as RichProgress

        console = Console(
            file=self.stream, force_terminal=True if self.force_terminal else None, highlight=False
        )
        self._rich = RichProgress(
            BarColumn(),
            TaskProgressColumn(),
            TextColumn("{task.fields[steps]} steps"),
            TextColumn("{task.fields[updates]} updates"),
            TextColumn("eval {task.fields[eval]}"),
            TextColumn("{task.fields[rate]} env steps/s"),
            TextColumn("{task.fields[workers]} workers"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=console,
            refresh_per_second=4,
            redirect_stdout=False,
            redirect_stderr=self.stream is sys.stderr,
        )
        self._task = self._rich.add_task("train", total=self.total, **self._fields())
        self._rich.start()
        self._reroute_logging(console)

    def close(self) -> None:
        """End the display: the bar's last state stays on screen, the cursor comes back."""
        if self._rich is None:
            return
        rich, self._rich = self._rich, None
        try:
            rich.update(self._task, completed=min(self.timesteps, self.total), **self._fields())
        finally:
            try:
                if self._proxy is not None:
                    self._proxy.flush()
            finally:
                for handler, stream in self._rerouted:
                    handler.setStream(stream)
                self._rerouted, self._proxy = [], None
                rich.stop()

    # ------------------------------------------------------------------ rows
    def show(self, row: dict) -> None:
        now = self.clock()
        self.updates = int(row["update"])
        self.timesteps = int(row["timesteps"])
        self.workers = int(row.get("workers") or 0)
        if row.get("eval_return") is not None:
            self.last_eval = float(row["eval_return"])
        self._rate.add(now, self.timesteps)
        if now - self._last_shown < (BAR_EVERY_S if self.bar else LOG_EVERY_S):
            return
        self._last_shown = now
        if self._rich is not None:
            self._rich.update(
                self._task, completed=min(self.timesteps, self.total), **self._fields()
            )
        elif not self.bar:
            log.info("%s", self.line())

    def rate(self) -> float | None:
        """Env steps per second over the latest rows (None until two rows are apart in time)."""
        per_s, span = self._rate.rate()
        return per_s if span > 0 else None

    def line(self) -> str:
        """The plain progress line (`--progress log`)."""
        f = self._fields()
        pct = 100.0 * min(self.timesteps, self.total) / max(1, self.total)
        return (
            f"{f['steps']} steps ({pct:.1f}%), {f['updates']} updates, eval {f['eval']}, "
            f"{f['rate']} env steps/s, {f['workers']} workers"
        )

    def _fields(self) -> dict[str, str]:
        rate = self.rate()
        return {
            "steps": f"{fmt_count(self.timesteps)}/{fmt_count(self.total)}",
            "updates": fmt_count(self.updates),
            "eval": fmt_return(self.last_eval),
            "rate": fmt_sig(rate),
            "workers": str(self.workers),
        }

    def _reroute_logging(self, console: Any) -> None:
        """Log handlers that write to the bar's stream print above the bar instead (a line written
        under a live bar would be overdrawn or leave a torn copy of it)."""
        from rich.file_proxy import FileProxy

        proxy = self._proxy = FileProxy(console, self.stream)
        for handler in logging.getLogger().handlers:
            if isinstance(handler, logging.StreamHandler) and _same_stream(
                handler.stream, self.stream
            ):
                self._rerouted.append((handler, handler.setStream(proxy)))


def _isatty(stream: TextIO) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def _same_stream(a: Any, b: Any) -> bool:
    if a is b:
        return True
    try:
        return a.fileno() == b.fileno()
    except (AttributeError, ValueError, OSError):
        return False
