"""The worker service: run episodes forever on the newest θ and send one record per episode.

Paper, Algorithm 2 (DFD Worker), without the wait: the moment an episode ends the engine starts the
next one on the newest θ the process holds. Results finished together go out as one message on
`dfd/<run>/results/<incarnation>`, the incarnation of the learner whose θ they were evaluated on.
When a new learner incarnation appears (a restart or a new run under the same id), episodes still
running on the old θ are abandoned — no learner could use them — and the config is fetched again.
"""

from __future__ import annotations

import logging
import math
import multiprocessing as mp
import os
import resource
import signal
import socket
import threading
import time
from dataclasses import dataclass

import numpy as np

from dfd.protocol.codec import ThetaMessage
from dfd.protocol.keys import Keys
from dfd.protocol.noise import NoiseTable
from dfd.protocol.normalizer import encode_obs_delta
from dfd.protocol.policy import PolicySpec
from dfd.protocol.records import MAX_BATCH_RECORDS, Result, encode_results
from dfd.protocol.relay import relay_worker_id
from dfd.protocol.runconfig import RunConfig
from dfd.protocol.status import WorkerStatus, encode_status
from dfd.worker.engine import Engine, default_envs_per_proc
from dfd.worker.options import WorkerOptions
from dfd.worker.transport import (
    LocalLink,
    TransportStopError,
    WorkerTransport,
    open_host_router,
    open_worker_transport,
)

log = logging.getLogger(__name__)

STATUS_EVERY_S = 2.0
STEPS_PER_CALL = 200
RESULTS_EVERY_S = 0.025
"""Results are sent at most this often, the episodes that ended meanwhile in one message (up to
MAX_BATCH_RECORDS). Measured with py-spy on a Hopper-v5 worker beside its learner on 2 cores: at
one put per 10 ms the puts took 0.9 % of the worker's time (~90 µs each), and one per episode
costs more still. The engine comes back as soon as a θ arrives, so new episodes always start on
the newest θ received; only the sending waits, at most 25 ms, and never more than a tenth of the
time between the learner's updates (RESULTS_PER_UPDATE): a learner that updates every few ms (a
cheap env, FD's synchronous baseline) would otherwise see every result late by an update."""
RESULTS_PER_UPDATE = 10


class WorkerStopError(Exception):
    """The worker was told to stop before it could start working."""


@dataclass
class WorkerCounters:
    episodes: int = 0
    results_sent: int = 0
    messages_sent: int = 0
    abandoned_incarnations: int = 0


def _peak_rss_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def _wait_for_run(t: WorkerTransport, opts: WorkerOptions, stop: threading.Event) -> Keys:
    """Find the run id (given or discovered) and wait until its learner answers."""
    t0 = time.monotonic()
    last_msg = -1e9
    while not stop.is_set():
        if opts.run_id:
            keys = Keys(opts.run_id)
            if t.fetch_config(keys, timeout=1.0) is not None:
                return keys
        else:
            ids = t.discover_run_ids(timeout=1.0)
            if len(ids) == 1:
                return Keys(ids[0])
            if len(ids) > 1:
                raise WorkerStopError(
                    f"several runs answer at {','.join(opts.connect)}: {', '.join(ids)}; "
                    "choose one with --run-id"
                )
        waited = time.monotonic() - t0
        if opts.wait_s and waited > opts.wait_s:
            raise WorkerStopError(
                f"no learner answered at {','.join(opts.connect)} in {opts.wait_s:g} s"
            )
        if waited - last_msg >= 10.0:
            last_msg = waited
            what = f"run {opts.run_id!r}" if opts.run_id else "a run"
            log.warning("waiting for the learner of %s at %s ...", what, ",".join(opts.connect))
        stop.wait(0.5)
    raise WorkerStopError("stopped while waiting for the learner")


def _build_engine(cfg: RunConfig, noise: NoiseTable, opts: WorkerOptions, seed: int) -> Engine:
    import gymnasium as gym

    env = gym.make(cfg.env_id, **cfg.env_kwargs)
    try:
        spec = PolicySpec.from_spaces(
            cfg.policy_kind, env.observation_space, env.action_space, tuple(cfg.hidden)
        )
    finally:
        env.close()
    return Engine(
        env_id=cfg.env_id,
        env_kwargs=dict(cfg.env_kwargs),
        spec=spec,
        noise=noise,
        sigma=cfg.sigma,
        num_envs=opts.envs_per_worker or default_envs_per_proc(cfg.env_id, cfg.env_kwargs),
        seed=seed,
        antithetic=cfg.antithetic,
    )


