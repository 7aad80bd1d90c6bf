"""The fault matrix of docs/reliability.md: each fault and bad input, run N times, and its outcome.

Runs the scenarios of the fault tests (tests/integration/test_fuzz_run.py, test_resume.py,
test_churn.py, test_link_loss.py, test_slow_learner.py) through the same `run_*` functions and
the same `check_*` claims the tests use, as often and as long as asked, and prints one Markdown
row per scenario: how many runs, how many met every claim of the test, and the measured figures
(one value per run, or the range over the runs).

    python bench/fault_matrix.py                              # every scenario once, test sizes
    python bench/fault_matrix.py --repeat 3 --only fuzz,resume
    python bench/fault_matrix.py --fuzz-payloads 1000000 --cut-s 30 --stop-s 8 --kills 16

Real processes, real Zenoh over TCP, real MuJoCo; the link-loss scenario needs root (network
namespaces) and is reported as skipped otherwise. Every scenario takes 15 to 40 s on 2 cores.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))  # the scenarios live in tests/integration


@dataclass
class Row:
    fault: str
    runs: int = 0
    passed: int = 0
    skipped: str = ""
    figures: dict[str, list[float | str]] = field(default_factory=dict)
    failures: list[str] = field(default_factory=list)

    def add(self, name: str, value: float | str) -> None:
        self.figures.setdefault(name, []).append(value)


def _fmt(values: list[float | str]) -> str:
    nums = [v for v in values if isinstance(v, (int, float)) and not isinstance(v, bool)]
    if len(nums) != len(values):
        return ", ".join(str(v) for v in dict.fromkeys(values))
    if len(nums) == 1:
        v = nums[0]
        return f"{v:,.0f}" if float(v).is_integer() else f"{v:.2f}"
    lo, hi = min(nums), max(nums)
    if all(float(v).is_integer() for v in nums):
        return f"{lo:,.0f}" if lo == hi else f"{lo:,.0f}–{hi:,.0f}"
    return f"{lo:.2f}–{hi:.2f} (median {statistics.median(nums):.2f})"


# ====================================================================== the scenarios


def fuzz(args: argparse.Namespace, tmp: Path, i: int, row: Row) -> None:
    from tests.integration.test_fuzz_run import REASONS, check_fuzzed, run_fuzzed

    # the run must outlast the fuzz: about 25,000 payloads/s are published on 2 cores
    budget = max(400_000, 2 * args.fuzz_payloads)
    out = run_fuzzed(tmp, n_payloads=args.fuzz_payloads, budget=budget, seed=i)
    plan, summary = out["plan"], out["summary"]
    got = summary["rejected_by_reason"]
    row.add("payloads sent", len(plan.sends))
    row.add("rejections predicted", sum(plan.expected.values()))
    row.add("counted", sum(got.get(r, 0) for r in REASONS))
    row.add(
        "miscounted",
        sum(abs(got.get(r, 0) - plan.expected[r]) for r in REASONS) + got.get("inbox_overflow", 0),
    )
    row.add("fuzzed records taken in", sum(1 for w in summary["results_by_worker"] if "fuzz" in w))
    row.add("publish rate (payloads/s)", len(plan.sends) / out["fuzz_s"])
    row.add("updates during the fuzz", out["updates_synced"] - out["updates_before"])
    row.add("final eval return", summary["final_eval_return"])
    check_fuzzed(out)


def clean(args: argparse.Namespace, tmp: Path, i: int, row: Row) -> None:
    """The fuzz scenario's run with nothing fuzzed: the reference for its final eval return."""
    from tests.integration.test_fuzz_run import check_fuzzed, run_fuzzed

    out = run_fuzzed(tmp, n_payloads=0, budget=400_000, seed=i)
    row.add("final eval return", out["summary"]["final_eval_return"])
    row.add("rejected", out["summary"]["rejected"])
    check_fuzzed(out)


