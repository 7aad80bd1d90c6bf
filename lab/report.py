"""The paper's tables and Fig. 1 from run directories (read through `dfd.lab.runs`).

Table 1: the average evaluation return over each run's final 1M timesteps, mean ± std over
seeds, env × method. Table 2: updates per run, mean ± std, and the DFD ÷ FD ratio of the means
(the paper: FD 867 vs DFD 1398 updates on Hopper in 50M timesteps). std is the sample standard
deviation (n − 1); one run shows its value alone.

Fig. 1 (`plot`): per env and aggregated over envs, the inter-quartile mean over seeds of the
min-max normalized evaluation return against timesteps, with point-wise 95% percentile
stratified bootstrap confidence intervals (rliable, as the paper). Per env, 0 is the lowest of
the runs' average evaluations over their first 1M timesteps and 1 the highest of their averages
over their final 1M timesteps (paper, "Experiments"). A second row shows the raw returns: every
seed thin, the mean over seeds bold. Each run's curve is its evaluations linearly interpolated
onto a common grid of timesteps (up to the shortest run of the env; of all envs for the
aggregate).

Fig. 2 (`plot` too, when the runs include delayed-data study runs, --study-delay K > 0): per
env, box plots of each run's study score (summary.json `study_score`: the mean evaluation
return over its last 50 evaluated updates, the paper's measure) over seeds, one box per delayed
fraction P, grouped by the delay K, as the paper's Fig. 2.
"""

from __future__ import annotations

import statistics
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from dfd.lab.runs import Run, variants

METHOD_ORDER = ("es", "fd", "dfd")
"""Column order of the paper's tables; other methods follow, sorted."""


def _method_key(m: str) -> tuple[int, str]:
    return (METHOD_ORDER.index(m), m) if m in METHOD_ORDER else (len(METHOD_ORDER), m)


def _methods(runs: Sequence[Run]) -> list[str]:
    return sorted({r.method for r in runs}, key=_method_key)


def _rows(runs: Sequence[Run]) -> dict[tuple[str, str], dict[str, list[Run]]]:
    """(env, variant) → method → runs, rows in sorted order."""
    label = variants(runs)
    out: dict[tuple[str, str], dict[str, list[Run]]] = defaultdict(lambda: defaultdict(list))
    for r in sorted(runs, key=lambda r: (r.env, label[r], r.method, r.seed or 0, str(r.path))):
        out[(r.env, label[r])][r.method].append(r)
    return out


def mean_std(values: Sequence[float], digits: int = 1) -> str:
    """`mean ± std (n)`; the value alone for one; "-" for none."""
    if not values:
        return "-"
    if len(values) == 1:
        return f"{values[0]:.{digits}f} (1)"
    return (
        f"{statistics.fmean(values):.{digits}f} ± {statistics.stdev(values):.{digits}f} "
        f"({len(values)})"
    )


def _row_name(env: str, variant: str) -> str:
    return f"{env} {variant}" if variant else env


