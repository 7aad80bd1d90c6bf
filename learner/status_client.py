"""`dfd-learner status`: a read-only Zenoh session that shows the runs it can reach.

It asks the learners' ``config`` and ``learner_status`` queryables (answered at once, whenever
it joins) and subscribes to the workers' status reports for a window. It declares no publisher,
no queryable and no liveliness token, and puts nothing: θ, results and the learner's inbox are
untouched, and the learner counts no extra worker.

Exit codes: 0 when at least one run was shown (and on Ctrl-C with --watch); 1 when no run was
found or no Zenoh node could be reached; 2 for invalid options.
"""

from __future__ import annotations

import logging
import signal
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import zenoh

from dfd.learner.options import StatusOptions
from dfd.learner.status_view import (
    FleetWindow,
    RunView,
    build_views,
    complete,
    render_plain,
    render_rich,
)
from dfd.protocol.errors import ProtocolError
from dfd.protocol.keys import (
    DISCOVER_CONFIG,
    DISCOVER_LEARNER_STATUS,
    DISCOVER_WORKER_STATUS,
    Keys,
    run_id_of_key,
)
from dfd.protocol.runconfig import RunConfig, decode_run_config
from dfd.protocol.status import LearnerStatus, decode_learner_status
from dfd.protocol.zenoh_config import build_config

log = logging.getLogger(__name__)

POLL_S = 0.1


class StatusClient:
    """The status view's session: a subscription to workers' reports, and the learners' answers.

    Use `open_status_client`, which always closes the session."""

    def __init__(self, session: zenoh.Session, opts: StatusOptions) -> None:
        self.session = session
        self.opts = opts
        self.fleet = FleetWindow(opts.window_s)
        self.bad_answers = 0
        self._lock = threading.Lock()
        keys = Keys(opts.run) if opts.run else None
        self._config_key = keys.config if keys else DISCOVER_CONFIG
        self._status_key = keys.learner_status if keys else DISCOVER_LEARNER_STATUS
        self._sub = session.declare_subscriber(
            keys.status_all if keys else DISCOVER_WORKER_STATUS, self._on_report
        )

    def _on_report(self, sample: zenoh.Sample) -> None:
        payload, key = sample.payload.to_bytes(), str(sample.key_expr)
        with self._lock:
            self.fleet.observe(key, payload, time.monotonic())

    def _ask(self, key: str, decode):
        out = {}
        for reply in self.session.get(key, timeout=self.opts.timeout_s):
            if reply.ok is None:
                continue
            try:
                run_id = run_id_of_key(reply.ok.key_expr)
                value = decode(reply.ok.payload.to_bytes())
            except ProtocolError as exc:
                self.bad_answers += 1
                log.debug("ignored an answer on %s: %s", reply.ok.key_expr, exc)
                continue
            if getattr(value, "run_id", run_id) == run_id:
                out[run_id] = value
            else:
                self.bad_answers += 1
        return out

    def ask_learners(self) -> tuple[dict[str, RunConfig], dict[str, LearnerStatus]]:
        """The run configs and learner statuses of every learner that answers now."""
        return self._ask(self._config_key, decode_run_config), self._ask(
            self._status_key, decode_learner_status
        )

    def views(self, configs, learners) -> list[RunView]:
        with self._lock:
            now = time.monotonic()
            if self.opts.watch:
                self.fleet.forget(now)
            return build_views(configs, learners, self.fleet, now, self.opts.run)

    def complete(self, views: list[RunView]) -> bool:
        with self._lock:
            return bool(views) and complete(views, self.fleet)

    @property
    def ignored(self) -> tuple[int, int]:
        with self._lock:
            return self.fleet.malformed + self.bad_answers, self.fleet.dropped

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:  # already gone with the session
            log.debug("undeclare failed", exc_info=True)


@contextmanager
def open_status_client(opts: StatusOptions) -> Iterator[StatusClient]:
    config = build_config(
        mode=opts.mode,
        connect=opts.connect,
        config_file=opts.zenoh_config,
        connect_timeout_s=opts.timeout_s,
    )
    session = zenoh.open(config)
    client = None
    try:
        client = StatusClient(session, opts)
        yield client
    finally:
        if client is not None:
            client.close()
        session.close()


def _raise_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt  # SIGTERM ends a --watch like Ctrl-C


def _stop_on_signals(stop: threading.Event) -> dict:
    """SIGINT and SIGTERM set `stop` instead of raising where the main thread happens to be: a
    KeyboardInterrupt between a lock's acquire and its `with` block would leave the lock held,
    the subscriber's callback waiting on it, and the session's close waiting on the callback."""
    old = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        old[sig] = signal.signal(sig, lambda s, f: stop.set())
    return old


def run_status(*, opts: StatusOptions) -> int:
    """Show the runs reachable at `opts.connect`; returns the exit code."""
    from rich.console import Console

    console = Console()
    where = ",".join(opts.connect)
    old: dict = {}
    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        if opts.watch:
            old = _stop_on_signals(stop)
        else:
            old = {signal.SIGTERM: signal.signal(signal.SIGTERM, _raise_interrupt)}
    try:
        with open_status_client(opts) as client:
            if opts.watch:
                _watch(client, console, stop)
                return 0
            views = _once(client)
            if not views:
                what = f"run {opts.run!r}" if opts.run else "run"
                print(
                    f"dfd-learner: no {what} found via {where} (no learner answered within "
                    f"{opts.timeout_s:g} s and no worker reported within {opts.window_s:g} s)",
                    file=sys.stderr,
                )
                return 1
            _show(console, views, client)
            return 0
    except KeyboardInterrupt:
        return 0
    except zenoh.ZError as exc:
        reason = str(exc).split(" at /", 1)[0]  # without the Rust source location
        print(
            f"dfd-learner: cannot reach {where} within {opts.timeout_s:g} s: {reason}",
            file=sys.stderr,
        )
        return 1
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def _once(client: StatusClient) -> list[RunView]:
    """Listen for the window (less once every worker a learner counts reported twice), then
    ask the learners again so that their figures are the latest."""
    started = time.monotonic()
    configs, learners = client.ask_learners()
    while time.monotonic() - started < client.opts.window_s:
        if client.complete(client.views(configs, learners)):
            break
        time.sleep(POLL_S)
    configs2, learners2 = client.ask_learners()
    return client.views({**configs, **configs2}, {**learners, **learners2})


def _show(console, views: list[RunView], client: StatusClient) -> None:
    malformed, dropped = client.ignored
    if console.is_terminal:
        console.print(render_rich(views, malformed, dropped))
    else:
        print(render_plain(views, malformed, dropped), flush=True)


def _watch(client: StatusClient, console, stop: threading.Event) -> None:
    """Refresh every --every-s until `stop` (Ctrl-C, SIGTERM) is set."""
    every = client.opts.every_s
    if console.is_terminal:
        from rich.live import Live
        from rich.text import Text

        with Live(console=console, auto_refresh=False) as live:
            while not stop.is_set():
                views = client.views(*client.ask_learners())
                malformed, dropped = client.ignored
                body = render_rich(views, malformed, dropped) if views else Text("no run found")
                live.update(body, refresh=True)
                stop.wait(every)
        return
    while not stop.is_set():
        views = client.views(*client.ask_learners())
        malformed, dropped = client.ignored
        stamp = time.strftime("%H:%M:%S")
        body = render_plain(views, malformed, dropped) if views else "no run found"
        print(f"--- {stamp}\n{body}", flush=True)
        stop.wait(every)
