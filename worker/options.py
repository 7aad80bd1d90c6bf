"""Every option of `dfd-worker`, in one frozen dataclass (field docstrings are the --help text)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


class WorkerOptionError(ValueError):
    """An option value a user must fix; the message names the option."""


@dataclass(frozen=True)
class WorkerOptions:
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    """Zenoh endpoint(s) of the learner or of a router, comma separated (e.g. tcp/HOST:7447)."""
    run_id: str = ""
    """Run to work for; default: the one run that answers at --connect."""
    workers: int = 0
    """Worker processes to run on this host, each busy on one CPU; they share one noise table (0:
    one per CPU this program may use: its CPU affinity, capped by a cgroup CPU quota)."""
    envs_per_worker: int = 0
    """Envs each worker process steps in lockstep with one batched forward pass (0: the default, 4,
    or 32 for envs whose episodes always run to the time limit, such as HalfCheetah-v5)."""
    mode: str = "client"
    """Zenoh session mode of a process that connects on its own (--workers 1, --host-link direct):
    client (of the learner or a router) or peer; the host router is always a router."""
    zenoh_config: Path | None = None
    """Zenoh JSON5 config file (TLS, auth, ...); the flags above override it."""
    host_link: str = "router"
    """How --workers N > 1 reach --connect: router (this process runs a Zenoh router, the host's one
    link upstream, and the rollout processes are its clients over a unix socket, so each θ crosses
    the host's link once) or direct (every process opens its own link: N copies of each θ)."""
    relay_ms: float = 1.0
    """With --host-link router, the host router also relays the rollout processes' results: what
    they sent within this many ms goes to the learner as one message, each process's share named
    (a learner pays per message). 0: each process sends its own messages."""
    seed: int | None = None
    """Seed of the worker's random state (default: fresh entropy); process i uses seed + i."""
    wait_s: float = 0.0
    """Give up if no learner answers within this many seconds (0: keep waiting)."""
    pause_after_s: float = 15.0
    """Stop stepping after this many seconds without θ from the learner (it repeats θ every 2 s)."""
    log_level: str = "info"
    """Log level: debug, info, warning or error."""

    def validate(self) -> WorkerOptions:
        if not self.connect:
            raise WorkerOptionError("--connect needs at least one endpoint, e.g. tcp/HOST:7447")
        if self.workers < 0:
            raise WorkerOptionError(f"--workers must be >= 0, got {self.workers}")
        if self.envs_per_worker < 0:
            raise WorkerOptionError(f"--envs-per-worker must be >= 0, got {self.envs_per_worker}")
        if self.mode not in ("client", "peer"):
            raise WorkerOptionError(f"--mode must be client or peer, not {self.mode!r}")
        if self.host_link not in ("router", "direct"):
            raise WorkerOptionError(f"--host-link must be router or direct, not {self.host_link!r}")
        if not (self.relay_ms >= 0 and self.relay_ms <= 1000):
            raise WorkerOptionError(f"--relay-ms must be in [0, 1000], got {self.relay_ms}")
        if self.wait_s < 0:
            raise WorkerOptionError(f"--wait-s must be >= 0, got {self.wait_s}")
        if not self.pause_after_s > 2.0:
            raise WorkerOptionError(
                f"--pause-after-s must be > 2 (the learner repeats θ every 2 s), "
                f"got {self.pause_after_s}"
            )
        if self.log_level.lower() not in ("debug", "info", "warning", "error"):
            raise WorkerOptionError("--log-level must be debug, info, warning or error")
        if self.zenoh_config is not None and not Path(self.zenoh_config).is_file():
            raise WorkerOptionError(f"--zenoh-config: no such file {self.zenoh_config}")
        for ep in self.connect:
            proto, sep, addr = ep.partition("/")
            if (
                not sep
                or not addr
                or proto not in ("tcp", "tls", "udp", "quic", "ws", "unixsock-stream")
            ):
                raise WorkerOptionError(
                    f"--connect {ep!r} is not a Zenoh endpoint; write it as tcp/HOST:PORT"
                )
        return self
