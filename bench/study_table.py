"""The delayed-data study (paper Fig. 2) as a table: per env, delay K × delayed fraction P, the
median study score over seeds (the mean evaluation over each run's last 50 updates) and its range.

    python bench/study_table.py runs/fig2
    python bench/study_table.py docs/results/runs-fig2

The same scores `dfd-learner plot` draws as box plots (P = 0 holds nothing back, so its runs stand
in every K row, as in the figure).
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def main() -> None:
    from dfd.lab.report import study_data
    from dfd.lab.runs import find_runs

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("paths", nargs="+", type=Path)
    args = ap.parse_args()
    data = study_data(find_runs(args.paths))
    if not data:
        sys.exit("no delayed-data study runs with a score under " + " ".join(map(str, args.paths)))
    for env, cells in data.items():
        ks = sorted({k for k, _ in cells})
        ps = sorted({p for _, p in cells})
        print(f"{env}: study score, median (range) [seeds]\n")
        print("| K \\ P | " + " | ".join(f"{p:g}" for p in ps) + " |")
        print("|---|" + "---:|" * len(ps))
        for k in ks:
            row = []
            for p in ps:
                v = cells.get((k, p), [])
                if not v:
                    row.append("–")
                    continue
                row.append(f"{statistics.median(v):.0f} ({min(v):.0f}–{max(v):.0f}) [{len(v)}]")
            print(f"| {k} | " + " | ".join(row) + " |")
        every = [s for v in cells.values() for s in v]
        print(f"\n{len(every)} scores; all cells: median {statistics.median(every):.0f}\n")


if __name__ == "__main__":
    main()
