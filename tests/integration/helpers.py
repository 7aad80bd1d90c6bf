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

from dfd.learner.options import LearnerOptions
from dfd.learner.service import serve
from dfd.worker.options import WorkerOptions
from dfd.worker.service import run_worker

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
        "dfd-worker", "--connect", connect, "--run-id", run_id, "--procs", "1",
        "--envs-per-proc", str(envs), *seed_args, "--wait-s", "60",
    )  # fmt: skip


def spawn(cmd: list[str], log: Path) -> subprocess.Popen:
    """Start a process whose output goes to `log` (never an unread pipe)."""
    with log.open("a") as out:
        return subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