def run_worker(
    opts: WorkerOptions, stop: threading.Event, index: int = 0, via: LocalLink | None = None
) -> int:
    """One worker process's life: connect, fetch, run episodes until the run ends or `stop`.

    `via` is the way to the host router (`open_host_router`): the process is its client,
    and --connect, --mode and --zenoh-config are the router's business; None: connect directly.
    """
    if via is not None and via.relay is not None:
        worker_id = relay_worker_id(via.relay, index)  # the id the relay's messages name
    else:
        worker_id = f"{socket.gethostname()}-{os.getpid()}-{index}"
    seed = opts.seed + index if opts.seed is not None else int.from_bytes(os.urandom(8), "little")
    counters = WorkerCounters()
    if via is None:
        link = {"mode": opts.mode, "connect": opts.connect, "config_file": opts.zenoh_config}
    else:
        link = {
            "mode": "client",
            "connect": (via.endpoint,),
            "config_file": None,
            "overrides": via.overrides,
        }
    try:
        with open_worker_transport(**link, stop=stop, wait_s=opts.wait_s) as t:
            if via is not None and via.relay is not None:
                t.relay_slot = index
            keys = _wait_for_run(t, opts, stop)
            try:
                _work(t, keys, opts, stop, worker_id, seed, counters)
            finally:
                theta = ", ".join(f"{n} {k}" for k, n in t.theta_counts().items())
                log.info("worker %s followed θ: %s", worker_id, theta)
    except (TransportStopError, WorkerStopError) as exc:
        if stop.is_set():
            return 0
        log.error("%s", exc)
        return 1
    log.info(
        "worker %s exits: %d episodes, %d results sent in %d messages",
        worker_id,
        counters.episodes,
        counters.results_sent,
        counters.messages_sent,
    )
    return 0


