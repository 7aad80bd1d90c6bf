"""The virtual-time cluster: its cost model, its ordering of events, its run directory.

The simulation drives the real Learner and the real Engine; what is its own is the clock. These
tests check the clock's promises: durations come from the cost model (a worker twice as slow
delivers half the results; virtual time is env steps × step cost ÷ workers), messages are late by
the latency (a longer latency makes results staler), the same options give the same run, and the
run directory follows the learner's contract.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from dfd.lab.sim import CostModel, SimOptions, VirtualCluster
from dfd.learner.options import LearnerOptions
from dfd.learner.state import load_state

ENV = "InvertedPendulum-v5"
NOISE = 2**20


def _opts(tmp_path: Path, name: str, **kw) -> LearnerOptions:
    base = {
        "env": ENV,
        "seed": 3,
        "total_timesteps": 6000,
        "batch_size": 8,
        "eval_episodes": 2,
        "eval_every": 2,
        "noise_size": NOISE,
        "hidden": (8,),
        "run_dir": tmp_path / name,
    }
    base.update(kw)
    return LearnerOptions(**base)


def _cost(**kw) -> CostModel:
    return CostModel(step_s_by_k={4: 4e-3}, update_base_s=1e-3, update_per_result_s=0.0, **kw)


def _rows(run_dir: Path) -> list[dict]:
    return [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines() if x]


# ---------------------------------------------------------------------- the cost model


def test_step_cost_is_exact_where_measured_and_interpolated_per_env_between() -> None:
    cost = CostModel(step_s_by_k={1: 100e-6, 16: 16 * 60e-6})
    assert cost.step_s(1) == 100e-6
    assert cost.step_s(16) == 16 * 60e-6
    per_env_4 = cost.step_s(4) / 4
    # log-linear in K between the measured per-env costs: geometric mean at K = 4
    assert per_env_4 == pytest.approx(math.sqrt(100e-6 * 60e-6), rel=1e-9)
    assert cost.step_s(64) == pytest.approx(64 * 60e-6)  # beyond: the largest K's per-env cost
    assert cost.update_s(40) == pytest.approx(cost.update_base_s + 40 * cost.update_per_result_s)


def test_cost_model_round_trips_through_its_file(tmp_path: Path) -> None:
    cost = _cost(latency_s=0.004, speed_spread=0.3)
    path = tmp_path / "cost.json"
    path.write_text(json.dumps(cost.to_dict()))
    assert CostModel.from_file(path) == cost
    assert CostModel.from_file(path, latency_s=0.5).latency_s == 0.5
    with_ingest = _cost(ingest_per_message_s=5e-6, ingest_per_result_s=1e-6)
    path.write_text(json.dumps(with_ingest.to_dict()))
    assert CostModel.from_file(path) == with_ingest
    assert with_ingest.ingest_s(4) == pytest.approx(9e-6)
    # a file from before ingest was costed: taking messages in is free, as it was
    old = {k: v for k, v in cost.to_dict().items() if not k.startswith("ingest")}
    path.write_text(json.dumps(old))
    assert CostModel.from_file(path).ingest_s(100) == 0.0


# ---------------------------------------------------------------------- the clock


def test_virtual_time_is_env_steps_times_step_cost_over_workers(tmp_path: Path) -> None:
    opts = SimOptions(learner=_opts(tmp_path, "t"), workers=3, envs_per_worker=4)
    cluster = VirtualCluster(opts, _cost(speed_spread=0.0))
    summary = cluster.run(tmp_path / "t")
    steps = summary["sim"]["env_steps_simulated"]  # training and evaluation, all workers
    expected = steps / 4 * 4e-3 / 3
    # every worker steps all the time; the run ends within one step and one update of the budget
    assert summary["wall_s"] == pytest.approx(expected, rel=0.05)
    assert summary["timesteps"] >= 6000


def test_observation_statistics_reach_the_learner_before_a_second_has_passed(
    tmp_path: Path,
) -> None:
    """On a fast cluster a whole run can take less than obs_stat_every_s of virtual time; the
    learner's normalizer must still have the workers' observations (sent by their count), all
    but the last tenth or so of each worker's."""
    opts = SimOptions(learner=_opts(tmp_path, "o"), workers=3, envs_per_worker=4)
    cost = CostModel(step_s_by_k={4: 1e-4}, update_base_s=1e-4, update_per_result_s=0.0)
    cluster = VirtualCluster(opts, cost)
    summary = cluster.run(tmp_path / "o")
    every_s = cluster.learner.run_config.obs_stat_every_s
    assert summary["wall_s"] < every_s / 4  # a time cadence alone would have sent nothing
    got = cluster.learner.obs_stat.count
    sent = sum(w.engine.obs_sent for w in cluster.workers)
    assert 0 < got <= sent
    assert got >= 0.8 * summary["sim"]["env_steps_simulated"]
    assert load_state(tmp_path / "o" / "checkpoint.npz").obs_count == got