def tables(runs: Sequence[Run], final_steps: float = 1e6) -> str:
    """Tables 1 and 2 as Markdown, with notes naming the runs left out or not finished."""
    methods = _methods(runs)
    grouped = _rows(runs)
    out = [
        f"Table 1: average evaluation return over the final {final_steps:,.0f} timesteps, "
        "mean ± std (seeds)",
        "",
        "| env | " + " | ".join(m.upper() for m in methods) + " |",
        "|---|" + "---:|" * len(methods),
    ]
    no_eval: list[Run] = []
    for (env, variant), by_method in grouped.items():
        cells = []
        for m in methods:
            vals = []
            for r in by_method.get(m, []):
                v = r.mean_eval_final(final_steps)
                if v is None:
                    no_eval.append(r)
                else:
                    vals.append(v)
            cells.append(mean_std(vals))
        out.append(f"| {_row_name(env, variant)} | " + " | ".join(cells) + " |")
    has_ratio = "dfd" in methods and "fd" in methods
    out += [
        "",
        "Table 2: updates per run, mean ± std (seeds)",
        "",
        "| env | "
        + " | ".join(m.upper() for m in methods)
        + (" | DFD ÷ FD |" if has_ratio else " |"),
        "|---|" + "---:|" * (len(methods) + has_ratio),
    ]
    for (env, variant), by_method in grouped.items():
        cells = [mean_std([float(r.updates) for r in by_method.get(m, [])]) for m in methods]
        if has_ratio:
            dfd = [r.updates for r in by_method.get("dfd", [])]
            fd = [r.updates for r in by_method.get("fd", [])]
            ok = dfd and fd and statistics.fmean(fd) > 0
            cells.append(f"{statistics.fmean(dfd) / statistics.fmean(fd):.3f}" if ok else "-")
        out.append(f"| {_row_name(env, variant)} | " + " | ".join(cells) + " |")
    notes = []
    if no_eval:
        notes.append(
            "no evaluation in the final window, left out of Table 1: "
            + ", ".join(str(r.path) for r in no_eval)
        )
    unfinished = [r for r in runs if not r.finished]
    if unfinished:
        notes.append(
            "not finished (no summary.json with a normal stop reason), included: "
            + ", ".join(str(r.path) for r in unfinished)
        )
    if notes:
        out += [""] + [f"Note: {n}" for n in notes]
    return "\n".join(out) + "\n"


# ---------------------------------------------------------------------- Fig. 1


def normalization(
    runs: Sequence[Run], first_steps: float, final_steps: float
) -> tuple[float, float]:
    """(lo, hi) of one env: the lowest average evaluation over a run's first `first_steps`
    timesteps and the highest average over a run's final `final_steps` (paper, "Experiments")."""
    firsts = [v for r in runs if (v := r.mean_eval_first(first_steps)) is not None]
    finals = [v for r in runs if (v := r.mean_eval_final(final_steps)) is not None]
    if not firsts or not finals:
        raise ValueError("runs without evaluations cannot be normalized")
    return min(firsts), max(finals)


def curves(runs: Sequence[Run], grid_t: np.ndarray) -> np.ndarray:
    """float64 (runs, T): each run's evaluation returns interpolated at `grid_t`."""
    return np.stack([np.interp(grid_t, r.eval_t, r.eval_r) for r in runs])


def figure_data(
    runs: Sequence[Run], first_steps: float, final_steps: float, points: int
) -> dict[str, dict]:
    """Per env (and "aggregate"): the grid, and per method the raw and normalized curves
    (runs × T). Only runs with evaluations take part."""
    by_env: dict[str, list[Run]] = defaultdict(list)
    for r in runs:
        if r.eval_t.size:
            by_env[r.env].append(r)
    if not by_env:
        raise ValueError("no run has an evaluation")
    out: dict[str, dict] = {}
    for env in sorted(by_env):
        env_runs = by_env[env]
        lo, hi = normalization(env_runs, first_steps, final_steps)
        scale = hi - lo if hi > lo else 1.0
        end = min(r.timesteps for r in env_runs)
        grid = np.linspace(0, end, points)
        methods = {}
        for m in _methods(env_runs):
            ms = sorted((r for r in env_runs if r.method == m), key=lambda r: r.seed or 0)
            raw = curves(ms, grid)
            methods[m] = {"raw": raw, "norm": (raw - lo) / scale, "runs": ms}
        out[env] = {"grid": grid, "lo": lo, "hi": hi, "methods": methods}
    return out


def iqm_over_time(scores: np.ndarray) -> np.ndarray:
    """IQM over runs × tasks at each time point of `scores` (runs, tasks, T): rliable's
    `metrics.aggregate_iqm` (the 25% trimmed mean of all runs and tasks) of every time point,
    computed for all of them in one call."""
    from scipy.stats import trim_mean

    return trim_mean(scores.reshape(-1, scores.shape[-1]), proportiontocut=0.25, axis=0)


