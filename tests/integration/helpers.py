"""Running a real learner and real workers for integration tests (threads or processes)."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import zenoh

from dfd.learner.options import LearnerOptions
from dfd.learner.service import serve
from dfd.learner.state import load_state
from dfd.protocol.codec import ThetaMessage
from dfd.protocol.keys import Keys, parse_results_key_worker
from dfd.protocol.noise import NoiseTable
from dfd.protocol.runconfig import decode_run_config
from dfd.protocol.zenoh_config import build_config
from dfd.worker.options import WorkerOptions
from dfd.worker.service import run_worker
from dfd.worker.transport import open_worker_transport

DELTA_TRAIN = {
    "policy": "linear",
    "sigma": 0.1,
    "batch_size": 20,
    "eval_every": 2,
    "eval_episodes": 4,
    "seed": 3,
    "keyframe_every": 500,  # deltas between keyframes (the default sends every θ in full)
}
"""A small run that sends θ as deltas between keyframes (the default sends every θ in full)."""

SMALL_NOISE = 2**22  # 16 MiB: plenty of distinct offsets for d of a few thousand


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LearnerThread:
    """`serve` on a thread of this process; `stop()` asks it to end like SIGINT would."""

    def __init__(self, opts: LearnerOptions) -> None:
        self.opts = opts
        self.stop_event = threading.Event()
        self.code: int | None = None
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, name="learner", daemon=True)

    def _run(self) -> None:
        try:
            self.code = serve(self.opts, stop=self.stop_event)
        except BaseException as exc:  # surfaced by join()
            self.error = exc

    def start(self) -> LearnerThread:
        self.thread.start()
        return self

    def join(self, timeout: float) -> int:
        self.thread.join(timeout)
        if self.thread.is_alive():
            self.stop_event.set()
            self.thread.join(30)
            raise AssertionError(f"learner did not finish within {timeout} s")
        if self.error is not None:
            raise self.error
        assert self.code is not None
        return self.code


class WorkerThread:
    def __init__(self, opts: WorkerOptions, index: int = 0) -> None:
        self.opts = opts
        self.stop_event = threading.Event()
        self.code: int | None = None
        self.error: BaseException | None = None
        self.thread = threading.Thread(
            target=self._run, args=(index,), name=f"worker-{index}", daemon=True
        )

    def _run(self, index: int) -> None:
        try:
            self.code = run_worker(self.opts, self.stop_event, index)
        except BaseException as exc:
            self.error = exc

    def start(self) -> WorkerThread:
        self.thread.start()
        return self

    def stop(self, timeout: float = 20.0) -> None:
        self.stop_event.set()
        self.thread.join(timeout)
        assert not self.thread.is_alive(), "worker did not stop"
        if self.error is not None:
            raise self.error


def learner_options(tmp_path: Path, port: int, **kw) -> LearnerOptions:
    base = LearnerOptions(
        env="InvertedPendulum-v5",
        run_dir=tmp_path / "run",
        run_id="test",
        listen=(f"tcp/127.0.0.1:{port}",),
        noise_size=SMALL_NOISE,
        progress="log",
        checkpoint_every=5,
    )
    return dataclasses.replace(base, **kw).validate()


def worker_options(port: int, **kw) -> WorkerOptions:
    base = WorkerOptions(connect=(f"tcp/127.0.0.1:{port}",), run_id="test", wait_s=60.0)
    return dataclasses.replace(base, **kw).validate()


def read_metrics(run_dir: Path) -> list[dict]:
    path = run_dir / "metrics.jsonl"
    text = path.read_text()
    if not text.endswith("\n"):  # the learner is writing the last line: read up to it
        text = text[: text.rfind("\n") + 1]
    return [json.loads(line) for line in text.splitlines() if line.strip()]


def checkpoint_counter(run_dir: Path, name: str) -> int:
    """A counter (e.g. `rejected_malformed`) of the newest checkpoint; 0 while there is none.

    The learner writes its checkpoint every few updates: a counter there has been counted by the
    learner, whereas a message seen by the test may still wait in the learner's inbox.
    """
    from dfd.learner.state import load_state

    path = run_dir / "checkpoint.npz"
    return load_state(path).counters.get(name, 0) if path.exists() else 0


def read_summary(run_dir: Path) -> dict:
    return json.loads((run_dir / "summary.json").read_text())


def wait_for(pred, timeout: float, interval: float = 0.1) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(interval)
    return bool(pred())


def cli(*args: str) -> list[str]:
    """The installed console script, run with this interpreter (works inside any venv)."""
    name, rest = args[0], list(args[1:])
    module = {"dfd-learner": "dfd.learner", "dfd-worker": "dfd.worker"}[name]
    return [sys.executable, "-m", module, *rest]


def terminate(proc: subprocess.Popen, timeout: float = 20.0) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            return proc.wait(timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL) if _own_group(proc) else proc.kill()
            proc.wait()
            raise AssertionError(f"{proc.args} did not exit within {timeout} s of SIGINT") from None
    return proc.returncode


def _own_group(proc: subprocess.Popen) -> bool:
    try:
        return os.getpgid(proc.pid) == proc.pid
    except ProcessLookupError:
        return False


# ---------------------------------------------------------------- fault scenarios (subprocesses)
TRAIN_ARGS = (
    "--policy", "linear", "--sigma", "0.1", "--batch-size", "20",
    "--eval-every", "2", "--eval-episodes", "4", "--seed", "3",
)  # fmt: skip
"""The training setup of test_training.py's dfd case, for runs started as processes."""