def test_a_slower_worker_steps_and_delivers_proportionally_less(tmp_path: Path) -> None:
    """Three times the step cost: a third of the env steps, and about a third of the results
    (their episodes' lengths differ a little, as their θs do)."""
    opts = SimOptions(
        learner=_opts(tmp_path, "s", total_timesteps=20_000), workers=2, envs_per_worker=4
    )
    cluster = VirtualCluster(opts, _cost(speed_spread=0.0))
    cluster.workers[1].step_s *= 3.0
    summary = cluster.run(tmp_path / "s")
    fast, slow = (w.engine.env_steps for w in cluster.workers)
    assert fast / slow == pytest.approx(3.0, rel=0.02)
    by = summary["results_by_worker"]
    assert by["sim/worker-0"] / by["sim/worker-1"] == pytest.approx(3.0, rel=0.4)


def test_the_same_options_give_the_same_run(tmp_path: Path) -> None:
    runs = []
    for name in ("a", "b"):
        opts = SimOptions(learner=_opts(tmp_path, name), workers=3, envs_per_worker=4)
        VirtualCluster(opts, _cost(speed_spread=0.5)).run(tmp_path / name)
        runs.append(_rows(tmp_path / name))
    assert runs[0] == runs[1]
    assert len(runs[0]) > 10


def test_latency_makes_results_staler(tmp_path: Path) -> None:
    staleness = {}
    for latency in (1e-3, 0.2):
        name = f"l{latency}"
        opts = SimOptions(
            learner=_opts(tmp_path, name, total_timesteps=10_000), workers=4, envs_per_worker=4
        )
        VirtualCluster(opts, _cost(latency_s=latency, speed_spread=0.0)).run(tmp_path / name)
        rows = [r for r in _rows(tmp_path / name) if "mean_staleness" in r]
        staleness[latency] = sum(r["mean_staleness"] for r in rows) / len(rows)
    # θ and results each take 0.2 s: an episode of a few tens of ms starts on a θ several
    # updates old
    assert staleness[0.2] > staleness[1e-3] + 1.0


def test_results_reach_the_learner_in_virtual_time_order(tmp_path: Path) -> None:
    opts = SimOptions(learner=_opts(tmp_path, "o"), workers=5, envs_per_worker=4)
    cluster = VirtualCluster(opts, _cost(speed_spread=0.8))
    seen: list[float] = []
    ingest = cluster._ingest

    def spy(t: float, kind: str, payload: object) -> float:
        seen.append(t)
        return ingest(t, kind, payload)

    cluster._ingest = spy  # type: ignore[method-assign]
    cluster.run(tmp_path / "o")
    assert len(seen) > 20
    assert seen == sorted(seen)
    rows = [r for r in _rows(tmp_path / "o") if "wall_s" in r]
    walls = [r["wall_s"] for r in rows]
    # the learner is busy for update_s (1 ms here) per update: publications are that far apart
    gaps = [b - a for a, b in zip(walls, walls[1:], strict=False)]
    assert min(gaps) >= 0.0009


_KINDS: dict[str, list[tuple[str, int]]] = {}
"""(kind, senders named) of each message a `_spied_run` took in, by run name."""


