"""Reading run directories: the run directory contract and nothing else.

A run directory holds `metrics.jsonl` (one row per update, plus `"final": true` rows for the
evaluations that completed at exit), `config.toml` (the resolved options) and, once the learner
has exited, `summary.json`. Tables and plots read only these files, so they work on runs made on
any machine by any version that writes the contract.

Two things every reader needs and gets here:

- Rows superseded by a restart are dropped. A learner killed after its last checkpoint made
  updates that the resumed learner makes again (from the checkpoint), and both wrote their rows:
  when the update number steps back, the rows of the earlier segment from that update on are
  replaced by the new ones.
- An evaluation belongs to the θ it evaluated: row `eval_update` u names θ_u, whose timesteps
  are those of update u's row (0 for θ_0), as the learner's own `final_eval_return` counts them.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

METRICS = "metrics.jsonl"
SUMMARY = "summary.json"
CONFIG = "config.toml"
CHECKPOINT = "checkpoint.npz"

NORMAL_STOPS = ("budget", "max_virtual_s")
"""summary.json stop reasons of a run that ended as configured (not stopped from outside)."""

NOT_A_VARIANT = frozenset(
    {
        "env",
        "method",
        "seed",
        "run-id",
        "run-dir",
        "listen",
        "connect",
        "mode",
        "multicast",
        "zenoh-config",
        "progress",
        "resume",
        "checkpoint-every",
        "noise-size",
        "noise-seed",
        # measured on the machine that ran a simulation, not chosen
        "sim-step-s-by-k",
        "sim-update-base-s",
        "sim-update-per-result-s",
        "sim-ingest-per-message-s",
        "sim-ingest-per-result-s",
    }
)
"""config.toml keys whose differences do not make two runs different configurations."""


class RunError(ValueError):
    """A path that is not a run directory, or a run directory whose files cannot be read."""


@dataclass(frozen=True, eq=False)
class Run:
    path: Path
    env: str
    method: str
    seed: int | None
    config: dict[str, Any]
    """config.toml's contents ({} when the file is missing)."""
    summary: dict[str, Any] | None
    """summary.json's contents; None while the learner has not exited."""
    updates: int
    """The last update in metrics.jsonl (0 before the first)."""
    timesteps: int
    """Training timesteps at that update."""
    eval_t: np.ndarray
    """int64 (E,): timesteps of each evaluated θ, increasing."""
    eval_r: np.ndarray
    """float64 (E,): its mean evaluation return."""

    @property
    def finished(self) -> bool:
        """Whether the run ended as configured (summary.json with a normal stop reason)."""
        return self.summary is not None and self.summary.get("stop_reason") in NORMAL_STOPS

    @property
    def study(self) -> tuple[int, float] | None:
        """(K, P) of a delayed-data study run (--study-delay K > 0), else None; from
        config.toml, or summary.json for a run directory without it."""
        k = self.config.get("study-delay", (self.summary or {}).get("study_delay", 0))
        p = self.config.get(
            "study-delayed-fraction", (self.summary or {}).get("study_delayed_fraction", 0.0)
        )
        if not isinstance(k, int) or isinstance(k, bool) or k <= 0:
            return None
        return k, float(p)

    def study_score(self, updates: int = 50) -> float | None:
        """The Fig. 2 score: summary.json's study_score, or for a run without it (not finished)
        the mean of its last `updates` evaluations in metrics.jsonl."""
        score = (self.summary or {}).get("study_score")
        if isinstance(score, (int, float)) and not isinstance(score, bool):
            return float(score)
        return float(self.eval_r[-updates:].mean()) if self.eval_r.size else None

    def mean_eval_first(self, steps: float) -> float | None:
        """Mean evaluation return of the θs of the first `steps` timesteps (θ_0 included)."""
        keep = self.eval_t < steps
        return float(self.eval_r[keep].mean()) if keep.any() else None

    def mean_eval_final(self, steps: float) -> float | None:
        """Mean evaluation return of the θs of the run's final `steps` timesteps."""
        keep = self.eval_t >= self.timesteps - steps
        return float(self.eval_r[keep].mean()) if keep.any() else None


