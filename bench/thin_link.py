"""The thin-link scenario of tests/integration/test_thin_link.py, longer and repeated.

A worker host (`dfd-worker --workers 2`) behind tbf 1 Mbit/s and a 50 ms one-way delay trains
Hopper-v5 beside a LAN worker host (`--workers 1`); each row is one run of the test's scenario
(`run_thin_link`, same hosts, same figures) with a longer measuring window: the learner's
updates/s, the thin host's busy fraction, each host's mean staleness on arrival and share of the
results, and the bytes received on the thin host's link per update ÷ a raw float32 θ.

    sudo python bench/thin_link.py                       # router, then direct, 60 s windows
    sudo python bench/thin_link.py --repeat 3 --window-s 30 --host-links router
    sudo python bench/thin_link.py --host-links router --theta-delta replay,sign

`--theta-delta` is the learner's θ between keyframes (every 500 updates): sign deltas or exact
replays. Beside the link's bytes, the TCP payload the thin host received from the learner (the
kernel's socket counters: no headers, no bare ACKs of its own uploads).

Needs root (network namespaces, tc). Where the kernel has no sch_netem, the delay comes from a
relay on the thin host (the "delay" column says which).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))  # the scenario lives in tests/integration

from tests.integration.test_thin_link import check_thin_link, run_thin_link  # noqa: E402
from tests.netns import NetnsLab, netns_unavailable_reason, tc_unavailable_reason  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--window-s", type=float, default=60.0)
    ap.add_argument("--host-links", default="router,direct", help="the thin host's --host-link")
    ap.add_argument(
        "--control", action="store_true", help="also a run with the thin host's link unshaped"
    )
    ap.add_argument("--theta-delta", default="sign", help="comma-separated: sign, replay")
    args = ap.parse_args()
    reason = netns_unavailable_reason() or tc_unavailable_reason("tbf")
    if reason is not None:
        sys.exit(f"cannot build a thin-link test host: {reason}")
    print(f"load average {os.getloadavg()}; window {args.window_s:g} s per run")
    print()
    print(
        "| θ between keyframes | thin host link | delay | updates/s | thin busy | LAN busy "
        "| thin staleness | LAN staleness | thin share of results | B/update on thin link "
        "| ÷ raw θ | payload B/update | ÷ raw θ | test claims |"
    )
    print(
        "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: "
        "| ---: | --- |"
    )
    runs = [
        (delta, link, True)
        for delta in args.theta_delta.split(",")
        for link in args.host_links.split(",")
    ]
    if args.control:
        runs += [(delta, "router", False) for delta in args.theta_delta.split(",")]
    for _ in range(args.repeat):
        for delta, link, shaped in runs:
            with tempfile.TemporaryDirectory(prefix="dfd-thin-") as tmp, NetnsLab() as lab:
                out = run_thin_link(
                    lab, Path(tmp), window_s=args.window_s, host_link=link, shaped=shaped,
                    theta_delta=delta,
                )  # fmt: skip
            try:
                check_thin_link(out)
                claims = "met"
            except AssertionError as exc:
                claims = f"failed: {str(exc).splitlines()[0][:60]}"
            share = out["thin_results"] / max(1, out["thin_results"] + out["lan_results"])
            raw = out["raw_theta"]
            print(
                f"| {delta} | {link} | {out['delay']} | {out['updates_per_s']:.1f} "
                f"| {out['thin_busy']:.3f} "
                f"| {out['lan_busy']:.3f} | {out['thin_staleness']:.2f} "
                f"| {out['lan_staleness']:.2f} | {share:.2f} "
                f"| {out['thin_rx_per_update']:,.0f} "
                f"| {out['thin_rx_per_update'] / raw:.3f} "
                f"| {out['thin_payload_per_update']:,.0f} "
                f"| {out['thin_payload_per_update'] / raw:.3f} | {claims} |",
                flush=True,
            )
    print(f"\nload average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