def iqm_intervals(
    score_dict: dict[str, np.ndarray], reps: int, seed: int
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """rliable's point-wise IQM and 95% percentile stratified bootstrap CIs, per method."""
    import warnings

    from rliable import library as rly

    with warnings.catch_warnings():
        # rliable hands arch a RandomState, which arch has deprecated (same draws either way)
        warnings.simplefilter("ignore", FutureWarning)
        return rly.get_interval_estimates(
            score_dict,
            iqm_over_time,
            method="percentile",
            reps=reps,
            confidence_interval_size=0.95,
            random_state=np.random.RandomState(seed),
        )


def aggregate(data: dict[str, dict], points: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """method → (grid, normalized scores runs × envs × T) for the methods run on every env, on a
    grid up to the shortest env; methods with fewer runs on some env use that many on each."""
    envs = list(data)
    common = set.intersection(*(set(data[e]["methods"]) for e in envs))
    end = min(data[e]["grid"][-1] for e in envs)
    grid = np.linspace(0, end, points)
    out = {}
    for m in sorted(common, key=_method_key):
        n = min(len(data[e]["methods"][m]["runs"]) for e in envs)
        per_env = []
        for e in envs:
            d = data[e]
            raw = curves(d["methods"][m]["runs"][:n], grid)
            scale = d["hi"] - d["lo"] if d["hi"] > d["lo"] else 1.0
            per_env.append((raw - d["lo"]) / scale)
        out[m] = (grid, np.stack(per_env, axis=1))
    return out


def plot(
    runs: Sequence[Run],
    out_stem: Path,
    *,
    first_steps: float = 1e6,
    final_steps: float = 1e6,
    points: int = 100,
    reps: int = 2000,
    seed: int = 0,
) -> list[Path]:
    """Draw Fig. 1 and the raw curves into OUT_STEM.png and OUT_STEM.svg; returns the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = figure_data(runs, first_steps, final_steps, points)
    envs = list(data)
    agg = aggregate(data, points) if len(envs) > 1 else {}
    cols = len(envs) + (1 if agg else 0)
    fig, axes = plt.subplots(2, cols, figsize=(4.2 * cols, 7.0), squeeze=False)
    colors = {m: f"C{i}" for i, m in enumerate(_methods(runs))}

    def band(ax, grid, scores: dict[str, np.ndarray]) -> None:
        point, interval = iqm_intervals(scores, reps, seed)
        for m in scores:
            ax.plot(grid, point[m], ":", color=colors[m], lw=2, label=m.upper())
            ax.fill_between(grid, interval[m][0], interval[m][1], color=colors[m], alpha=0.2)
        ax.set_ylabel("normalized score (IQM)")

    for j, env in enumerate(envs):
        d = data[env]
        ax = axes[0][j]
        band(ax, d["grid"], {m: v["norm"][:, None, :] for m, v in d["methods"].items()})
        n = {m: len(v["runs"]) for m, v in d["methods"].items()}
        ax.set_title(f"{env} ({', '.join(f'{m} {k}' for m, k in n.items())} runs)", fontsize=9)
        raw_ax = axes[1][j]
        for m, v in d["methods"].items():
            for row in v["raw"]:
                raw_ax.plot(d["grid"], row, color=colors[m], lw=0.6, alpha=0.4)
            raw_ax.plot(d["grid"], v["raw"].mean(axis=0), color=colors[m], lw=2, label=m.upper())
        raw_ax.set_title(f"{env}: evaluation return", fontsize=9)
        raw_ax.set_ylabel("return")
    if agg:
        ax = axes[0][-1]
        grid = next(iter(agg.values()))[0]
        band(ax, grid, {m: s for m, (_g, s) in agg.items()})
        ax.set_title(f"aggregate over {len(envs)} envs", fontsize=9)
        axes[1][-1].axis("off")
    for ax in axes.flat:
        if ax.axison:
            ax.set_xlabel("timesteps")
            ax.ticklabel_format(axis="x", style="sci", scilimits=(6, 6))
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
    fig.tight_layout()
    paths = _save(fig, out_stem)
    study = study_data(runs)
    if study:
        paths += plot_fig2(study, Path(f"{out_stem}-fig2"))
    return paths


def _save(fig, out_stem: Path | str) -> list[Path]:
    import matplotlib.pyplot as plt

    paths = [Path(f"{out_stem}.png"), Path(f"{out_stem}.svg")]
    paths[0].parent.mkdir(parents=True, exist_ok=True)
    for p in paths:
        fig.savefig(p, dpi=120 if p.suffix == ".png" else None)
    plt.close(fig)
    return paths


# ---------------------------------------------------------------------- Fig. 2


def study_data(runs: Sequence[Run]) -> dict[str, dict[tuple[int, float], list[float]]]:
    """env → (K, P) → the study scores of its seeds, for the delayed-data study runs among
    `runs` (others, and study runs without a score, are left out); {} when there are none.

    P = 0 holds nothing back, so its run is the same whatever K (bit for bit in the simulator):
    its scores, one per seed (the mean where a seed ran at several K), stand in every K group of
    the env, and the paper's grid needs it at one K only."""
    out: dict[str, dict[tuple[int, float], list[float]]] = defaultdict(lambda: defaultdict(list))
    zero: dict[str, dict[int | None, list[float]]] = defaultdict(lambda: defaultdict(list))
    delays: dict[str, set[int]] = defaultdict(set)
    for r in sorted(runs, key=lambda r: (r.env, r.seed or 0, str(r.path))):
        cell = r.study
        score = None if cell is None else r.study_score()
        if cell is None or score is None:
            continue
        delays[r.env].add(cell[0])
        if cell[1] == 0.0:
            zero[r.env][r.seed].append(score)
        else:
            out[r.env][cell].append(score)
    for env, by_seed in zero.items():
        pooled = [statistics.fmean(by_seed[s]) for s in sorted(by_seed, key=lambda s: s or 0)]
        for k in delays[env]:
            out[env][(k, 0.0)] = list(pooled)
    return {env: dict(sorted(out[env].items())) for env in sorted(out)}


def plot_fig2(data: dict[str, dict[tuple[int, float], list[float]]], out_stem: Path) -> list[Path]:
    """Fig. 2 into OUT_STEM.png and OUT_STEM.svg: per env, a box of study scores over seeds
    for each (K, P), one box per P grouped by K; each box's label says P and its seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.transforms import blended_transform_factory

    envs = list(data)
    widest = max(len({k for k, _ in data[e]}) * (len({p for _, p in data[e]}) + 1) for e in envs)
    fig, axes = plt.subplots(
        1, len(envs), figsize=(max(5.0, 0.45 * widest + 1.5) * len(envs), 4.8), squeeze=False
    )
    for ax, env in zip(axes[0], envs, strict=True):
        cells = data[env]
        ks = sorted({k for k, _ in cells})
        ps = sorted({p for _, p in cells})
        cmap = matplotlib.colormaps["viridis"]
        color = {p: cmap(i / max(1, len(ps) - 1)) for i, p in enumerate(ps)}
        positions: list[float] = []
        values: list[list[float]] = []
        labels: list[str] = []
        faces = []
        groups = []
        x = 0
        for k in ks:
            first = x
            for p in ps:
                if (k, p) in cells:
                    positions.append(x)
                    values.append(cells[(k, p)])
                    labels.append(f"{100 * p:g}%\n({len(cells[(k, p)])})")
                    faces.append(color[p])
                x += 1
            groups.append(((first + x - 1) / 2, k))
            x += 1
            if k != ks[-1]:
                ax.axvline(x - 1, color="0.8", lw=0.8)
        boxes = ax.boxplot(values, positions=positions, widths=0.7, patch_artist=True)
        for patch, face in zip(boxes["boxes"], faces, strict=True):
            patch.set_facecolor(face)
            patch.set_alpha(0.6)
        for pos, vals in zip(positions, values, strict=True):
            ax.plot([pos] * len(vals), vals, ".", color="k", ms=3, alpha=0.6)
        ax.set_xticks(positions)
        ax.set_xticklabels(labels, fontsize=7)
        at = blended_transform_factory(ax.transData, ax.transAxes)
        for center, k in groups:
            ax.text(center, 1.01, f"delay K = {k}", transform=at, ha="center", va="bottom")
        ax.set_title(f"{env}: delayed-data study", fontsize=9, pad=18)
        ax.set_xlabel("delayed fraction P of each batch (seeds)")
        ax.set_ylabel("mean eval return, last 50 updates")
        ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    return _save(fig, out_stem)