def _work(
    t: WorkerTransport,
    keys: Keys,
    opts: WorkerOptions,
    stop: threading.Event,
    worker_id: str,
    seed: int,
    counters: WorkerCounters,
) -> None:
    t.attach(keys, worker_id)
    cfg: RunConfig | None = None
    engine: Engine | None = None
    noise: NoiseTable | None = None
    noise_digest = ""
    theta_inc: int | None = None
    theta_update = -1
    last_obs = last_send = last_update_t = time.monotonic()
    # the first status goes out with the first results: a learner sizing N by the envs in flight
    # (--batch-size auto) must not run a large cluster's first seconds at the smallest N
    last_status = -math.inf
    update_s = RESULTS_EVERY_S * RESULTS_PER_UPDATE  # until the learner's pace is known
    busy_mark = (0.0, time.monotonic())
    pending: list[Result] = []  # results not sent yet: at most RESULTS_EVERY_S old

    def send_pending() -> None:
        if pending and theta_inc is not None:
            t.put_results(theta_inc, encode_results(pending))
            counters.results_sent += len(pending)
            counters.messages_sent += 1
        pending.clear()

    try:
        last_theta_t = time.monotonic()
        paused = False
        while not stop.is_set():
            msg: ThetaMessage | None = t.take_theta()
            if msg is not None:
                last_theta_t = time.monotonic()
            elif (
                engine is not None
                and time.monotonic() - max(last_theta_t, t.last_heard) > opts.pause_after_s
            ):
                # The learner repeats θ every few seconds even without updates (a slow learner
                # takes longer than this an update: its repeats count): this long a silence
                # means it is gone or unreachable, and episodes now would reach no one.
                if not paused:
                    paused = True
                    send_pending()
                    log.warning(
                        "no θ from the learner for %.0f s: pausing until it is back",
                        opts.pause_after_s,
                    )
                msg = t.fetch_theta(keys, timeout=1.0)
                if msg is None:
                    stop.wait(0.5)
                    continue
                last_theta_t = time.monotonic()
            if paused and msg is not None:
                paused = False
                log.info("the learner is back (update %d): resuming", msg.update)
            if msg is None and engine is None:
                msg = t.fetch_theta(keys, timeout=1.0)
                if msg is None:
                    stop.wait(0.2)
                    continue
            if msg is not None and msg.incarnation != theta_inc:
                # a new learner (first θ, a restart, or a new run under this id)
                new_cfg = t.fetch_config(keys, timeout=2.0)
                if new_cfg is None or new_cfg.incarnation != msg.incarnation:
                    stop.wait(0.2)
                    continue
                if engine is not None:
                    send_pending()  # to the learner they were made for
                    counters.abandoned_incarnations += 1
                    engine.close()
                    log.info(
                        "learner restarted (incarnation %d): abandoning episodes in flight",
                        msg.incarnation,
                    )
                cfg = new_cfg
                if noise is None or (noise.seed, noise.size) != (
                    cfg.noise_seed,
                    cfg.noise_size,
                ):
                    noise = NoiseTable.shared(cfg.noise_seed, cfg.noise_size)
                    noise_digest = noise.digest()  # ~0.3 s for 2**26 entries, once per table
                if noise_digest != cfg.noise_digest:
                    raise WorkerStopError(
                        f"this host's noise table {noise.path} is not the learner's (digest "
                        f"{noise_digest} here, {cfg.noise_digest} there), so seeds would name "
                        f"other ε: delete the file to have it rebuilt; if they still differ, "
                        f"this host's numpy ({np.__version__}) draws other random streams than "
                        f"the learner's"
                    )
                engine = _build_engine(cfg, noise, opts, seed)
                t.set_replay_context(noise, cfg.max_staleness + 1)
                theta_inc, theta_update = msg.incarnation, -1
                busy_mark = (engine.busy_s, time.monotonic())
                log.info(
                    "worker %s on run %s: %s, %s, %d envs",
                    worker_id,
                    keys.run_id,
                    cfg.env_id,
                    cfg.method,
                    engine.num_envs,
                )
            if msg is not None and msg.update > theta_update:
                engine.set_theta(msg)
                if theta_update >= 0:  # the learner's pace: seconds per update, smoothed
                    per_update = (time.monotonic() - last_update_t) / (msg.update - theta_update)
                    update_s = 0.8 * update_s + 0.2 * per_update
                theta_update, last_update_t = msg.update, time.monotonic()
            assert engine is not None and cfg is not None and theta_inc is not None
            if t.ended(theta_inc):
                log.info("the learner ended run %s", keys.run_id)
                break
            # back when a θ arrives (the next episodes start on it) or results are due
            send_every = min(RESULTS_EVERY_S, update_s / RESULTS_PER_UPDATE)
            send_at = last_send + send_every
            results = engine.step_many(
                STEPS_PER_CALL,
                lambda at=send_at: t.has_theta() or stop.is_set() or time.monotonic() >= at,
            )
            counters.episodes += len(results)
            pending += results
            now = time.monotonic()
            if pending and (now - last_send >= send_every or len(pending) >= MAX_BATCH_RECORDS):
                send_pending()
                last_send = now
            if engine.obs_stats_due(now - last_obs, cfg.obs_stat_every_s):
                t.put_obs(encode_obs_delta(engine.take_obs_delta()))
                last_obs = now
            if now - last_status >= STATUS_EVERY_S:
                busy0, t0 = busy_mark
                busy = (engine.busy_s - busy0) / max(1e-9, now - t0)
                t.put_status(
                    encode_status(
                        WorkerStatus(
                            busy=min(1.0, max(0.0, busy)),
                            env_steps=engine.env_steps,
                            rss=_peak_rss_bytes(),
                            envs=engine.num_envs,
                            episodes=counters.episodes,
                        )
                    )
                )
                busy_mark = (engine.busy_s, now)
                last_status = now
    finally:
        try:
            send_pending()  # the last few ms of results, on any way out
        except Exception as exc:  # the session may be gone: say what is lost
            log.warning("%d results could not be sent at exit: %s", len(pending), exc)
        if engine is not None:
            engine.close()


# ====================================================================== processes


PARENT_CHECK_S = 1.0


