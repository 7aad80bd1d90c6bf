"""Learner throughput under load: the real learner on one core, synthetic workers on another.

`dfd-learner serve` runs pinned to one CPU (`taskset`); a client process pinned to another CPU
plays the workers over real Zenoh (TCP on 127.0.0.1, client mode, like `dfd-worker`). It fetches
the run config, follows the θ the learner publishes, and sends valid records at a controlled
rate: the learner's incarnation in the key, seeds at valid offsets of the noise table with random
signs, the update of the newest θ received, length 1 (within every env's limit), random rewards,
`--per-message` records per message spread over `--publishers` worker keys. With `--senders S`
each message is a host relay's instead (dfd-worker --relay-ms): its records are named as the shares
of S rollout processes in the message's senders attachment (dfd/protocol/relay.py), which the
learner decodes and counts per process; `--publishers` then counts relays.

Reported per offered rate:

* records/s offered, and records lost (anything the learner dropped or rejected, by reason, from
  its summary.json and checkpoint counters); a point "keeps up" when nothing was lost;
* updates/s and records/s used (updates × N), over the measurement window;
* latency from the N-th result of each batch to θ_{u+1}: results are sent in one FIFO stream, so
  with nothing lost the batch of update u → u+1 is records [uN, (u+1)N) in send order; latency =
  arrival of θ_{u+1} at the client − send time of record (u+1)N − 1 (p50/p99; both clocks are the
  host's CLOCK_MONOTONIC). Not reported for points that lost records;
* the learner's CPU use (utime + stime / wall) over the window.

`--learner-option NAME="ARGS"` (repeatable) adds a variant of this checkout's learner with those
extra `serve` options, e.g. `--learner-option merge="--batch-order merge"`, measured point by point
beside the plain one. Updates may then use more than N results (merge): records used and the
N-th-result latency follow each update's own batch size from metrics.jsonl.

`--baseline REF` runs the learner of another git revision (its learner/ and protocol/ extracted
to a temporary directory and put first on PYTHONPATH) point by point next to this checkout's, so
the ratio comes from one run on the same noisy machine.

    python bench/learner_load.py --baseline 73f5c78
    python bench/learner_load.py --configs ant400 --rates 20000,50000,100000 --seconds 8
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shlex
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class Config:
    name: str
    env: str
    hidden: str
    batch_size: int
    d: int
    obs_dim: int
    act_dim: int


CONFIGS = {
    # Hopper-v5 with the paper's 64-64 gaussian-mlp: d = 5,318.
    "hopper40": Config("hopper40", "Hopper-v5", "64,64", 40, 5318, 11, 3),
    # N = 160: the default N for 1,024 one-env workers (max(20, E / 6.4)).
    "hopper160": Config("hopper160", "Hopper-v5", "64,64", 160, 5318, 11, 3),
    # The same d with N = 400: ≥ 100k records/s used needs 250 updates/s.
    "hopper400": Config("hopper400", "Hopper-v5", "64,64", 400, 5318, 11, 3),
    # Ant-v5 (105 observations with contact forces, 8 actions), 64-64: d = 11,984, N = 400 as in
    # the paper's Ant runs.
    "ant400": Config("ant400", "Ant-v5", "64,64", 400, 11984, 105, 8),
}
DEFAULT_RATES = {
    "hopper40": "5000,20000,40000",
    "hopper160": "50000,100000",
    "hopper400": "50000,100000",
    "ant400": "20000,50000,100000",
}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


# ---------------------------------------------------------------------------------- the client


def run_client(a: argparse.Namespace) -> None:
    """The synthetic workers: prints one JSON object with the send and θ-arrival logs."""
    import msgpack
    import zenoh

    from dfd.protocol.keys import Keys
    from dfd.protocol.runconfig import decode_run_config
    from dfd.protocol.zenoh_config import build_config

    conf = build_config(
        mode="client",
        listen=(),
        connect=(f"tcp/127.0.0.1:{a.port}",),
        config_file=None,
        multicast=False,
    )
    keys = Keys(a.run_id)
    session = zenoh.open(conf)
    try:
        cfg = None
        deadline = time.monotonic() + 60
        while cfg is None and time.monotonic() < deadline:
            for reply in session.get(keys.config, timeout=1.0):
                if reply.ok is not None:
                    cfg = decode_run_config(reply.ok.payload.to_bytes())
            if cfg is None:
                time.sleep(0.2)
        if cfg is None:
            raise SystemExit("no run config from the learner")
        theta_log: list[tuple[int, float]] = []
        newest = [-1]

        def on_theta(sample: zenoh.Sample) -> None:
            t = time.monotonic()
            obj = msgpack.unpackb(sample.payload.to_bytes())
            if obj[1] == cfg.incarnation and obj[2] > newest[0]:
                newest[0] = obj[2]
                theta_log.append((obj[2], t))

        sub = session.declare_subscriber(keys.theta, on_theta)
        for reply in session.get(keys.latest_theta, timeout=5.0):
            if reply.ok is not None:
                on_theta(reply.ok)
        while newest[0] < 0:
            time.sleep(0.01)
        attachment = None
        if a.senders:
            from dfd.protocol.relay import encode_senders

            s = min(a.senders, a.per_message)
            counts = [a.per_message // s + (j < a.per_message % s) for j in range(s)]
            attachment = encode_senders(list(range(s)), counts)
        pubs = [
            session.declare_publisher(
                keys.results_for(cfg.incarnation, f"load{w}"),
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
            for w in range(a.publishers)
        ]
        rng = np.random.default_rng(a.seed)
        pool = 1 << 16
        offsets = rng.integers(0, cfg.noise_size - a.d, size=pool, endpoint=True)
        signs = rng.integers(0, 2, size=pool)
        seeds = np.where(signs == 1, offsets, -(offsets + 1))
        rewards = rng.normal(size=pool)
        # Each record is [reward, seed, 1, update]; all but the update is packed once.
        prefixes = [
            b"\x94" + msgpack.packb(float(r)) + msgpack.packb(int(s)) + b"\x01"
            for r, s in zip(rewards.tolist(), seeds.tolist(), strict=True)
        ]
        m = a.per_message
        header = msgpack.Packer().pack_array_header(m)
        send_t: list[float] = []
        t0 = time.monotonic()
        end = t0 + a.seconds
        sent = 0
        i = 0
        w = 0
        while True:
            now = time.monotonic()
            if now >= end:
                break
            due = int((now - t0) * a.rate)
            if sent + m > due:
                time.sleep(min(0.0005, (sent + m - due) / a.rate))
                continue
            upd = msgpack.packb(newest[0])
            if i + m > pool:
                i = 0
            payload = header + b"".join(p + upd for p in prefixes[i : i + m])
            i += m
            if attachment is None:
                pubs[w].put(payload)
            else:
                pubs[w].put(payload, attachment=attachment)
            w = (w + 1) % len(pubs)
            send_t.append(time.monotonic())
            sent += m
        time.sleep(a.linger)
        sub.undeclare()
        for p in pubs:
            p.undeclare()
        json.dump(
            {
                "t0": t0,
                "end": end,
                "per_message": m,
                "sent": sent,
                "send_t": send_t,
                "theta": theta_log,
            },
            sys.stdout,
        )
    finally:
        session.close()


# ---------------------------------------------------------------------------------- CPU cost


def run_cpu(a: argparse.Namespace) -> None:
    """The learner's CPU time per record ingested and per update, in this process, no transport.

    Per round: N valid records (messages of `per_message`, for the current update) are encoded
    outside the timed parts, then ingested as the loop does (`ingest_result_messages` on the
    round's messages, one drain; `--per-message-ingest`: `ingest_results` one message at a
    time, as revisions before block ingest did), then one update
    is made and θ encoded; the metrics row is approximated by `json.dumps` of step's fields.
    """
    from dfd.learner.options import LearnerOptions
    from dfd.learner.service import Learner
    from dfd.protocol.codec import encode_theta
    from dfd.protocol.keys import Keys
    from dfd.protocol.records import Result, encode_results

    cfg = CONFIGS[a.config]
    hidden = tuple(int(h) for h in cfg.hidden.split(","))
    opts = LearnerOptions(
        env=cfg.env, run_id="cpu", batch_size=cfg.batch_size, hidden=hidden, eval_episodes=0,
        noise_size=a.noise_size,
    ).validate()  # fmt: skip
    learner = Learner.create(opts, cfg.obs_dim, cfg.act_dim, 1000)
    assert learner.spec.num_params == cfg.d
    key = Keys("cpu").results_for(learner.incarnation, "w0")
    rng = np.random.default_rng(0)
    n, m = cfg.batch_size, a.per_message
    clock = time.process_time
    block = hasattr(learner, "ingest_result_messages") and not a.per_message_ingest
    t_ingest = t_step = t_encode = t_row = 0.0
    records = 0
    for i in range(a.rounds + a.rounds // 10):
        offsets = rng.integers(0, a.noise_size - cfg.d, size=n, endpoint=True)
        seeds = np.where(rng.random(n) < 0.5, offsets, -(offsets + 1)).tolist()
        rewards = rng.normal(size=n).tolist()
        # --staleness S: each record of one of the last S + 1 θs, as a batch from many workers is
        updates = np.maximum(0, learner.update - rng.integers(0, a.staleness + 1, size=n)).tolist()
        rs = [Result(rw, sd, 1, u) for rw, sd, u in zip(rewards, seeds, updates, strict=True)]
        payloads = [encode_results(rs[j : j + m]) for j in range(0, n, m)]
        c0 = clock()
        if block:  # as the loop does: everything drained before an update, as one block
            learner.ingest_result_messages([(key, p) for p in payloads])
        else:
            for p in payloads:
                learner.ingest_results(key, p)
        c1 = clock()
        fields = learner.step()
        c2 = clock()
        encode_theta(learner.theta_message(1))
        c3 = clock()
        json.dumps(fields)
        c4 = clock()
        if i >= a.rounds // 10:  # the first tenth warms caches and the noise table's pages
            t_ingest += c1 - c0
            t_step += c2 - c1
            t_encode += c3 - c2
            t_row += c4 - c3
            records += n
    rounds = a.rounds
    json.dump(
        {
            "record_us": 1e6 * t_ingest / records,
            "step_ms": 1e3 * t_step / rounds,
            "encode_ms": 1e3 * t_encode / rounds,
            "row_ms": 1e3 * t_row / rounds,
        },
        sys.stdout,
    )


def cpu_table(a: argparse.Namespace, variants: list[tuple[str, Path | None]]) -> None:
    print("| config | learner | ingest µs/record | step ms | θ encode ms | row ms | "
          "one core: updates/s | one core: records/s |")  # fmt: skip
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for name in a.configs.split(","):
        cfg = CONFIGS[name]
        for tag, path in variants:
            env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
            if path is not None:
                env["PYTHONPATH"] = str(path)
            rounds = max(20, int(a.cpu_rounds * 40 / cfg.batch_size))
            out = subprocess.run(
                ["taskset", "-c", str(a.learner_cpu), sys.executable, __file__, "_cpu",
                 "--config", name, "--rounds", str(rounds), "--per-message",
                 str(a.per_message), "--noise-size", str(a.noise_size),
                 "--staleness", str(a.staleness),
                 *(["--per-message-ingest"] if a.per_message_ingest else [])],
                env=env, check=True, capture_output=True, text=True,
            ).stdout  # fmt: skip
            r = json.loads(out)
            per_update_ms = r["step_ms"] + r["encode_ms"] + r["row_ms"]
            ups = 1e3 / (per_update_ms + cfg.batch_size * r["record_us"] / 1e3)
            print(
                f"| {name} | {tag} | {r['record_us']:.2f} | {r['step_ms']:.3f} | "
                f"{r['encode_ms']:.3f} | {r['row_ms']:.3f} | {ups:,.0f} | "
                f"{ups * cfg.batch_size:,.0f} |",
                flush=True,
            )


# ---------------------------------------------------------------------------------- one point


def baseline_tree(ref: str, where: Path) -> Path:
    """learner/ and protocol/ of git revision `ref` laid out as an importable `dfd` package."""
    root = where / f"baseline-{ref.replace('/', '_')}"
    (root / "dfd").mkdir(parents=True)
    archive = subprocess.run(
        ["git", "-C", str(REPO), "archive", ref, "learner", "protocol"],
        check=True,
        capture_output=True,
    ).stdout
    subprocess.run(["tar", "-x", "-C", str(root / "dfd")], input=archive, check=True)
    return root


def run_point(
    cfg: Config,
    rate: int,
    a: argparse.Namespace,
    tmp: Path,
    pythonpath: Path | None,
    tag: str,
    extra: tuple[str, ...] = (),
) -> dict:
    port = free_port()
    run_id = f"load-{cfg.name}-{tag}-{rate}"
    run_dir = tmp / run_id
    env = dict(os.environ)
    for k in [k for k in env if k.startswith("DFD_")]:
        env.pop(k)
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)
    learner_cmd = [
        "taskset", "-c", str(a.learner_cpu),
        sys.executable, "-c", "from dfd.learner.cli import main; main()", "serve",
        "--env", cfg.env, "--hidden", cfg.hidden, "--batch-size", str(cfg.batch_size),
        "--total-timesteps", str(10**12), "--eval-episodes", "0",
        "--listen", f"tcp/127.0.0.1:{port}", "--run-id", run_id, "--run-dir", str(run_dir),
        "--noise-size", str(a.noise_size), "--progress", "log", *extra,
    ]  # fmt: skip
    learner = subprocess.Popen(
        learner_cmd, env=env, stdout=subprocess.DEVNULL, stderr=open(tmp / f"{run_id}.log", "w")
    )
    try:
        client_cmd = [
            "taskset", "-c", str(a.client_cpu), sys.executable, __file__, "_client",
            "--port", str(port), "--run-id", run_id, "--rate", str(rate),
            "--seconds", str(a.seconds), "--per-message", str(a.per_message),
            "--publishers", str(a.publishers), "--d", str(cfg.d), "--linger", "1.0",
            "--senders", str(a.senders),
        ]  # fmt: skip
        client = subprocess.Popen(client_cmd, stdout=subprocess.PIPE, text=True)
        # CPU of the learner over the measurement window, sampled from here.
        time.sleep(a.warmup + 0.0)
        while not (run_dir / "metrics.jsonl").exists() and client.poll() is None:
            time.sleep(0.05)
        cpu0, wall0 = cpu_seconds(learner.pid), time.monotonic()
        spy = None
        if a.py_spy:
            spy = subprocess.Popen(
                ["taskset", "-c", str(a.client_cpu), str(Path(sys.executable).with_name("py-spy")),
                 "record", "--format", "raw", "--rate", "200", "--nonblocking",
                 "--pid", str(learner.pid), "--duration", str(int(a.seconds - a.warmup)),
                 "-o", str(a.py_spy / f"{run_id}.txt")],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            )  # fmt: skip
        out, _ = client.communicate(timeout=a.seconds + 120)
        cpu1, wall1 = cpu_seconds(learner.pid), time.monotonic()
        if spy is not None:
            spy.wait(timeout=60)
        if client.returncode != 0:
            raise RuntimeError(f"client failed ({client.returncode})")
    finally:
        learner.send_signal(signal.SIGTERM)
        try:
            learner.wait(timeout=a.stop_timeout)
        except subprocess.TimeoutExpired:
            learner.kill()
            learner.wait()
    log = json.loads(out)
    summary_path = run_dir / "summary.json"
    if not summary_path.exists():  # killed before its backlog was through: losses unknown
        tail = (tmp / f"{run_id}.log").read_text().splitlines()[-3:]
        print(f"{run_id}: no summary.json; learner log ends {tail}", file=sys.stderr)
        summary, counters = None, None
    else:
        from dfd.learner.state import load_state

        summary = json.loads(summary_path.read_text())
        counters = load_state(run_dir / "checkpoint.npz").counters
    sizes = {}
    if (run_dir / "metrics.jsonl").exists():
        for line in (run_dir / "metrics.jsonl").read_text().splitlines():
            row = json.loads(line)
            if "batch_size" in row:
                sizes[row["update"]] = row["batch_size"]
    return analyse(cfg, rate, a, log, summary, counters, (cpu0, wall0, cpu1, wall1), sizes)


def analyse(cfg, rate, a, log, summary, counters, cpu_window, sizes=None) -> dict:
    """`sizes`: update → results its batch used (metrics.jsonl); N for updates not listed."""
    n = cfg.batch_size
    sizes = sizes or {}
    cpu0, wall0, cpu1, wall1 = cpu_window
    in_window = [u for u, t in log["theta"] if wall0 <= t <= wall1]
    cpu_updates = in_window[-1] - in_window[0] if len(in_window) > 1 else 0
    t0 = log["t0"]
    lo, hi = t0 + a.warmup, log["end"]
    send_t = np.array(log["send_t"])
    cum = np.arange(1, send_t.size + 1) * log["per_message"]  # records sent up to message k
    theta = [(u, t) for u, t in log["theta"] if lo <= t <= hi]
    top = max([u for u, _t in log["theta"]] + [0])
    # results taken through θ_u: update v (v = 1..u) made θ_v from sizes[v] results
    taken = np.concatenate([[0], np.cumsum([sizes.get(v, n) for v in range(1, top + 1)])])
    span = theta[-1][1] - theta[0][1] if len(theta) > 1 else 0.0
    updates_s = (theta[-1][0] - theta[0][0]) / span if span > 0 else 0
    used_s = (taken[theta[-1][0]] - taken[theta[0][0]]) / span if span > 0 else 0
    lost_by: dict[str, int] = {}
    lost = None
    if summary is not None:
        lost_by = {
            k.removeprefix("batcher_"): v
            for k, v in counters.items()
            if k in ("batcher_overflow_dropped", "batcher_stale_dropped", "batcher_discarded") and v
        }
        for k, v in summary["rejected_by_reason"].items():
            if v and k != "too_stale":  # too_stale repeats batcher_stale_dropped
                lost_by[k] = v
        lost = sum(lost_by.values())
    latency = []
    if lost == 0:
        for u, t in theta:
            k = int(np.searchsorted(cum, taken[u]))  # message holding θ_u's last record
            if u >= 1 and k < send_t.size:
                latency.append(t - send_t[k])
    lat = np.array(latency) * 1e3
    return {
        "config": cfg.name,
        "rate": rate,
        "per_message": log["per_message"],
        "senders": a.senders,
        "sent": log["sent"],
        "lost": lost,
        "lost_by": lost_by,
        "updates_s": updates_s,
        "used_s": used_s,
        "p50_ms": float(np.percentile(lat, 50)) if lat.size else None,
        "p99_ms": float(np.percentile(lat, 99)) if lat.size else None,
        "cpu": (cpu1 - cpu0) / (wall1 - wall0),
        "cpu_ms_per_update": 1e3 * (cpu1 - cpu0) / cpu_updates if cpu_updates else None,
        "updates": summary["updates"] if summary else None,
    }


def fmt(x, spec: str) -> str:
    return "—" if x is None else format(x, spec)


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "_client":
        p = argparse.ArgumentParser()
        for name, typ in (("port", int), ("run-id", str), ("rate", float), ("seconds", float),
                          ("per-message", int), ("publishers", int), ("d", int),
                          ("linger", float), ("seed", int), ("senders", int)):  # fmt: skip
            p.add_argument(f"--{name}", type=typ, default=0)
        run_client(p.parse_args(sys.argv[2:]))
        return
    if len(sys.argv) > 1 and sys.argv[1] == "_cpu":
        p = argparse.ArgumentParser()
        p.add_argument("--config")
        for name in ("rounds", "per-message", "noise-size", "staleness"):
            p.add_argument(f"--{name}", type=int)
        p.add_argument("--per-message-ingest", action="store_true")
        run_cpu(p.parse_args(sys.argv[2:]))
        return
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--configs", default=",".join(CONFIGS), help=f"of {', '.join(CONFIGS)}")
    p.add_argument("--rates", default="", help="offered records/s, comma separated")
    p.add_argument("--seconds", type=float, default=6.0, help="sending time per point")
    p.add_argument("--warmup", type=float, default=1.5, help="seconds not measured")
    p.add_argument("--per-message", type=int, default=16, help="records per message")
    p.add_argument("--publishers", type=int, default=8, help="worker keys the client uses")
    p.add_argument(
        "--senders",
        type=int,
        default=0,
        help="rollout processes each message names, as a host relay's (0: a worker's own)",
    )
    p.add_argument("--noise-size", type=int, default=2**26)
    p.add_argument("--learner-cpu", type=int, default=0)
    p.add_argument("--client-cpu", type=int, default=1)
    p.add_argument("--baseline", default="", help="git revision to measure side by side")
    p.add_argument(
        "--learner-option",
        action="append",
        default=[],
        metavar='NAME="ARGS"',
        help="a variant of this learner with extra serve options, measured side by side",
    )
    p.add_argument("--json", type=Path, help="also write the rows here")
    p.add_argument("--cpu", action="store_true", help="only the CPU cost per record and per update")
    p.add_argument("--cpu-rounds", type=int, default=1500, help="updates timed at N = 40")
    p.add_argument(
        "--staleness",
        type=int,
        default=0,
        help="--cpu: records of the last S + 1 θs, uniformly (0: all of θ_u)",
    )
    p.add_argument(
        "--per-message-ingest",
        action="store_true",
        help="--cpu: ingest one message at a time instead of one block per drain (the loop's way)",
    )
    p.add_argument("--keep", action="store_true", help="keep the run dirs and logs")
    p.add_argument("--stop-timeout", type=float, default=30.0, help="for the learner's exit")
    p.add_argument("--py-spy", type=Path, help="profile the learner with py-spy into this dir")
    a = p.parse_args()
    rows = []
    keep = contextlib.nullcontext(tempfile.mkdtemp(prefix="dfd-load-"))
    with keep if a.keep else tempfile.TemporaryDirectory(prefix="dfd-load-") as td:
        tmp = Path(td)
        variants = [("this", None)]
        if a.baseline:
            variants.insert(0, (a.baseline, baseline_tree(a.baseline, tmp)))
        extras = {"this": ()}
        for spec in a.learner_option:
            name, _, args = spec.partition("=")
            variants.append((name, None))
            extras[name] = tuple(shlex.split(args))
        print(f"load before: {os.getloadavg()[0]:.2f}", flush=True)
        if a.cpu:
            cpu_table(a, [v for v in variants if v[0] not in extras or v[0] == "this"])
            print(f"load after: {os.getloadavg()[0]:.2f}", flush=True)
            return
        for name in a.configs.split(","):
            cfg = CONFIGS[name]
            for rate in [int(float(r)) for r in (a.rates or DEFAULT_RATES[name]).split(",")]:
                for tag, path in variants:
                    extra = extras.get(tag, ())
                    row = run_point(cfg, rate, a, tmp, path, tag.replace("/", "_"), extra)
                    row["learner"] = tag
                    rows.append(row)
                    print(json.dumps(row), flush=True)
        print(f"load after: {os.getloadavg()[0]:.2f}", flush=True)
    print()
    print("| config | learner | offered rec/s | lost | updates/s | used rec/s | "
          "p50 ms | p99 ms | learner CPU | CPU ms/update |")  # fmt: skip
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for r in rows:
        if r["lost"] is None:
            lost = "? (killed with a backlog)"
        else:
            lost = f"{r['lost']:,}" + (f" ({', '.join(r['lost_by'])})" if r["lost"] else "")
        print(
            f"| {r['config']} | {r['learner']} | {r['rate']:,} | {lost} | "
            f"{r['updates_s']:.1f} | {r['used_s']:,.0f} | {fmt(r['p50_ms'], '.2f')} | "
            f"{fmt(r['p99_ms'], '.2f')} | {r['cpu']:.2f} | {fmt(r['cpu_ms_per_update'], '.2f')} |"
        )
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