def resume(args: argparse.Namespace, tmp: Path, i: int, row: Row) -> None:
    from tests.integration.test_resume import check_kill_and_resume, run_kill_and_resume

    out = run_kill_and_resume(tmp)
    summary = out["summary"]
    row.add("killed at update", out["killed_at"])
    row.add("resumed from update", out["checkpoint"].update)
    row.add("pre-crash messages replayed", out["replayed"])
    row.add("stragglers of the old θ seen", out["stragglers"])
    row.add("counted other_incarnation", summary["rejected_by_reason"].get("other_incarnation", 0))
    row.add("updates at the end", summary["updates"])
    check_kill_and_resume(out)


def churn(args: argparse.Namespace, tmp: Path, i: int, row: Row) -> None:
    from tests.integration.test_churn import check_churn, run_churn

    out = run_churn(tmp, kills=args.kills, seed=i)
    rows, summary = out["rows"], out["summary"]
    kills = [t for t, what, _pid in out["events"] if what == "kill"]
    row.add("SIGKILLs", out["kills"])
    row.add(
        "s between kills", statistics.mean(b - a for a, b in zip(kills, kills[1:], strict=False))
    )
    row.add("workers whose results were used", len(summary["results_by_worker"]))
    row.add("fewest workers seen", min(m["workers"] for m in rows))
    row.add("updates during the churn", out["updates_at_churn_end"] - out["updates_at_churn_start"])
    row.add("longest update gap (s)", _longest_gap(rows, out))
    check_churn(out)


def _longest_gap(rows: list[dict], out: dict) -> float:
    lo, hi = out["updates_at_churn_start"], out["updates_at_churn_end"]
    walls = [m["wall_s"] for m in rows if lo <= m["update"] <= hi]
    return max((b - a for a, b in zip(walls, walls[1:], strict=False)), default=0.0)


def link_loss(args: argparse.Namespace, tmp: Path, i: int, row: Row) -> None:
    from tests.integration.test_link_loss import check_link_loss, run_link_loss
    from tests.netns import NetnsLab

    with NetnsLab() as lab:
        out = run_link_loss(lab, tmp, cut_s=args.cut_s)
    summary = out["summary"]
    row.add("link down (s)", args.cut_s)
    row.add("updates while down", out["rows_at_restore"] - out["rows_at_cut"])
    row.add("results over the cut link", out["cut_during"])
    row.add("s from link up to its next result", out["reconnect_s"])
    row.add("its results after", out["cut_after"])
    row.add("too_stale on return", summary["rejected_by_reason"].get("too_stale", 0))
    check_link_loss(out)


def slow_learner(args: argparse.Namespace, tmp: Path, i: int, row: Row) -> None:
    from tests.integration.test_slow_learner import check_slow_learner, run_slow_learner

    out = run_slow_learner(tmp, stop_s=args.stop_s)
    rows = out["rows"]
    before = max(m["mean_staleness"] for m in rows[: out["rows_at_stop"]])
    after = [m["mean_staleness"] for m in rows[out["rows_at_stop"] :]]
    peak = after.index(max(after))
    # updates from SIGCONT until the staleness is back to what it was before the stop
    caught_up = next((k for k in range(peak, len(after)) if after[k] <= before), len(after))
    changed = sum(out["conns_before"][p] != out["conns_after"][p] for p in out["conns_before"])
    row.add("learner stopped (s)", out["stopped_s"])
    row.add("fast publisher's put blocked (s)", out["fast_longest_put"][0])
    row.add("transports closed", changed + (out["fast_after"] != out["fast_before"]))
    row.add("learner RSS growth (MB)", (out["rss_peak"] - out["mem_before"]["VmRSS"]) / 2**20)
    row.add("peak mean staleness", after[peak])
    row.add("updates to catch up", caught_up)
    row.add("too_stale", out["summary"]["rejected_by_reason"].get("too_stale", 0))
    check_slow_learner(out)