def learner_cmd(
    run_dir: Path,
    *,
    listen: str,
    budget: int | str,
    run_id: str,
    env: str = "InvertedPendulum-v5",
    train: tuple[str, ...] = TRAIN_ARGS,
    extra: tuple[str, ...] = (),
) -> list[str]:
    """`dfd-learner serve` for a scenario test: small noise table, plain log lines."""
    return cli(
        "dfd-learner", "serve", "--env", env, "--run-id", run_id, "--run-dir", str(run_dir),
        "--listen", listen, "--noise-size", str(SMALL_NOISE), "--total-timesteps", str(budget),
        *train, "--progress", "log", *extra,
    )  # fmt: skip


def worker_cmd(connect: str, run_id: str, envs: int = 2, seed: int | None = None) -> list[str]:
    seed_args = ("--seed", str(seed)) if seed is not None else ()
    return cli(
        "dfd-worker", "--connect", connect, "--run-id", run_id, "--workers", "1",
        "--envs-per-worker", str(envs), *seed_args, "--wait-s", "60",
    )  # fmt: skip


def spawn(cmd: list[str], log: Path) -> subprocess.Popen:
    """Start a process whose output goes to `log` (never an unread pipe)."""
    with log.open("a") as out:
        return subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)


# ---------------------------------------------------------------- a Zenoh client of the test
class Observer:
    """A client session of the test that records every result message it sees, with a clock."""

    def __init__(self, port: int, keys: Keys) -> None:
        self.keys = keys
        config = build_config(
            mode="client", connect=(f"tcp/127.0.0.1:{port}",), connect_timeout_s=2.0
        )
        self.session = _open(config, timeout=60)
        self.lock = threading.Lock()
        self.messages: list[tuple[float, int, str, bytes]] = []
        self.statuses: list[tuple[float, str]] = []  # (when, worker id) of each status report
        self._sub = self.session.declare_subscriber(keys.results_all, self._on_result)
        self._status_sub = self.session.declare_subscriber(keys.status_all, self._on_status)

    def _on_result(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        inc, _worker = parse_results_key_worker(key)
        with self.lock:
            self.messages.append((time.monotonic(), inc, key, sample.payload.to_bytes()))

    def _on_status(self, sample: zenoh.Sample) -> None:
        worker = self.keys.worker_id_of(sample.key_expr)
        with self.lock:
            self.statuses.append((time.monotonic(), worker))

    def status_reporters(self, since: float = 0.0) -> set[str]:
        """Workers whose status reports were seen from time `since` on."""
        with self.lock:
            return {w for t, w in self.statuses if t >= since}

    def send_sentinel(self, incarnation: int) -> None:
        """A malformed result message (`rejected_malformed` + 1 at the learner) after everything
        this session has seen: once a checkpoint counts it, the learner has drained the messages
        it forwarded here before it."""
        self.replay([(0.0, incarnation, self.keys.results_for(incarnation, "sentinel"), b"")])

    def incarnation(self, timeout: float = 1.0) -> int | None:
        for reply in self.session.get(self.keys.config, timeout=timeout):
            if reply.ok is not None:
                return decode_run_config(reply.ok.payload.to_bytes()).incarnation
        return None

    def wait_incarnation(self, timeout: float) -> int | None:
        """The learner's incarnation, asked until it answers or `timeout` seconds have passed."""
        deadline = time.monotonic() + timeout
        while (inc := self.incarnation()) is None and time.monotonic() < deadline:
            time.sleep(0.1)
        return inc

    def since(self, t: float, incarnation: int) -> list[tuple[float, int, str, bytes]]:
        with self.lock:
            return [m for m in self.messages if m[0] >= t and m[1] == incarnation]

    def of_worker(self, worker: str, since: float = 0.0) -> int:
        """Result messages of `worker` seen from time `since` on."""
        with self.lock:
            keys = [key for t, _inc, key, _p in self.messages if t >= since]
        return sum(1 for key in keys if parse_results_key_worker(key)[1] == worker)

    def replay(self, messages: list[tuple[float, int, str, bytes]]) -> None:
        """Publish the messages again, as they were (not delivered to this session itself)."""
        for _t, _inc, key, payload in messages:
            self.session.put(
                key,
                payload,
                congestion_control=zenoh.CongestionControl.BLOCK,
                allowed_destination=zenoh.Locality.REMOTE,
            )

    def close(self) -> None:
        self._status_sub.undeclare()
        self._sub.undeclare()
        self.session.close()


def _open(config: zenoh.Config, timeout: float) -> zenoh.Session:
    deadline = time.monotonic() + timeout
    while True:
        try:
            return zenoh.open(config)
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


class Probe:
    """The worker's θ intake (`WorkerTransport.take_theta`, as the worker loop calls it) on a
    session of its own, recording every θ it hands out. With ``replay`` it is set up to follow
    replays as a worker is once it has the run's config: the noise table and the window."""

    def __init__(self, port: int, keys: Keys, replay: bool = False) -> None:
        self._cm = open_worker_transport(
            mode="client", connect=(f"tcp/127.0.0.1:{port}",), config_file=None, wait_s=60.0
        )
        self.transport = self._cm.__enter__()
        if replay:
            cfg = self.transport.fetch_config(keys, timeout=10.0)
            assert cfg is not None
            self.transport.set_replay_context(
                NoiseTable.shared(cfg.noise_seed, cfg.noise_size), cfg.max_staleness + 1
            )
        self.transport.attach(keys, "probe")
        self.seen: list[ThetaMessage] = []
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                msg = self.transport.take_theta()
                if msg is not None:
                    self.seen.append(msg)
                self._stop.wait(0.005)
        except BaseException as exc:  # surfaced by close()
            self.error = exc

    @property
    def current(self) -> ThetaMessage | None:
        return self.seen[-1] if self.seen else None

    def close(self) -> None:
        self._stop.set()
        self._thread.join(10)
        self._cm.__exit__(None, None, None)
        if self.error is not None:
            raise self.error


def final_theta(run_dir) -> tuple[int, bytes]:
    """(update, θ bytes) of the learner's final checkpoint: the θ it paired results with."""
    state = load_state(run_dir / "checkpoint.npz")
    return state.update, state.theta.tobytes()


def probe_ends_at(probe: Probe, update: int, theta: bytes, incarnation: int | None = None) -> bool:
    """Whether the probe's newest θ is that one, byte for byte (and of that incarnation)."""
    cur = probe.current
    return (
        cur is not None
        and cur.update == update
        and cur.theta.tobytes() == theta
        and (incarnation is None or cur.incarnation == incarnation)
    )
