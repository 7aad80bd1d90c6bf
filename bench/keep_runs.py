"""Copy run directories into the repository, small: what `dfd-learner table` and `plot` read.

    python bench/keep_runs.py runs/real10m docs/results/runs

Each run directory under SRC (one holding metrics.jsonl and config.toml) is copied to the same
relative path under DST with its config.toml and summary.json as they are and metrics.jsonl cut
to the fields the reports and docs use (update, timesteps, wall_s, the evaluation, batch size,
delayed fraction, staleness, the batch's mean return and length; floats to 7 significant
digits, absent ones left out): about a quarter of the size.
Checkpoints and logs are left behind. `dfd-learner table DST` and `dfd-learner plot DST` then
give the same tables and figures as on SRC.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

FIELDS = (
    "update",
    "timesteps",
    "wall_s",
    "eval_return",
    "eval_update",
    "final",
    "batch_size",
    "delayed_fraction",
    "mean_staleness",
    "batch_return_mean",
    "batch_length_mean",
    "discarded",
)


def _short(value: object) -> object:
    """Floats to 7 significant digits (float32's precision; returns to 0.01 below 100,000)."""
    return float(f"{value:.7g}") if isinstance(value, float) else value


def keep(src: Path, dst: Path) -> list[Path]:
    kept = []
    for metrics in sorted(src.rglob("metrics.jsonl")):
        run = metrics.parent
        if not (run / "config.toml").is_file():
            continue
        out = dst / run.relative_to(src)
        out.mkdir(parents=True, exist_ok=True)
        for name in ("config.toml", "summary.json"):
            if (run / name).is_file():
                shutil.copyfile(run / name, out / name)
        with metrics.open() as fin, (out / "metrics.jsonl").open("w") as fout:
            for line in fin:
                try:
                    row = json.loads(line)
                except json.JSONDecodeError:
                    continue  # a line cut by a kill: the readers skip it too
                if isinstance(row, dict):
                    slim = {k: _short(row[k]) for k in FIELDS if row.get(k) is not None}
                    fout.write(json.dumps(slim, separators=(",", ":")) + "\n")
        kept.append(out)
    return kept


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("src", type=Path)
    ap.add_argument("dst", type=Path)
    args = ap.parse_args()
    for out in keep(args.src, args.dst):
        size = sum(p.stat().st_size for p in out.iterdir())
        print(f"{out}: {size / 1024:.0f} KiB")


if __name__ == "__main__":
    main()
