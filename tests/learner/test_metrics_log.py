"""MetricsLog and `--tensorboard`: tags, skipped fields, steps, closing, restarts, bad options.

Real files throughout: rows go through the shipped MetricsLog into metrics.jsonl and a real event
file, which is read back record by record (tests/tb_events.py).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from dfd.learner import cli as learner_cli
from dfd.learner.metrics import MetricsLog, TensorBoardScalars, row_scalars, scalar_tag
from dfd.learner.options import LearnerOptions, OptionError
from tests.tb_events import event_files, scalar_events, session_starts
from tests.tensorboard_check import assert_events_match_rows


@pytest.mark.parametrize(
    ("field", "tag"),
    [
        ("eval_return", "eval/return"),
        ("eval_update", "eval/update"),
        ("workers", "workers/count"),
        ("worker_busy_fraction", "workers/busy_fraction"),
        ("worker_peak_rss_mib", "workers/peak_rss_mib"),
        ("timesteps", "train/timesteps"),
        ("update", "train/update"),
        ("lr", "train/lr"),
        ("delayed_fraction", "train/delayed_fraction"),
        ("grad_cos_last_step", "train/grad_cos_last_step"),
    ],
)
def test_tags_follow_the_field_names(field: str, tag: str) -> None:
    assert scalar_tag(field) == tag


def test_only_json_numbers_become_scalars() -> None:
    row = {
        "update": 3,
        "timesteps": 120,
        "lr": 0.01,
        "eval_return": None,
        "r_ref_from_current": True,
        "cohort_reference": False,
        "note": "text",
        "grad_cos_last_step": float("nan"),
    }
    out = row_scalars(row)
    assert set(out) == {"train/update", "train/timesteps", "train/lr", "train/grad_cos_last_step"}
    assert out["train/update"] == 3.0 and out["train/lr"] == 0.01


ROWS = [
    {"update": 1, "timesteps": 100, "lr": 0.01, "eval_return": None, "workers": 2},
    {"update": 2, "timesteps": 230, "lr": 0.01, "eval_return": 17.25, "eval_update": 1},
    {"update": 3, "timesteps": 70_000_001, "lr": 0.1, "worker_busy_fraction": 0.97},
    # the final evaluation written at exit has no timesteps
    {"update": 3, "eval_update": 3, "eval_return": 40.5, "final": True},
]
LATER = {"update": 4, "timesteps": 300, "lr": 0.01}


def test_rows_go_to_jsonl_and_tensorboard_alike(tmp_path: Path) -> None:
    with MetricsLog(tmp_path / "metrics.jsonl", append=False, tensorboard=tmp_path / "tb") as log:
        for row in ROWS:
            log.write(row)
    assert [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()] == ROWS
    (path,) = event_files(tmp_path / "tb")
    got = scalar_events(path)
    assert_events_match_rows(got, ROWS)
    # the step is exact (int64) where the float32 value of train/timesteps is not
    assert got[2][0] == 70_000_001 and got[2][1]["train/timesteps"] == 70_000_000.0
    assert got[3][0] == 70_000_001, "a row without timesteps takes the last row's step"
    assert session_starts(path) == [0]


def test_an_error_inside_the_log_still_closes_both_files(tmp_path: Path) -> None:
    with pytest.raises(RuntimeError, match="boom"):
        with MetricsLog(
            tmp_path / "metrics.jsonl", append=False, buffering=1 << 16, tensorboard=tmp_path
        ) as log:
            for row in ROWS[:3]:
                log.write(row)
            raise RuntimeError("boom")
    assert len((tmp_path / "metrics.jsonl").read_text().splitlines()) == 3
    (path,) = event_files(tmp_path)
    assert_events_match_rows(scalar_events(path), ROWS[:3])


def test_each_start_gets_its_own_file_and_a_resume_hides_only_what_follows(
    tmp_path: Path,
) -> None:
    first = TensorBoardScalars(tmp_path, timesteps=0)
    first.write(ROWS[0])
    first.write(ROWS[1])
    first.close()
    first.close()  # a second close does nothing
    # resumed at once (same second, same process): a new file, the first one intact
    resumed = TensorBoardScalars(tmp_path, timesteps=230)
    resumed.write(ROWS[3])  # no timesteps: the checkpoint's
    resumed.write(LATER)
    resumed.close()
    old, new = event_files(tmp_path)
    assert_events_match_rows(scalar_events(old), ROWS[:2])
    # TensorBoard hides earlier files' events from the session start's step on: 231 here,
    # which keeps the last row the checkpoint had (230)
    assert session_starts(new) == [231]
    assert_events_match_rows(scalar_events(new), [ROWS[3], LATER], step0=230)


# ---------------------------------------------------------------------- the option


def _opts(tmp_path: Path, **kw) -> LearnerOptions:
    return LearnerOptions(env="InvertedPendulum-v5", run_dir=tmp_path / "run", **kw)


def test_the_event_files_go_to_a_directory_per_run(tmp_path: Path) -> None:
    opts = _opts(tmp_path, tensorboard=tmp_path / "tb").validate()
    assert opts.resolved_tensorboard_dir == tmp_path / "tb" / "run"
    named = _opts(tmp_path, tensorboard=tmp_path / "tb", run_id="exp-7").validate()
    assert named.resolved_tensorboard_dir == tmp_path / "tb" / "exp-7"
    assert _opts(tmp_path).resolved_tensorboard_dir is None
    assert "tensorboard" not in _opts(tmp_path).to_toml()


def test_a_file_where_the_directory_should_be_is_refused(tmp_path: Path) -> None:
    (tmp_path / "f").write_text("")
    with pytest.raises(OptionError, match="not a directory"):
        _opts(tmp_path, tensorboard=tmp_path / "f").validate()
    with pytest.raises(OptionError, match="not a directory"):
        _opts(tmp_path, tensorboard=tmp_path / "f" / "tb").validate()


@pytest.mark.parametrize("command", ["serve", "simulate"])
def test_without_the_library_the_option_names_the_extra(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, command: str
) -> None:
    monkeypatch.setitem(sys.modules, "tensorboardX", None)  # `import tensorboardX` fails
    with pytest.raises(OptionError, match=r"dfd\[tensorboard\]"):
        _opts(tmp_path, tensorboard=tmp_path / "tb").validate()
    res = CliRunner().invoke(
        learner_cli.app,
        [command, "--env", "InvertedPendulum-v5", "--run-dir", str(tmp_path / "run")],
        env={"DFD_TENSORBOARD": str(tmp_path / "tb")},
    )
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1, res.output
    assert lines[0].startswith("dfd-learner: error: --tensorboard needs the tensorboardX package")
    assert "pip install 'dfd[tensorboard]'" in lines[0]
    assert not (tmp_path / "run").exists() and not (tmp_path / "tb").exists()
    # without the option nothing needs the library
    _opts(tmp_path).validate()


def test_the_option_from_the_command_line_the_environment_and_a_config_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import dfd.learner.service as service

    seen: list[LearnerOptions] = []
    monkeypatch.setattr(service, "serve", lambda opts: seen.append(opts) or 0)
    base = ["serve", "--env", "InvertedPendulum-v5", "--run-dir", str(tmp_path / "run")]
    runner = CliRunner()
    assert runner.invoke(learner_cli.app, [*base, "--tensorboard", "tb1"]).exit_code == 0
    env = {"DFD_TENSORBOARD": str(tmp_path / "tb2")}
    assert runner.invoke(learner_cli.app, base, env=env).exit_code == 0
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'tensorboard = "{tmp_path / "tb3"}"\n')
    assert runner.invoke(learner_cli.app, [*base, "--config", str(cfg)]).exit_code == 0
    assert runner.invoke(learner_cli.app, base).exit_code == 0
    assert [o.tensorboard for o in seen] == [Path("tb1"), tmp_path / "tb2", tmp_path / "tb3", None]
    assert f'tensorboard = "{tmp_path / "tb2"}"' in seen[1].to_toml()


def test_help_gives_the_option_its_docstring() -> None:
    res = CliRunner().invoke(learner_cli.app, ["serve", "--help"], env={"COLUMNS": "200"})
    assert res.exit_code == 0
    assert "--tensorboard" in res.output and "DFD_TENSORBOARD" in res.output
    res = CliRunner().invoke(learner_cli.app, ["simulate", "--help"], env={"COLUMNS": "200"})
    assert "--tensorboard" in res.output