def _spied_run(
    tmp_path: Path, name: str, cost: CostModel, per_host: int = 1
) -> tuple[list, list, dict]:
    """A run of 4 workers whose ingests [(t, kind, cost)] and updates [(start, done, ingests
    before it)] are recorded."""
    opts = SimOptions(
        learner=_opts(tmp_path, name, total_timesteps=10_000),
        workers=4,
        envs_per_worker=4,
        workers_per_host=per_host,
    )
    cluster = VirtualCluster(opts, cost)
    ingests: list[tuple[float, float]] = []
    updates: list[tuple[float, float]] = []
    kinds = _KINDS[name] = []
    ingest, update = cluster._ingest, cluster._update

    def ingest_spy(t: float, kind: str, payload: object) -> float:
        c = ingest(t, kind, payload)
        ingests.append((t, c))
        kinds.append((kind, len(payload) if kind == "relayed" else 0))
        return c

    def update_spy(s: float) -> None:
        update(s)
        updates.append((s, cluster._free_at, len(ingests)))

    cluster._ingest = ingest_spy  # type: ignore[method-assign]
    cluster._update = update_spy  # type: ignore[method-assign]
    return ingests, updates, cluster.run(tmp_path / name)


def test_taking_messages_in_keeps_the_learner_busy(tmp_path: Path) -> None:
    """Each message costs the learner ingest_s of its records: between two updates it is busy
    for at least the messages it took in, and an update waits for its pass's drain."""
    per_message = 0.5e-3
    cost = _cost(speed_spread=0.0, ingest_per_message_s=per_message, ingest_per_result_s=0.1e-3)
    ingests, updates, summary = _spied_run(tmp_path, "busy", cost)
    assert len(updates) > 10
    assert all(c >= per_message for _, c in ingests)
    for (_, done, a), (start, _, b) in zip(updates, updates[1:], strict=False):
        assert b > a  # every pass takes something in
        assert start >= done + sum(c for _, c in ingests[a:b]) - 1e-12
        assert all(t <= start for t, _ in ingests[a:b])  # nothing from after the update began
    free = _spied_run(tmp_path, "free", _cost(speed_spread=0.0))
    assert all(c == 0.0 for _, c in free[0])
    # the same env steps: the learner, not the workers, is what the cost slowed
    free_gaps = [b[0] - a[1] for a, b in zip(free[1], free[1][1:], strict=False)]
    gaps = [b[0] - a[1] for a, b in zip(updates, updates[1:], strict=False)]
    assert sum(gaps) / len(gaps) > sum(free_gaps) / len(free_gaps) + per_message


def test_a_relayed_message_costs_its_message_and_each_sender_it_names(tmp_path: Path) -> None:
    per_message, per_result, per_sender = 0.2e-3, 0.01e-3, 0.05e-3
    cost = _cost(
        speed_spread=0.0,
        ingest_per_message_s=per_message,
        ingest_per_result_s=per_result,
        ingest_per_sender_s=per_sender,
    )
    ingests, _, _ = _spied_run(tmp_path, "relay-cost", cost, per_host=4)
    relayed = [
        (c, n) for (_, c), (kind, n) in zip(ingests, _KINDS["relay-cost"], strict=True)
        if kind == "relayed"
    ]  # fmt: skip
    assert relayed and max(n for _, n in relayed) > 1
    for c, n in relayed:
        assert c >= per_message + n * (per_sender + per_result) - 1e-12


def test_a_learner_slower_than_its_messages_still_updates(tmp_path: Path) -> None:
    """Messages cost more than the time between them: every pass drains only what had arrived
    when it began, so updates go on (fewer of them, on staler results) instead of the learner
    draining forever."""
    cost = _cost(speed_spread=0.0, ingest_per_message_s=20e-3)
    ingests, updates, summary = _spied_run(tmp_path, "slow", cost)
    busy = sum(c for _, c in ingests)
    assert busy > summary["wall_s"] / 2  # the learner spends most of the run taking messages in
    assert len(updates) >= 3
    assert summary["timesteps"] >= 10_000
    rows = [r for r in _rows(tmp_path / "slow") if "mean_staleness" in r]
    free = _spied_run(tmp_path, "free", _cost(speed_spread=0.0))[1]
    assert len(updates) < len(free)
    assert max(r["mean_staleness"] for r in rows) > 0


_SHARES: dict[str, list[list[str]]] = {}
"""The senders named in each relayed message of a `_sends` run, by run name."""
_OBS: dict[str, int] = {}
"""Observation delta messages of a `_sends` run, by run name."""


