"""`dfd-learner table` and `plot` on run directories the test writes in the learner's format.

config.toml is written by the learner's own writer (LearnerOptions.to_toml); metrics.jsonl rows
and summary.json carry the fields a real run writes (a row per update: update, timesteps,
wall_s, eval_return and eval_update naming the evaluated θ, ...). Expected table entries are
computed here from the evaluation returns the test put in, by hand (statistics.fmean/stdev of
the listed values), not by the code under test.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dfd.lab.report import iqm_over_time, normalization, study_data, tables
from dfd.lab.runs import current_rows, find_runs, load_run
from dfd.learner.options import LearnerOptions

STEP = 100_000
"""Timesteps per update in the synthetic runs."""


def write_run(
    path: Path,
    *,
    env: str,
    method: str,
    seed: int,
    evals: dict[int, float],
    updates: int,
    finished: bool = True,
    restart: tuple[int, int, float] | None = None,
    **options,
) -> Path:
    """A run directory: `updates` rows STEP timesteps apart; θ_e's evaluation (evals[e]) arrives
    in row e + 1. `restart=(dead_until, checkpoint, bogus)`: a learner made rows up to
    dead_until (evaluating θ_{dead_until - 1} at `bogus`), died, and one resumed from update
    `checkpoint` wrote the rows from checkpoint + 1 on."""
    path.mkdir(parents=True)
    opts = LearnerOptions(env=env, method=method, seed=seed, run_dir=path, **options)
    (path / "config.toml").write_text(opts.to_toml())

    def row(u: int, ev: tuple[int, float] | None) -> dict:
        return {
            "update": u,
            "timesteps": u * STEP,
            "wall_s": u * 0.5,
            "eval_return": ev[1] if ev else None,
            "eval_update": ev[0] if ev else None,
            "batch_size": 40,
            "lr": 0.01,
            "batch_return_mean": 10.0,
            "delayed_fraction": 0.1,
            "mean_staleness": 0.1,
            "discarded": 0,
            "rejected": 0,
            "workers": 2,
            "worker_busy_fraction": 0.99,
            "worker_peak_rss_mib": 270.0,
        }

    def ev_at(u: int) -> tuple[int, float] | None:
        return (u - 1, evals[u - 1]) if u - 1 in evals else None

    rows = []
    if restart is not None:
        dead_until, ckpt, bogus = restart
        rows += [row(u, ev_at(u)) for u in range(1, dead_until)]
        rows.append(row(dead_until, (dead_until - 1, bogus)))
        rows += [row(u, ev_at(u)) for u in range(ckpt + 1, updates + 1)]
    else:
        rows += [row(u, ev_at(u)) for u in range(1, updates + 1)]
    if updates in evals:  # an evaluation that completed at exit
        rows.append({"update": updates, "eval_update": updates, "eval_return": evals[updates],
                     "final": True})  # fmt: skip
    (path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    if finished:
        summary = {
            "env": env,
            "method": method,
            "seed": seed,
            "run_id": path.name,
            "timesteps": updates * STEP,
            "updates": updates,
            "wall_s": updates * 0.5,
            "final_eval_return": -1.0,  # not what Table 1 reads: it must come from metrics
            "stop_reason": "budget",
            "completed": True,
        }
        (path / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return path


def _evals(final: list[float], start: float = 10.0) -> dict[int, float]:
    """Evaluations of θ_0, θ_5, θ_10, θ_15 (early) and θ_20, θ_25, θ_29 (the final 1M of 3M)."""
    early = {0: start, 5: start + 1, 10: start + 2, 15: start + 3}
    return {**early, **dict(zip((20, 25, 29), final, strict=True))}


def test_table_values_are_the_final_window_means_over_seeds(tmp_path: Path) -> None:
    w = tmp_path / "runs"
    d1 = [3000.0, 3100.0, 3300.0]
    d2 = [2800.0, 2900.0, 2950.0]
    f1 = [2000.0, 2100.0, 2150.0]
    f2 = [2500.0, 2400.0, 2600.0]
    write_run(w / "d1", env="Hopper-v5", method="dfd", seed=1, evals=_evals(d1), updates=30)
    # a restart: the dead learner's θ_21 scored 99999; the resumed one's rows replace its rows
    write_run(
        w / "d2", env="Hopper-v5", method="dfd", seed=2, evals=_evals(d2), updates=30,
        restart=(22, 17, 99999.0),
    )  # fmt: skip
    write_run(w / "f1", env="Hopper-v5", method="fd", seed=1, evals=_evals(f1), updates=30)
    write_run(w / "f2", env="Hopper-v5", method="fd", seed=2, evals=_evals(f2), updates=30)
    # an es run with 40 updates: its window is θs at >= 3M (update 30 on), here θ_30..θ_40
    es = {0: 5.0, 29: 777.0, 30: 1000.0, 35: 1100.0, 40: 1300.0}
    write_run(w / "e1", env="Hopper-v5", method="es", seed=1, evals=es, updates=40)

    text = tables(find_runs([w]), final_steps=1e6)

    def cell(vals: list[float]) -> str:
        return f"{statistics.fmean(vals):.1f} ± {statistics.stdev(vals):.1f} ({len(vals)})"

    dfd_cell = cell([statistics.fmean(d1), statistics.fmean(d2)])
    fd_cell = cell([statistics.fmean(f1), statistics.fmean(f2)])
    es_cell = f"{(1000.0 + 1100.0 + 1300.0) / 3:.1f} (1)"  # θ_40's evaluation came at exit
    lines = text.splitlines()
    assert "| env | ES | FD | DFD |" in lines
    assert f"| Hopper-v5 | {es_cell} | {fd_cell} | {dfd_cell} |" in lines, text
    assert "| env | ES | FD | DFD | DFD ÷ FD |" in lines
    assert "| Hopper-v5 | 40.0 (1) | 30.0 ± 0.0 (2) | 30.0 ± 0.0 (2) | 1.000 |" in lines, text
    assert "99999" not in text and "Note" not in text


def test_updates_ratio_variants_and_unfinished_runs(tmp_path: Path) -> None:
    w = tmp_path / "runs"
    ev = _evals([100.0, 100.0, 100.0])
    for i, n in enumerate((30, 34)):
        write_run(w / f"d{i}", env="Walker2d-v5", method="dfd", seed=i, evals=ev, updates=n)
    for i, n in enumerate((20, 22)):
        write_run(w / f"f{i}", env="Walker2d-v5", method="fd", seed=i, evals=ev, updates=n)
    # another learning rate: its own row, not pooled with the others
    write_run(w / "x", env="Walker2d-v5", method="dfd", seed=0, evals=ev, updates=30, lr=0.02)
    write_run(
        w / "u", env="Walker2d-v5", method="fd", seed=5, evals=ev, updates=30, lr=0.02,
        finished=False,
    )  # fmt: skip
    text = tables(find_runs([w / "d0", w / "d1", w / "f0", w / "f1", w / "x", w / "u"]))
    lines = text.splitlines()
    ratio = f"{statistics.fmean([30, 34]) / statistics.fmean([20, 22]):.3f}"
    d_upd = f"{statistics.fmean([30, 34]):.1f} ± {statistics.stdev([30, 34]):.1f} (2)"
    f_upd = f"{statistics.fmean([20, 22]):.1f} ± {statistics.stdev([20, 22]):.1f} (2)"
    assert f"| Walker2d-v5 lr=0.01 | {f_upd} | {d_upd} | {ratio} |" in lines, text
    assert "| Walker2d-v5 lr=0.02 | 30.0 (1) | 30.0 (1) | 1.000 |" in lines, text
    assert any(line.startswith("Note: not finished") and str(w / "u") in line for line in lines)


def test_rows_superseded_by_a_restart_are_dropped() -> None:
    rows = [{"update": u, "timesteps": u} for u in range(1, 8)]
    rows += [{"update": 7, "eval_update": 6, "eval_return": 1.0, "final": True}]
    rows += [{"update": u, "timesteps": 100 + u} for u in range(5, 9)]  # resumed from update 4
    kept = current_rows(rows)
    assert [(r["update"], r["timesteps"]) for r in kept] == [
        (1, 1), (2, 2), (3, 3), (4, 4), (5, 105), (6, 106), (7, 107), (8, 108)
    ]  # fmt: skip
    # a clean stop's exit rows stay: the resumed learner starts after them
    clean = [{"update": 1, "timesteps": 1}, {"update": 1, "eval_update": 1, "eval_return": 2.0}]
    assert current_rows([*clean, {"update": 2, "timesteps": 2}]) == [
        *clean,
        {"update": 2, "timesteps": 2},
    ]


def test_evaluations_are_dated_by_the_theta_they_evaluated(tmp_path: Path) -> None:
    run = load_run(
        write_run(tmp_path / "r", env="Hopper-v5", method="dfd", seed=1,
                  evals={0: 1.0, 3: 2.0, 9: 4.0}, updates=10)
    )  # fmt: skip
    assert run.eval_t.tolist() == [0, 3 * STEP, 9 * STEP]
    assert run.eval_r.tolist() == [1.0, 2.0, 4.0]
    assert run.updates == 10 and run.timesteps == 10 * STEP and run.finished
    assert run.mean_eval_first(4 * STEP) == pytest.approx(1.5)
    assert run.mean_eval_final(1 * STEP) == pytest.approx(4.0)


def test_normalization_is_lowest_initial_and_highest_final_average(tmp_path: Path) -> None:
    a = write_run(tmp_path / "a", env="Hopper-v5", method="dfd", seed=1,
                  evals=_evals([300.0, 310.0, 320.0], start=10.0), updates=30)  # fmt: skip
    b = write_run(tmp_path / "b", env="Hopper-v5", method="fd", seed=1,
                  evals=_evals([500.0, 520.0, 540.0], start=4.0), updates=30)  # fmt: skip
    runs = [load_run(a), load_run(b)]
    lo, hi = normalization(runs, first_steps=1e6, final_steps=1e6)
    # first 1M: θ_0 and θ_5 (at 0 and 0.5M); θ_10 is at 1M, outside
    assert lo == pytest.approx(min((10 + 11) / 2, (4 + 5) / 2))
    assert hi == pytest.approx(max(310.0, 520.0))


def test_iqm_over_time_is_rliables_iqm_at_every_point() -> None:
    from rliable import metrics

    scores = np.random.default_rng(0).normal(size=(7, 3, 11))
    expect = [metrics.aggregate_iqm(scores[..., t]) for t in range(11)]
    assert np.allclose(iqm_over_time(scores), expect, rtol=0, atol=1e-12)


def _cli(*args: str, cwd: Path | None = None, pre: str = "") -> subprocess.CompletedProcess:
    code = f"import sys; {pre}\nfrom dfd.learner.cli import main; sys.argv = {['dfd-learner', *args]!r}; main()"  # noqa: E501
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=600, cwd=cwd
    )


def _fleet(w: Path) -> None:
    rng = np.random.default_rng(1)
    for env, scale in (("Hopper-v5", 3000.0), ("Walker2d-v5", 2000.0)):
        for method, gain in (("fd", 0.8), ("dfd", 1.0)):
            for seed in (124, 125, 126):
                ev = {u: scale * gain * u / 30 + float(rng.normal(0, 50)) for u in range(0, 31, 2)}
                write_run(w / env / method / f"s{seed}", env=env, method=method, seed=seed,
                          evals=ev, updates=30)  # fmt: skip


@pytest.mark.slow
def test_plot_writes_png_and_svg(tmp_path: Path) -> None:
    _fleet(tmp_path / "runs")
    out = _cli("plot", str(tmp_path / "runs"), "--out", str(tmp_path / "fig" / "fig1"),
               "--points", "30", "--reps", "300")  # fmt: skip
    assert out.returncode == 0, out.stderr
    png, svg = tmp_path / "fig" / "fig1.png", tmp_path / "fig" / "fig1.svg"
    assert f"wrote {png}" in out.stdout and f"wrote {svg}" in out.stdout
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 30_000
    text = svg.read_text()
    assert "<svg" in text[:2000] and text.rstrip().endswith("</svg>") and len(text) > 30_000
    # two envs plus the aggregate panel, each with its title
    for title in ("Hopper-v5 (", "Walker2d-v5 (", "aggregate over 2 envs"):
        assert title in text
    # not a delayed-data study: no Fig. 2
    assert not list((tmp_path / "fig").glob("fig1-fig2*"))


def test_plot_without_the_extra_names_it(tmp_path: Path) -> None:
    _fleet(tmp_path / "runs")
    block = (
        "import importlib.abc\n"
        "class B(importlib.abc.MetaPathFinder):\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] == 'rliable': raise ImportError(name)\n"
        "sys.meta_path.insert(0, B())"
    )
    out = _cli("plot", str(tmp_path / "runs"), "--out", str(tmp_path / "f"), pre=block)
    assert out.returncode == 2
    assert out.stderr.strip().splitlines() == [
        "dfd-learner: error: plot needs rliable: pip install 'dfd[plots]' (the plots extra)"
    ]
    assert not (tmp_path / "f.png").exists()


def test_table_of_a_path_without_runs_is_a_one_line_error(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    for target in (tmp_path / "empty", tmp_path / "missing"):
        out = _cli("table", str(target))
        assert out.returncode == 2
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("dfd-learner: error: "), out.stderr


# ---------------------------------------------------------------------- Fig. 2

STUDY = [(k, p) for k in (1, 4) for p in (0.0, 0.5, 1.0)]


def _study(w: Path, seeds=(124, 125, 126)) -> dict[tuple[int, float], list[float]]:
    """Delayed-data study runs (--study-delay K --study-delayed-fraction P) with summary.json's
    study_score; returns the scores written, by (K, P)."""
    scores: dict[tuple[int, float], list[float]] = {}
    for i, (k, p) in enumerate(STUDY):
        for seed in seeds:
            ev = {u: 100.0 * u + i + seed for u in range(31)}
            run = write_run(
                w / f"study-delay={k}" / f"study-delayed-fraction={p}" / f"s{seed}",
                env="Walker2d-v5", method="dfd", seed=seed, evals=ev, updates=30,
                batch_size=40, eval_every=1, study_delay=k, study_delayed_fraction=p,
            )  # fmt: skip
            summary = json.loads((run / "summary.json").read_text())
            score = 2000.0 - 500.0 * p * k + seed
            summary.update(study_delay=k, study_delayed_fraction=p, study_score=score)
            (run / "summary.json").write_text(json.dumps(summary))
            scores.setdefault((k, p), []).append(score)
    return scores


def test_study_data_groups_scores_by_delay_and_fraction(tmp_path: Path) -> None:
    scores = _study(tmp_path / "study")
    write_run(tmp_path / "plain", env="Walker2d-v5", method="dfd", seed=1,
              evals={0: 1.0, 29: 2.0}, updates=30)  # fmt: skip
    # an unfinished study run: its score is the mean of its last 50 evaluations (here 31)
    write_run(tmp_path / "running", env="Walker2d-v5", method="dfd", seed=200,
              evals={u: float(u) for u in range(31)}, updates=30, finished=False,
              batch_size=40, study_delay=4, study_delayed_fraction=0.5)  # fmt: skip
    data = study_data(find_runs([tmp_path]))
    assert list(data) == ["Walker2d-v5"]
    want = {cell: list(v) for cell, v in scores.items()}
    want[(4, 0.5)] = [*want[(4, 0.5)], statistics.fmean(range(31))]
    assert data["Walker2d-v5"] == want
    assert study_data(find_runs([tmp_path / "plain"])) == {}


def test_study_data_shows_the_all_current_runs_in_every_delay_group(tmp_path: Path) -> None:
    """P = 0 holds nothing back, so one run per seed (at any K) stands for every K; a seed run
    at P = 0 under two K counts once, as the mean of the two."""

    def study_run(k: int, p: float, seed: int, score: float) -> None:
        run = write_run(
            tmp_path / f"study-delay={k}" / f"study-delayed-fraction={p}" / f"s{seed}",
            env="Walker2d-v5", method="dfd", seed=seed, evals={0: 1.0, 9: 2.0}, updates=10,
            batch_size=40, study_delay=k, study_delayed_fraction=p,
        )  # fmt: skip
        summary = json.loads((run / "summary.json").read_text())
        summary.update(study_delay=k, study_delayed_fraction=p, study_score=score)
        (run / "summary.json").write_text(json.dumps(summary))

    for seed in (124, 125):
        study_run(1, 0.0, seed, 1000.0 + seed)
        study_run(1, 0.5, seed, 900.0 + seed)
        study_run(4, 0.5, seed, 800.0 + seed)
    study_run(4, 0.0, 125, 1100.0 + 125)  # seed 125 also at K = 4: averaged with K = 1's
    data = study_data(find_runs([tmp_path]))["Walker2d-v5"]
    assert list(data) == [(1, 0.0), (1, 0.5), (4, 0.0), (4, 0.5)]
    assert data[(1, 0.0)] == data[(4, 0.0)] == [1124.0, 1175.0]
    assert data[(1, 0.5)] == [1024.0, 1025.0] and data[(4, 0.5)] == [924.0, 925.0]


@pytest.mark.slow
def test_plot_of_study_runs_also_writes_fig2(tmp_path: Path) -> None:
    _study(tmp_path / "runs")
    stem = tmp_path / "fig" / "study"
    out = _cli("plot", str(tmp_path / "runs"), "--out", str(stem), "--points", "20",
               "--reps", "100")  # fmt: skip
    assert out.returncode == 0, out.stderr
    for suffix in (".png", ".svg", "-fig2.png", "-fig2.svg"):
        assert f"wrote {stem}{suffix}" in out.stdout, out.stdout
    png = Path(f"{stem}-fig2.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    svg = Path(f"{stem}-fig2.svg").read_text()
    assert "<svg" in svg[:2000] and svg.rstrip().endswith("</svg>")
    # a group per K, a box per P labelled with its seeds
    for text in ("delay K = 1", "delay K = 4", "Walker2d-v5: delayed-data study", "50%"):
        assert text in svg, text
    assert svg.count("(3)") >= len(STUDY)