def read_rows(path: Path) -> list[dict[str, Any]]:
    """metrics.jsonl's rows; a last line still being written is left out."""
    text = path.read_text()
    if not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    rows = []
    for i, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except ValueError as exc:
            raise RunError(f"{path}:{i}: not a JSON line: {exc}") from None
        if not isinstance(row, dict) or not isinstance(row.get("update"), int):
            raise RunError(f"{path}:{i}: not a metrics row (no integer 'update')")
        rows.append(row)
    return rows


def current_rows(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The rows a restart did not supersede, in order (see the module docstring)."""
    kept: list[dict[str, Any]] = []
    for row in rows:
        if "timesteps" in row:
            # within one learner's rows updates only grow (its exit rows carry its last update)
            while kept and kept[-1]["update"] >= row["update"]:
                kept.pop()
        kept.append(row)
    return kept


def evaluations(rows: Sequence[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray]:
    """(timesteps of the evaluated θ, mean return) of every evaluation, by θ; the latest row of
    an evaluated θ counts when a restart evaluated it again."""
    at = {0: 0}
    for row in rows:
        if "timesteps" in row:
            at[row["update"]] = int(row["timesteps"])
    by_update: dict[int, float] = {}
    for row in rows:
        r, u = row.get("eval_return"), row.get("eval_update")
        if r is None or u is None:
            continue
        by_update[int(u)] = float(r)
    pairs = sorted((at[u], r) for u, r in by_update.items() if u in at)
    t = np.array([p[0] for p in pairs], dtype=np.int64)
    r = np.array([p[1] for p in pairs], dtype=np.float64)
    return t, r


def load_run(path: Path) -> Run:
    path = Path(path)
    metrics = path / METRICS
    if not metrics.is_file():
        raise RunError(f"{path}: not a run directory (no {METRICS})")
    try:
        rows = current_rows(read_rows(metrics))
        config = tomllib.loads((path / CONFIG).read_text()) if (path / CONFIG).is_file() else {}
        summary = json.loads((path / SUMMARY).read_text()) if (path / SUMMARY).is_file() else None
    except OSError as exc:
        raise RunError(f"{path}: {exc.strerror}: {exc.filename}") from None
    except (ValueError, tomllib.TOMLDecodeError) as exc:
        raise RunError(f"{path}: unreadable run file: {exc}") from None
    facts = {**(summary or {}), **config}
    if "env" not in facts or "method" not in facts:
        raise RunError(f"{path}: neither {CONFIG} nor {SUMMARY} names the env and method")
    updates = [r for r in rows if "timesteps" in r]
    eval_t, eval_r = evaluations(rows)
    seed = facts.get("seed")
    return Run(
        path=path,
        env=str(facts["env"]),
        method=str(facts["method"]),
        seed=int(seed) if isinstance(seed, int) else None,
        config=config,
        summary=summary,
        updates=updates[-1]["update"] if updates else 0,
        timesteps=int(updates[-1]["timesteps"]) if updates else 0,
        eval_t=eval_t,
        eval_r=eval_r,
    )


def find_runs(paths: Iterable[Path]) -> list[Run]:
    """The runs at or under each path (a run directory, or a directory of them, e.g. a sweep)."""
    found: list[Path] = []
    for p in map(Path, paths):
        if (p / METRICS).is_file():
            found.append(p)
        elif p.is_dir():
            inside = sorted(m.parent for m in p.rglob(METRICS))
            if not inside:
                raise RunError(f"{p}: no run directory in it (no {METRICS} at or under it)")
            found.extend(inside)
        else:
            raise RunError(f"{p}: no such directory")
    unique = list(dict.fromkeys(q.resolve() for q in found))
    return [load_run(q) for q in unique]


def variants(runs: Sequence[Run]) -> dict[Run, str]:
    """Each run's configuration apart from env, method and seed, as `key=value` text ("" when
    the runs differ in nothing else): what a sweep varied besides them."""
    keys = sorted({k for r in runs for k in r.config} - NOT_A_VARIANT)
    varied = [k for k in keys if len({_text(r.config.get(k)) for r in runs}) > 1]
    return {r: " ".join(f"{k}={_text(r.config.get(k))}" for k in varied) for r in runs}


def _text(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list):
        return ",".join(map(_text, value))
    if isinstance(value, dict):
        return json.dumps(value, sort_keys=True)
    return str(value)
