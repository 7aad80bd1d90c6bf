"""What `dfd-learner status` shows, from what it heard: pure, no Zenoh and no clock.

Two sources per run: the learner's answer on ``learner_status`` (:class:`LearnerStatus`), and the
status reports every worker process puts every 2 s (:class:`WorkerStatus`). A worker's env steps
per second is the difference of the env steps of its first and last report within the window
over the seconds between their arrivals; with one report there is no rate yet. Reports and
answers that do not decode are counted, never shown.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from dfd.protocol.errors import ProtocolError
from dfd.protocol.keys import Keys, run_id_of_key
from dfd.protocol.runconfig import RunConfig
from dfd.protocol.status import LearnerStatus, WorkerStatus, decode_status

FORGET_S = 60.0
"""A worker silent for this long leaves the view (with --watch; workers report every 2 s)."""
MAX_WORKERS = 10_000
"""Workers tracked at once; reports of further workers are counted as dropped."""
_MAX_REPORTS = 64


@dataclass(frozen=True)
class WorkerRow:
    worker_id: str
    busy: float
    """Busy fraction of the last report (since the report before it)."""
    envs: int
    env_steps: int
    episodes: int
    env_steps_per_s: float | None
    """None until two reports arrived within the window."""
    last_seen_s: float
    """Seconds since the last report arrived."""


@dataclass(frozen=True)
class RunView:
    run_id: str
    config: RunConfig | None
    """The run config the learner serves, None if it did not answer."""
    learner: LearnerStatus | None
    """The learner's status, None if it did not answer (not running, or an older version)."""
    workers: tuple[WorkerRow, ...]

    @property
    def env_id(self) -> str | None:
        if self.learner is not None:
            return self.learner.env_id
        return None if self.config is None else self.config.env_id

    @property
    def method(self) -> str | None:
        if self.learner is not None:
            return self.learner.method
        return None if self.config is None else self.config.method


class FleetWindow:
    """Every worker's recent status reports, by run, from which the rows are made."""

    def __init__(self, window_s: float) -> None:
        if not window_s > 0:
            raise ValueError(f"window_s must be > 0, got {window_s}")
        self.window_s = window_s
        self._reports: dict[tuple[str, str], deque[tuple[float, WorkerStatus]]] = {}
        self.malformed = 0
        """Reports that did not decode, or came on a key that names no worker."""
        self.dropped = 0
        """Reports of workers beyond MAX_WORKERS."""

    def observe(self, key: str, payload: bytes, t: float) -> None:
        """A report that arrived at time `t` on `key` (``dfd/<run>/status/<worker>``)."""
        try:
            run_id = run_id_of_key(key)
            worker_id = Keys(run_id).worker_id_of(key)
            status = decode_status(payload)
        except ProtocolError:
            self.malformed += 1
            return
        self.add(run_id, worker_id, status, t)

    def add(self, run_id: str, worker_id: str, status: WorkerStatus, t: float) -> None:
        reports = self._reports.get((run_id, worker_id))
        if reports is None:
            if len(self._reports) >= MAX_WORKERS:
                self.forget(t)
                if len(self._reports) >= MAX_WORKERS:
                    self.dropped += 1
                    return
            reports = self._reports[(run_id, worker_id)] = deque(maxlen=_MAX_REPORTS)
        if reports and status.env_steps < reports[-1][1].env_steps:
            reports.clear()  # the process started over (a new engine for a restarted learner)
        reports.append((t, status))

    def forget(self, now: float) -> None:
        """Drop the workers silent for FORGET_S."""
        for key in [k for k, r in self._reports.items() if now - r[-1][0] > FORGET_S]:
            del self._reports[key]

    def runs(self) -> set[str]:
        return {run for run, _ in self._reports}

    def reports(self, run_id: str) -> dict[str, int]:
        """Reports within the window of each worker of `run_id` (as of its last report)."""
        out = {}
        for (run, worker), r in self._reports.items():
            if run == run_id:
                last = r[-1][0]
                out[worker] = sum(1 for t, _ in r if t >= last - self.window_s)
        return out

    def rows(self, run_id: str, now: float) -> tuple[WorkerRow, ...]:
        out = []
        for (run, worker), reports in sorted(self._reports.items()):
            if run != run_id:
                continue
            t1, last = reports[-1]
            recent = [(t, s) for t, s in reports if t >= t1 - self.window_s]
            t0, first = recent[0]
            rate = None
            if t1 > t0:
                rate = (last.env_steps - first.env_steps) / (t1 - t0)
            out.append(
                WorkerRow(
                    worker_id=worker,
                    busy=last.busy,
                    envs=last.envs,
                    env_steps=last.env_steps,
                    episodes=last.episodes,
                    env_steps_per_s=rate,
                    last_seen_s=max(0.0, now - t1),
                )
            )
        return tuple(out)