def _sends(
    tmp_path: Path,
    name: str,
    results_every_s: float,
    workers: int = 4,
    per_host: int = 1,
    relay_every_s: float = 0.001,
) -> tuple[dict, int]:
    """Virtual send times of each sender's results messages, and the records they carried."""
    opts = SimOptions(
        learner=_opts(tmp_path, name, total_timesteps=10_000),
        workers=workers,
        envs_per_worker=4,
        results_every_s=results_every_s,
        workers_per_host=per_host,
        relay_every_s=relay_every_s,
    )
    cluster = VirtualCluster(opts, _cost(speed_spread=0.0))
    times: dict[str, list[float]] = {}
    records = 0
    send = cluster._send
    shares = _SHARES.setdefault(name, [])

    def send_spy(t: float, kind: str, payload: object) -> None:
        nonlocal records
        if kind == "results":
            key, results = payload
            times.setdefault(key, []).append(t)
            records += len(results)
        elif kind == "relayed":  # a host relay's message: [(worker key, results)]
            host = payload[0][0].rsplit(".", 1)[0]
            times.setdefault(host, []).append(t)
            records += sum(len(results) for _, results in payload)
            shares.append([key for key, _ in payload])
        elif kind == "obs":
            _OBS[name] = _OBS.get(name, 0) + 1
        send(t, kind, payload)

    cluster._send = send_spy  # type: ignore[method-assign]
    cluster.run(tmp_path / name)
    return times, records


def test_a_results_interval_spaces_each_workers_messages(tmp_path: Path) -> None:
    """--results-every-ms: no worker sends results twice within the interval; without it the
    worker's own rule sends more often, and the same results travel in fewer messages."""
    floor = 0.05
    spaced, spaced_records = _sends(tmp_path, "spaced", floor)
    free, free_records = _sends(tmp_path, "free", 0.0)
    assert len(spaced) == len(free) == 4
    gaps = [b - a for ts in spaced.values() for a, b in zip(ts, ts[1:], strict=False)]
    free_gaps = [b - a for ts in free.values() for a, b in zip(ts, ts[1:], strict=False)]
    assert gaps and min(gaps) >= floor - 1e-12
    assert min(free_gaps) < floor
    per_message = spaced_records / sum(map(len, spaced.values()))
    assert per_message > free_records / sum(map(len, free.values()))
    config = (tmp_path / "spaced" / "config.toml").read_text()
    assert f"sim-results-every-s = {floor!r}" in config
    assert "sim-results-every-s" not in (tmp_path / "free" / "config.toml").read_text()


def test_a_hosts_workers_send_their_results_together(tmp_path: Path) -> None:
    """--workers-per-host: each worker sends by its own rule to its host's relay, which sends what
    it holds as one message at most every --relay-ms, naming each worker's share; fewer messages
    carry more results each, and the learner counts them under each worker's own id."""
    every = 0.004
    alone, alone_records = _sends(tmp_path, "alone", 0.0, workers=8)
    relayed, relayed_records = _sends(
        tmp_path, "relayed", 0.0, workers=8, per_host=4, relay_every_s=every
    )
    assert sorted(alone) == [f"sim/worker-{w}" for w in range(8)]
    assert sorted(relayed) == ["sim/host-0", "sim/host-1"]
    gaps = [b - a for ts in relayed.values() for a, b in zip(ts, ts[1:], strict=False)]
    assert gaps and min(gaps) >= every - 1e-12
    alone_messages = sum(map(len, alone.values()))
    relayed_messages = sum(map(len, relayed.values()))
    assert relayed_messages < alone_messages
    assert relayed_records / relayed_messages > alone_records / alone_messages
    shares = _SHARES["relayed"]
    assert any(len(set(keys)) > 1 for keys in shares)  # several workers' results in a message
    for keys in shares:
        assert len({k.rsplit(".", 1)[0] for k in keys}) == 1  # of one host
    # the relay merges its workers' observation deltas too
    assert 0 < _OBS["relayed"] < _OBS["alone"]
    summary = json.loads((tmp_path / "relayed" / "summary.json").read_text())
    assert set(summary["results_by_worker"]) == {f"sim/host-{w // 4}.{w % 4}" for w in range(8)}
    config = (tmp_path / "relayed" / "config.toml").read_text()
    assert "sim-workers-per-host = 4" in config and f"sim-relay-every-s = {every!r}" in config


