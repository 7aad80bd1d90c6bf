"""The check every `--tensorboard` run test makes: the event file holds the metrics rows."""

from __future__ import annotations

import json
from pathlib import Path

from dfd.learner.metrics import scalar_tag
from tests.tb_events import as_float32, same_value, scalar_events


def metrics_rows(run_dir: Path) -> list[dict]:
    lines = (Path(run_dir) / "metrics.jsonl").read_text().splitlines()
    return [json.loads(x) for x in lines if x.strip()]


def assert_events_match_rows(
    events: list[tuple[int, dict[str, float]]], rows: list[dict], step0: int = 0
) -> None:
    """One event per row, in order: its step the row's timesteps (for a row without them, the
    last row's), a scalar for every number in the row and nothing else, values as float32."""
    assert len(events) == len(rows), (len(events), len(rows))
    step = step0
    for i, (row, (ev_step, values)) in enumerate(zip(rows, events, strict=True)):
        step = row.get("timesteps", step)
        assert ev_step == step, f"row {i}: step {ev_step}, timesteps {step}"
        numbers = {
            k: v for k, v in row.items() if isinstance(v, (int, float)) and not isinstance(v, bool)
        }
        assert set(values) == {scalar_tag(k) for k in numbers}, f"row {i}"
        for k, v in numbers.items():
            got = values[scalar_tag(k)]
            assert same_value(got, as_float32(v)), f"row {i} {k}: {got} != {v}"


def assert_run_matches(logdir: Path, run_dir: Path) -> list[dict]:
    """The one event file in `logdir` holds exactly `run_dir`'s metrics rows; returns them."""
    files = sorted(Path(logdir).glob("events.out.tfevents.*"))
    assert len(files) == 1, files
    rows = metrics_rows(run_dir)
    assert_events_match_rows(scalar_events(files[0]), rows)
    return rows