def build_views(
    configs: Mapping[str, RunConfig],
    learners: Mapping[str, LearnerStatus],
    fleet: FleetWindow,
    now: float,
    run_id: str = "",
) -> list[RunView]:
    """One view per run that anything was heard of (only `run_id`'s if given), sorted by id."""
    runs = set(configs) | set(learners) | fleet.runs()
    if run_id:
        runs &= {run_id}
    return [
        RunView(run, configs.get(run), learners.get(run), fleet.rows(run, now))
        for run in sorted(runs)
    ]


def complete(views: Iterable[RunView], fleet: FleetWindow) -> bool:
    """Whether every worker a learner counts has reported twice (rates for all): a one-shot
    status need not wait out its window then. Runs without a learner's answer never are."""
    for view in views:
        if view.learner is None:
            return False
        twice = sum(1 for n in fleet.reports(view.run_id).values() if n >= 2)
        if twice < view.learner.workers:
            return False
    return True


# ---------------------------------------------------------------------- text


def _num(x: float | None, digits: int = 1) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


def render_plain(views: list[RunView], malformed: int = 0, dropped: int = 0) -> str:
    """Plain text, one fact per line and bare numbers, for pipes and scripts."""
    lines: list[str] = []
    for v in views:
        lines.append(f"run {v.run_id}  env {v.env_id or '-'}  method {v.method or '-'}")
        s = v.learner
        if s is None:
            why = "answers its config only" if v.config is not None else "did not answer"
            lines.append(f"  learner       {why}")
        else:
            rate = f"{s.updates_per_s:.2f} (last {s.rate_window_s:.0f} s)"
            lines.append(f"  updates/s     {rate if s.rate_window_s > 0 else '-'}")
            lines.append(f"  updates       {s.update}")
            share = s.timesteps / s.total_timesteps
            lines.append(f"  timesteps     {s.timesteps} of {s.total_timesteps} ({share:.1%})")
            if s.eval_return is None:
                lines.append("  last eval     -")
            else:
                lines.append(
                    f"  last eval     {s.eval_return:.2f} at {s.eval_timesteps} timesteps "
                    f"(update {s.eval_update})"
                )
            lines.append(f"  workers       {s.workers} alive, {len(v.workers)} reporting")
        if v.workers:
            lines.append(
                f"  {'worker':<32} {'busy':>5} {'envs':>5} {'env_steps/s':>12} {'last_seen_s':>12}"
            )
            for w in v.workers:
                lines.append(
                    f"  {w.worker_id:<32} {w.busy:>5.2f} {w.envs:>5d} "
                    f"{_num(w.env_steps_per_s):>12} {w.last_seen_s:>12.1f}"
                )
        else:
            lines.append("  no worker status reports")
    lines += _notes(malformed, dropped)
    return "\n".join(lines)


def _notes(malformed: int, dropped: int) -> list[str]:
    notes = []
    if malformed:
        notes.append(f"ignored {malformed} malformed status report(s) or answer(s)")
    if dropped:
        notes.append(f"ignored reports of {dropped} worker(s) beyond {MAX_WORKERS}")
    return notes


def render_rich(views: list[RunView], malformed: int = 0, dropped: int = 0):
    """The same as tables, for a terminal."""
    from rich.console import Group
    from rich.table import Table
    from rich.text import Text

    runs = Table(title="dfd runs", title_justify="left")
    for name, justify in (
        ("run", "left"),
        ("env", "left"),
        ("method", "left"),
        ("updates/s", "right"),
        ("updates", "right"),
        ("timesteps", "right"),
        ("last eval (at timesteps)", "right"),
        ("workers", "right"),
    ):
        runs.add_column(name, justify=justify)
    parts: list = [runs]
    for v in views:
        s = v.learner
        if s is None:
            why = "config only" if v.config is not None else "no answer"
            runs.add_row(v.run_id, v.env_id or "-", v.method or "-", why, "-", "-", "-", "-")
        else:
            ev = "-" if s.eval_return is None else f"{s.eval_return:,.1f} ({s.eval_timesteps:,})"
            runs.add_row(
                v.run_id,
                s.env_id,
                s.method,
                f"{s.updates_per_s:.2f}" if s.rate_window_s > 0 else "-",
                f"{s.update:,}",
                f"{s.timesteps:,} / {s.total_timesteps:,}",
                ev,
                f"{s.workers}",
            )
        workers = Table(title=f"workers of {v.run_id}", title_justify="left")
        for name in ("worker", "busy", "envs", "env steps/s", "last seen"):
            workers.add_column(name, justify="left" if name == "worker" else "right")
        for w in v.workers:
            rate = "-" if w.env_steps_per_s is None else f"{w.env_steps_per_s:,.0f}"
            workers.add_row(
                w.worker_id, f"{w.busy:.0%}", str(w.envs), rate, f"{w.last_seen_s:.1f} s ago"
            )
        if not v.workers:
            workers.add_row("no status reports", "", "", "", "")
        parts.append(workers)
    parts += [Text(n, style="yellow") for n in _notes(malformed, dropped)]
    return Group(*parts)