def test_ingest_is_measured_for_options_without_a_run_id() -> None:
    """`simulate` without --cost measures the cost model before any run id is chosen."""
    from dfd.lab.sim import measure_ingest_s

    opts = LearnerOptions(env=ENV, noise_size=NOISE, hidden=(8,))
    assert opts.run_id == ""
    per_message, per_record = measure_ingest_s(opts, records=256, repeats=2)
    assert per_message > 0.0
    assert per_record >= 0.0
    assert per_message + 16 * per_record < 1e-2  # 16 records cost well under the 10 ms a message


# ---------------------------------------------------------------------- the run directory


def test_run_directory_follows_the_learner_contract(tmp_path: Path) -> None:
    run = tmp_path / "rd"
    opts = SimOptions(learner=_opts(tmp_path, "rd"), workers=2, envs_per_worker=4)
    summary = VirtualCluster(opts, _cost()).run(run)
    for name in ("metrics.jsonl", "summary.json", "config.toml", "checkpoint.npz"):
        assert (run / name).is_file(), name
    on_disk = json.loads((run / "summary.json").read_text())
    assert on_disk["updates"] == summary["updates"] == load_state(run / "checkpoint.npz").update
    assert on_disk["sim"]["workers"] == 2 and on_disk["sim"]["envs_in_flight"] == 8
    rows = [r for r in _rows(run) if "timesteps" in r]
    assert [r["update"] for r in rows] == list(range(1, len(rows) + 1))
    for key in ("timesteps", "wall_s", "delayed_fraction", "mean_staleness", "eval_return"):
        assert key in rows[-1]
    assert any(r["eval_return"] is not None for r in rows)
    assert "sim-workers = 2" in (run / "config.toml").read_text()