def _child_main(opts: WorkerOptions, index: int, via: LocalLink | None = None) -> None:
    _setup_logging(opts.log_level)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda s, f: stop.set())
    if via is not None:
        # The host router lives in the parent: a parent killed outright leaves this process
        # nothing to talk to, so it stops instead of waiting forever for a router gone for good.
        parent = os.getppid()

        def watch_parent() -> None:
            while not stop.wait(PARENT_CHECK_S):
                if os.getppid() != parent:
                    log.warning("the dfd-worker parent process is gone: stopping")
                    stop.set()

        threading.Thread(target=watch_parent, name="parent-watch", daemon=True).start()
    raise SystemExit(run_worker(opts, stop, index, via))


def _setup_logging(level: str) -> None:
    logging.basicConfig(
        level=getattr(logging, level.upper(), logging.INFO),
        format=f"%(asctime)s worker[{os.getpid()}] %(levelname)s %(message)s",
    )


def usable_cpus() -> int:
    """CPUs this process may run on: its affinity mask, capped by a cgroup CPU quota (a container's
    CPU limit: cgroup v2 ``cpu.max``, or v1 ``cpu.cfs_quota_us`` / ``cpu.cfs_period_us``)."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 1
    quota = _cgroup_cpu_quota()
    if quota is not None:
        n = min(n, max(1, math.ceil(quota)))
    return max(1, n)


def _cgroup_cpu_quota(root: str = "/sys/fs/cgroup") -> float | None:
    """The CPU quota of this process's cgroup in CPUs, None if there is none."""
    try:
        with open(os.path.join(root, "cpu.max")) as f:  # cgroup v2: "<quota> <period>"
            quota, period = f.read().split()[:2]
        return None if quota == "max" else int(quota) / int(period)
    except (OSError, ValueError):
        pass
    try:
        with open(os.path.join(root, "cpu", "cpu.cfs_quota_us")) as f:
            quota_us = int(f.read())
        with open(os.path.join(root, "cpu", "cpu.cfs_period_us")) as f:
            period_us = int(f.read())
        return None if quota_us <= 0 else quota_us / period_us
    except (OSError, ValueError):
        return None


def run(opts: WorkerOptions) -> int:
    """`dfd-worker`: one process, or `--workers N` spawned processes sharing one noise table.

    With N > 1 and --host-link router (the default), this process runs the host router, the
    host's one Zenoh link upstream, and the N processes are its clients; it closes the router
    once they have all exited. One process connects directly: it is the only link either way.
    """
    _setup_logging(opts.log_level)
    try:
        return _run(opts)
    finally:
        # Work is over. Python puts back the default handlers while it shuts down, when a
        # SIGINT or SIGTERM (from a supervisor told the run ended) would kill it with that
        # signal instead of the exit code: ignored from here, the code stands.
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)


def _run(opts: WorkerOptions) -> int:
    n_procs = opts.workers or usable_cpus()
    if n_procs <= 1:
        stop = threading.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda s, f: stop.set())
        return run_worker(opts, stop, 0)
    procs: list = []
    stopping = threading.Event()

    def forward(signum, frame) -> None:
        stopping.set()
        for p in procs:
            if p.pid is not None and p.exitcode is None:
                try:
                    os.kill(p.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, forward)
    if opts.host_link == "direct":
        return _run_procs(opts, n_procs, None, procs, stopping)
    with open_host_router(
        connect=opts.connect, config_file=opts.zenoh_config, relay_every_s=opts.relay_ms / 1000
    ) as via:
        return _run_procs(opts, n_procs, via, procs, stopping)


def _run_procs(
    opts: WorkerOptions,
    n_procs: int,
    via: LocalLink | None,
    procs: list,
    stopping: threading.Event,
) -> int:
    """Start the N rollout processes (their handles go into `procs`, which the signal handler
    reads) and wait for them all; a signal (`stopping`) gives each 10 s to exit, then kills it."""
    # spawn, not fork: a fork after a Zenoh session was opened hangs the child
    ctx = mp.get_context("spawn")
    for i in range(n_procs):
        if stopping.is_set():
            break
        p = ctx.Process(target=_child_main, args=(opts, i, via), daemon=False)
        p.start()
        procs.append(p)
    codes = []
    for p in procs:
        while p.exitcode is None:
            p.join(timeout=0.5)
            if stopping.is_set():
                p.join(timeout=10.0)
                if p.exitcode is None:
                    p.kill()
                    p.join()
        codes.append(p.exitcode)
    return 0 if all(c == 0 for c in codes) or stopping.is_set() else 1
