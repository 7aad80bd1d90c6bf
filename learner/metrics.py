"""RUN_DIR/metrics.jsonl, and with `--tensorboard DIR` the same rows as TensorBoard scalars.

Every metrics row of a run goes through one `MetricsLog`: the service's loop (service.py) and the
virtual-time cluster (lab/sim.py) both write with it, so metrics.jsonl and the TensorBoard view of
a run hold the same numbers, row for row.

TensorBoard side (`TensorBoardScalars`), in DIR/RUN_ID (`LearnerOptions.resolved_tensorboard_dir`):

- one event per row, with a scalar for each field whose value is a JSON number; null, true/false
  and strings are skipped. Values are stored as TensorBoard stores scalars, as 32-bit floats;
- the step is the row's ``timesteps``; a row without one (the final evaluations written at exit)
  takes the step of the last row that had one;
- tags follow the field names (`scalar_tag`): ``eval_X`` → ``eval/X`` (``eval/return``,
  ``eval/update``), ``workers`` → ``workers/count``, ``worker_X`` → ``workers/X``, every other
  field F → ``train/F`` (``train/batch_size``, ``train/lr``, ``train/delayed_fraction``, ...);
- written by a background thread and flushed to disk at least every second, so a running
  TensorBoard sees rows as they come; closing the log flushes the rest;
- each start opens a new event file whose first event is TensorBoard's "session start" at the
  first step it will write (0 for a new run, the checkpoint's timesteps + 1 for a resumed one):
  TensorBoard then hides what earlier files in that directory hold from that step on — the rows
  a killed learner wrote past its last checkpoint, which the resumed run computes again, or a
  former run of the same run id.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import Any

FLUSH_S = 1
"""Longest time a written row waits before its event reaches the file."""


def scalar_tag(field: str) -> str:
    """The TensorBoard tag of a metrics.jsonl field."""
    if field.startswith("eval_"):
        return "eval/" + field[len("eval_") :]
    if field == "workers":
        return "workers/count"
    if field.startswith("worker_"):
        return "workers/" + field[len("worker_") :]
    return "train/" + field


def row_scalars(row: Mapping[str, Any]) -> dict[str, float]:
    """Tag → value of a row's numeric fields (JSON numbers; not None, booleans or strings)."""
    return {
        scalar_tag(k): float(v)
        for k, v in row.items()
        if isinstance(v, (int, float)) and not isinstance(v, bool)
    }


class TensorBoardScalars:
    """Metrics rows as TensorBoard scalars in one directory, stepped by timesteps."""

    def __init__(self, logdir: Path, timesteps: int = 0) -> None:
        """Open a new event file in `logdir` (made if missing) for a run at `timesteps` so far."""
        from tensorboardX import FileWriter
        from tensorboardX.proto.event_pb2 import Event, SessionLog
        from tensorboardX.proto.summary_pb2 import Summary

        self._summary = Summary
        self.logdir = Path(logdir)
        self.step = int(timesteps)
        self._writer = FileWriter(
            str(self.logdir),
            max_queue=1000,
            flush_secs=FLUSH_S,
            # The name's own clock counts seconds: two starts in one second would name the
            # same file (the second truncating the first). Nanoseconds keep them apart, and in
            # the order TensorBoard reads files (by name), which is the order they began.
            filename_suffix=f".{time.time_ns()}.{os.getpid()}",
        )
        first = self.step + 1 if self.step > 0 else 0
        self._writer.add_event(Event(step=first, session_log=SessionLog(status=SessionLog.START)))
        self._closed = False

    def write(self, row: Mapping[str, Any]) -> None:
        ts = row.get("timesteps")
        if isinstance(ts, int) and not isinstance(ts, bool):
            self.step = ts
        values = [
            self._summary.Value(tag=tag, simple_value=v) for tag, v in row_scalars(row).items()
        ]
        if values:
            self._writer.add_summary(self._summary(value=values), global_step=self.step)

    def close(self) -> None:
        """Write what is queued, flush and close the event file (again: nothing)."""
        if not self._closed:
            self._closed = True
            self._writer.close()


class MetricsLog:
    """Writes metrics rows: a JSON line each to metrics.jsonl, and to TensorBoard if asked.

    A context manager: leaving it, by any path, closes both.
    """

    def __init__(
        self,
        path: Path,
        *,
        append: bool,
        buffering: int = 1,
        tensorboard: Path | None = None,
        timesteps: int = 0,
    ) -> None:
        self._file = open(path, "a" if append else "w", buffering=buffering)
        self.tensorboard: TensorBoardScalars | None = None
        if tensorboard is not None:
            try:
                self.tensorboard = TensorBoardScalars(tensorboard, timesteps)
            except BaseException:
                self._file.close()
                raise

    def write(self, row: Mapping[str, Any]) -> None:
        self._file.write(json.dumps(row) + "\n")
        if self.tensorboard is not None:
            self.tensorboard.write(row)

    def close(self) -> None:
        try:
            self._file.close()
        finally:
            if self.tensorboard is not None:
                self.tensorboard.close()

    def __enter__(self) -> MetricsLog:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