def test_simulate_command_writes_a_run(tmp_path: Path) -> None:
    cost = tmp_path / "cost.json"
    cost.write_text(json.dumps(_cost().to_dict()))
    run = tmp_path / "cli"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "dfd.learner",
            "simulate",
            "--env",
            ENV,
            "--workers",
            "3",
            "--envs-per-worker",
            "4",
            "--total-timesteps",
            "3000",
            "--batch-size",
            "8",
            "--hidden",
            "8",
            "--noise-size",
            str(NOISE),
            "--cost",
            str(cost),
            "--run-dir",
            str(run),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["sim"]["workers"] == 3 and summary["timesteps"] >= 3000
    # what it prints is rounded (summary.json keeps every digit)
    final = summary["final_eval_return"]
    line = proc.stdout.strip().splitlines()[-1]
    assert line.startswith(f"{summary['updates']:,d} updates, {summary['timesteps']:,d} timesteps")
    assert line.endswith(
        f"final eval {final:.1f} (mean of {summary['final_eval_count']} evaluations in "
        f"timesteps 0-{summary['timesteps']:,d})"
    ), line
    bad = subprocess.run(
        [
            sys.executable,
            "-m",
            "dfd.learner",
            "simulate",
            "--env",
            ENV,
            "--workers",
            "0",
            "--noise-size",
            str(NOISE),
            "--cost",
            str(cost),
            "--run-dir",
            str(tmp_path / "x"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2 and "--workers" in bad.stderr


def test_auto_batch_size_follows_the_simulated_envs_in_flight(tmp_path: Path) -> None:
    lo = _opts(
        tmp_path, "auto", total_timesteps=30_000, batch_size="auto", batch_per_env=1.0, batch_min=4
    )
    opts = SimOptions(learner=lo, workers=3, envs_per_worker=4)
    VirtualCluster(opts, _cost(speed_spread=0.0)).run(tmp_path / "auto")
    sizes = [r["batch_size"] for r in _rows(tmp_path / "auto") if "batch_size" in r]
    # workers report their envs with their first results, as the service does: every batch,
    # the first included, is sized for 3 workers × 4 envs × 1.0 (not --batch-min's 4)
    assert len(sizes) > 5 and set(sizes) == {12}


def test_simulate_runs_the_delayed_data_study(tmp_path: Path) -> None:
    """`simulate --study-delay 2 --study-delayed-fraction 0.5`: after the warm-up every batch
    is half θ_{u−2}, and summary.json has the Fig. 2 score."""
    cost = tmp_path / "cost.json"
    cost.write_text(json.dumps(_cost().to_dict()))
    run = tmp_path / "study"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "dfd.learner",
            "simulate",
            "--env",
            ENV,
            "--workers",
            "2",
            "--envs-per-worker",
            "4",
            "--total-timesteps",
            "4000",
            "--batch-size",
            "8",
            "--hidden",
            "4",
            "--noise-size",
            "65536",
            "--study-delay",
            "2",
            "--study-delayed-fraction",
            "0.5",
            "--eval-every",
            "1",
            "--eval-episodes",
            "2",
            "--cost",
            str(cost),
            "--run-dir",
            str(run),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["study_delay"] == 2 and summary["study_delayed_fraction"] == 0.5
    # the learner's evaluation history (update, timesteps, mean), as its checkpoint keeps it
    history = json.loads(load_state(run / "checkpoint.npz").config)["eval_history"]
    last = [m for _u, _t, m in sorted(history)][-50:]
    assert len(last) > 10 and summary["study_score_count"] == len(last)
    assert summary["study_score"] == pytest.approx(sum(last) / len(last))
    rows = [r for r in _rows(run) if "timesteps" in r]
    assert len(rows) > 10
    for r in rows:  # row u is the update made at u − 1: the warm-up's are rows 1 and 2
        want = (0, 0.0, 0.0) if r["update"] <= 2 else (4, 0.5, 1.0)
        assert (r["delayed_count"], r["delayed_fraction"], r["mean_staleness"]) == want, r
    assert summary["discarded"] > 0  # 8 episodes in flight for N = 8: many come back late
    assert "study-delay = 2" in (run / "config.toml").read_text()
    # every evaluation the learner completed is in metrics.jsonl, also those that completed
    # between the same two updates as a newer one (rows of their own)
    logged = {
        (r["eval_update"], r["eval_return"]) for r in _rows(run) if r.get("eval_return") is not None
    }
    assert logged == {(u, m) for u, _t, m in history}
    assert any("timesteps" not in r and not r.get("final") for r in _rows(run))


def test_a_run_continues_from_a_checkpoint_on_another_cluster(tmp_path: Path) -> None:
    """--start-from: θ, optimizer and budget spent from the checkpoint, fresh workers; the same
    checkpoint and options give the same continuation."""
    first = SimOptions(learner=_opts(tmp_path, "first"), workers=3, envs_per_worker=4)
    done = VirtualCluster(first, _cost()).run(tmp_path / "first")
    ckpt = tmp_path / "first" / "checkpoint.npz"
    before = load_state(ckpt)
    rows = []
    for name in ("then", "again"):
        lo = _opts(tmp_path, name, total_timesteps=12_000)
        cont = SimOptions(learner=lo, workers=5, envs_per_worker=4, start_from=ckpt)
        cluster = VirtualCluster(cont, _cost())
        # before any step it holds the checkpoint's θ and counts its budget as spent
        assert (cluster.learner.theta == before.theta).all()
        assert cluster.learner.update == before.update == done["updates"]
        summary = cluster.run(tmp_path / name)
        rows.append(_rows(tmp_path / name))
    updates = [r["update"] for r in rows[0] if "timesteps" in r]
    assert updates[0] == before.update + 1  # the row of the first update after the checkpoint
    # counted from the checkpoint's budget on (its pending results may make the first batch)
    assert min(r["timesteps"] for r in rows[0] if "timesteps" in r) >= before.timesteps
    assert summary["sim"]["workers"] == 5 and summary["timesteps"] >= 12_000
    assert rows[0] == rows[1]
    assert "sim-start-from" in (tmp_path / "then" / "config.toml").read_text()


def test_start_from_a_file_that_is_not_a_checkpoint_is_a_clear_error(tmp_path: Path) -> None:
    cost = tmp_path / "cost.json"
    cost.write_text(json.dumps(_cost().to_dict()))
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a checkpoint")
    for path, says in ((tmp_path / "none.npz", "no such file"), (junk, "--start-from")):
        proc = subprocess.run(
            [sys.executable, "-m", "dfd.learner", "simulate", "--env", ENV, "--workers", "2",
             "--noise-size", str(NOISE), "--cost", str(cost), "--hidden", "8",
             "--run-dir", str(tmp_path / "x"), "--start-from", str(path)],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert proc.returncode == 2, proc.stderr[-2000:]
        assert says in proc.stderr and "Traceback" not in proc.stderr