def stopped_worker(args: argparse.Namespace, tmp: Path, i: int, row: Row) -> None:
    from tests.integration.test_slow_learner import check_stopped_worker, run_stopped_worker

    out = run_stopped_worker(tmp, stop_s=args.stop_s)
    changed = sum(out["conns_before"][p] != out["conns_after"][p] for p in out["conns_before"])
    row.add("worker stopped (s)", out["stopped_s"])
    row.add("updates meanwhile", out["rows_at_cont"] - out["rows_at_stop"])
    row.add("longest update gap (s)", out["longest_update_gap_s"])
    row.add("transports closed", changed)
    check_stopped_worker(out)


SCENARIOS: dict[str, tuple[str, Callable[..., None]]] = {
    "fuzz": ("≥100,000 fuzzed payloads on results/obs/status keys during training", fuzz),
    "clean": ("the same run, nothing fuzzed (reference)", clean),
    "resume": ("learner kill -9, `--resume` on the same port, workers left running", resume),
    "churn": ("worker processes SIGKILLed and restarted during a run", churn),
    "link_loss": ("a worker host's link down (network namespaces), then up", link_loss),
    "slow_learner": ("learner SIGSTOPped, then SIGCONT, workers sending", slow_learner),
    "stopped_worker": ("one worker SIGSTOPped, d = 267k (θ ≈ 1 MB)", stopped_worker),
}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeat", type=int, default=1, help="runs of each scenario")
    p.add_argument("--only", default="", help="comma-separated scenarios: " + ",".join(SCENARIOS))
    p.add_argument("--fuzz-payloads", type=int, default=100_000)
    p.add_argument("--kills", type=int, default=8, help="SIGKILLs in the churn scenario")
    p.add_argument("--cut-s", type=float, default=15.0, help="link-loss duration")
    p.add_argument("--stop-s", type=float, default=8.0, help="SIGSTOP duration")
    args = p.parse_args()
    names = [n for n in args.only.split(",") if n] or list(SCENARIOS)
    unknown = set(names) - set(SCENARIOS)
    if unknown:
        p.error(f"unknown scenarios: {', '.join(sorted(unknown))}")

    from tests.netns import netns_unavailable_reason

    rows = []
    t0 = time.monotonic()
    for name in names:
        label, fn = SCENARIOS[name]
        row = Row(label)
        if name == "link_loss" and (reason := netns_unavailable_reason()) is not None:
            row.skipped = reason
            rows.append(row)
            continue
        for i in range(args.repeat):
            row.runs += 1
            t = time.monotonic()
            with tempfile.TemporaryDirectory(prefix=f"dfd-{name}-") as tmp:
                try:
                    fn(args, Path(tmp), i, row)
                    row.passed += 1
                    verdict = "ok"
                except Exception as exc:  # a failed claim is a result of the bench, not a crash
                    row.failures.append(f"{type(exc).__name__}: {exc}"[:300])
                    verdict = "FAILED"
                    traceback.print_exc(file=sys.stderr)
            print(f"{name} run {i + 1}: {verdict} in {time.monotonic() - t:.0f} s", file=sys.stderr)
        rows.append(row)

    print(f"dfd fault matrix — {platform.node()}, {platform.machine()}, {_cpus()} CPUs, ", end="")
    print(f"{time.monotonic() - t0:.0f} s, command: python bench/fault_matrix.py {_argv()}\n")
    print("| fault or bad input | runs | met every claim | what happened (per run, or range) |")
    print("| --- | --- | --- | --- |")
    for row in rows:
        if row.skipped:
            print(f"| {row.fault} | 0 | skipped | {row.skipped} |")
            continue
        what = "; ".join(f"{k}: {_fmt(v)}" for k, v in row.figures.items())
        print(f"| {row.fault} | {row.runs} | {row.passed} | {what} |")
    for row in rows:
        for failure in row.failures:
            print(f"\nFAILED {row.fault}: {failure}")
    return 0 if all(r.passed == r.runs for r in rows) else 1


def _cpus() -> int:
    import os

    return len(os.sched_getaffinity(0))


def _argv() -> str:
    return " ".join(sys.argv[1:])


if __name__ == "__main__":
    raise SystemExit(main())
