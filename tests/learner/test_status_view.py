"""The status view's arithmetic and text, on reports made in the test (no Zenoh, no clock)."""

from __future__ import annotations

import io

import pytest

from dfd.learner.status_view import (
    FORGET_S,
    FleetWindow,
    build_views,
    complete,
    render_plain,
    render_rich,
)
from dfd.protocol.keys import Keys
from dfd.protocol.status import LearnerStatus, WorkerStatus, encode_status

K = Keys("hop")


def report(steps: int, busy: float = 0.5, envs: int = 4) -> bytes:
    return encode_status(WorkerStatus(busy=busy, env_steps=steps, rss=2**28, envs=envs, episodes=1))


def learner(workers: int = 2) -> LearnerStatus:
    return LearnerStatus(
        incarnation=7,
        env_id="Hopper-v5",
        method="dfd",
        update=40,
        timesteps=80_000,
        total_timesteps=3_000_000,
        updates_per_s=4.0,
        rate_window_s=10.0,
        eval_return=812.5,
        eval_update=35,
        eval_timesteps=70_000,
        workers=workers,
        wall_s=12.0,
    )


def test_env_steps_per_s_is_first_to_last_report_within_the_window() -> None:
    fleet = FleetWindow(window_s=5.0)
    for t, steps in [(0.0, 0), (2.0, 1000), (4.0, 3000), (6.0, 4000), (8.0, 8000)]:
        fleet.observe(K.status("w0"), report(steps), t)
    (row,) = fleet.rows("hop", now=9.0)
    # reports at 4, 6 and 8 are within 5 s of the last: (8000 - 3000) / (8 - 4)
    assert row.env_steps_per_s == pytest.approx(1250.0)
    assert (row.worker_id, row.envs, row.env_steps, row.last_seen_s) == ("w0", 4, 8000, 1.0)


def test_one_report_gives_no_rate_and_a_restarted_process_starts_over() -> None:
    fleet = FleetWindow(window_s=5.0)
    fleet.observe(K.status("w0"), report(500), 1.0)
    assert fleet.rows("hop", 1.0)[0].env_steps_per_s is None
    fleet.observe(K.status("w0"), report(900), 3.0)
    assert fleet.rows("hop", 3.0)[0].env_steps_per_s == pytest.approx(200.0)
    fleet.observe(K.status("w0"), report(100), 5.0)  # counted from 0 again
    assert fleet.rows("hop", 5.0)[0].env_steps_per_s is None
    fleet.observe(K.status("w0"), report(700), 7.0)
    assert fleet.rows("hop", 7.0)[0].env_steps_per_s == pytest.approx(300.0)


def test_bad_reports_are_counted_not_shown() -> None:
    fleet = FleetWindow(window_s=5.0)
    fleet.observe(K.status("w0"), b"\x81\xa4busy\xc3", 0.0)  # busy: true
    fleet.observe("dfd/hop/status", report(1), 0.0)  # no worker id
    fleet.observe("elsewhere/x", report(1), 0.0)
    assert fleet.malformed == 3 and fleet.runs() == set()
    assert "ignored 3 malformed" in render_plain([], malformed=3)


def test_silent_workers_are_forgotten() -> None:
    fleet = FleetWindow(window_s=5.0)
    fleet.observe(K.status("old"), report(1), 0.0)
    fleet.observe(K.status("new"), report(1), FORGET_S)
    fleet.forget(FORGET_S + 1.0)
    assert [r.worker_id for r in fleet.rows("hop", FORGET_S + 1.0)] == ["new"]


def test_views_cover_every_run_heard_of_and_complete_waits_for_two_reports_each() -> None:
    fleet = FleetWindow(window_s=5.0)
    fleet.observe(K.status("w0"), report(0), 0.0)
    fleet.observe(K.status("w1"), report(0), 0.5)
    fleet.observe(Keys("orphan").status("w9"), report(0), 0.5)
    views = build_views({}, {"hop": learner(2)}, fleet, now=1.0)
    assert [v.run_id for v in views] == ["hop", "orphan"]
    assert views[1].learner is None and views[1].env_id is None
    assert not complete(views, fleet)  # orphan has no learner: wait the window out
    hop = build_views({}, {"hop": learner(2)}, fleet, now=1.0, run_id="hop")
    assert [v.run_id for v in hop] == ["hop"] and not complete(hop, fleet)
    fleet.observe(K.status("w0"), report(100), 2.0)
    assert not complete(hop, fleet)
    fleet.observe(K.status("w1"), report(100), 2.5)
    assert complete(build_views({}, {"hop": learner(2)}, fleet, now=3.0, run_id="hop"), fleet)


def test_plain_text_has_every_figure() -> None:
    fleet = FleetWindow(window_s=5.0)
    fleet.observe(K.status("host-1-0"), report(0, busy=0.25), 0.0)
    fleet.observe(K.status("host-1-0"), report(4000, busy=0.75), 2.0)
    text = render_plain(build_views({}, {"hop": learner(1)}, fleet, now=2.5))
    lines = text.splitlines()
    assert lines[0] == "run hop  env Hopper-v5  method dfd"
    assert "  updates/s     4.00 (last 10 s)" in lines
    assert "  updates       40" in lines
    assert "  timesteps     80000 of 3000000 (2.7%)" in lines
    assert "  last eval     812.50 at 70000 timesteps (update 35)" in lines
    assert "  workers       1 alive, 1 reporting" in lines
    assert lines[-1].split() == ["host-1-0", "0.75", "4", "2000.0", "0.5"]


def test_the_terminal_tables_render() -> None:
    from rich.console import Console

    fleet = FleetWindow(window_s=5.0)
    fleet.observe(K.status("host-1-0"), report(0), 0.0)
    console = Console(width=160, record=True, file=io.StringIO())
    console.print(render_rich(build_views({}, {"hop": learner(1)}, fleet, now=1.0)))
    out = console.export_text()
    assert "Hopper-v5" in out and "80,000 / 3,000,000" in out and "host-1-0" in out
    assert "812.5 (70,000)" in out
