"""Test hosts made of Linux network namespaces, for tests that need a network that can fail.

    with NetnsLab() as lab:
        learner, worker = lab.add_host("learner"), lab.add_host("worker")
        server = learner.popen([sys.executable, "-m", "dfd.learner", ...])
        with worker.link_down():
            ...                      # the worker's cable is pulled
        conn = worker.socket()       # an in-process socket that lives in the worker's namespace

Each lab is a star: a hub namespace holding a Linux bridge, and one namespace per host joined to
it by a veth pair (`eth0` inside the host, `p<i>` on the hub). Hosts get consecutive addresses in
a private /24 (10.77.0.0/24 by default) that exist only inside the lab's namespaces: no interface,
address or route is added to the namespace the tests run in, and the hosts have no default route,
so nothing sent inside a lab can leave it.

`cut()` sets the host's hub port down, like unplugging its cable at the switch: the host keeps its
address and open sockets, and packets are lost until `restore()`. `shape()` makes the host's link
thin (a rate limit and a delay, with tc), `link_bytes()` reads its interface counters, and
`own_shm()` wraps a command so that it runs with a /dev/shm of its own: namespaces share the
machine's /dev/shm, through which Zenoh's shared-memory transport carries large payloads past the
veth, so a host that must behave like another machine for link measurements needs its own.

Needs root (CAP_NET_ADMIN, CAP_SYS_ADMIN) and iproute2; `netns_unavailable_reason()` says why a
lab cannot be built here. Cleanup is always done: processes started with `popen` are terminated,
then the namespaces are deleted, on `close()`, on leaving the `with` block and at interpreter exit.
Namespace names carry the creating process's id, so namespaces left by a killed run are removed
by the next run.
"""

from __future__ import annotations

import atexit
import ctypes
import ipaddress
import itertools
import json
import logging
import os
import re
import shutil
import signal
import socket
import subprocess
import threading
import weakref
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any

log = logging.getLogger(__name__)

DEFAULT_SUBNET = "10.77.0.0/24"
PREFIX = "dfdt"  # every namespace this module creates is named dfdt<pid>x<n>-...
_NAME_RE = re.compile(rf"^{PREFIX}(\d+)x\d+-")
_HOST_NAME_RE = re.compile(r"^[a-z][a-z0-9]{0,11}$")
_CLONE_NEWNET = 0x40000000
_counter = itertools.count()
_live_labs: weakref.WeakSet[NetnsLab] = weakref.WeakSet()


class NetnsError(RuntimeError):
    """A namespace, link or address could not be set up."""


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if check and proc.returncode != 0:
        raise NetnsError(f"ip {' '.join(args)}: {proc.stderr.strip() or proc.returncode}")
    return proc


def netns_unavailable_reason() -> str | None:
    """None if labs can be built here, else a sentence saying why not."""
    if not hasattr(os, "geteuid") or os.geteuid() != 0:
        return "network namespaces need root"
    if shutil.which("ip") is None:
        return "iproute2 ('ip') is not installed"
    probe = f"{PREFIX}{os.getpid()}x{next(_counter)}-probe"
    try:
        _ip("netns", "add", probe)
    except (NetnsError, OSError, subprocess.SubprocessError) as exc:
        return f"'ip netns add' failed: {exc}"
    try:
        _ip("-n", probe, "link", "add", "br0", "type", "bridge")
    except NetnsError as exc:
        return f"cannot create a bridge in a namespace: {exc}"
    finally:
        _ip("netns", "del", probe, check=False)
    return None


def tc_unavailable_reason(*kinds: str) -> str | None:
    """None if tc can attach each qdisc kind in `kinds` here (e.g. "tbf", "netem"), else why."""
    if shutil.which("tc") is None:
        return "tc (iproute2) is not installed"
    probe = f"{PREFIX}{os.getpid()}x{next(_counter)}-tcprobe"
    try:
        _ip("netns", "add", probe)
    except (NetnsError, OSError, subprocess.SubprocessError) as exc:
        return f"'ip netns add' failed: {exc}"
    try:
        _ip("-n", probe, "link", "add", "v0", "type", "veth", "peer", "name", "v1")
        for kind in kinds:
            # netem is probed as `shape()` uses it, below a tbf
            _tc(probe, "qdisc", "del", "dev", "v0", "root", check=False)
            steps = [["root", "handle", "1:", *TBF_PROBE]]
            if kind == "netem":
                steps.append(["parent", "1:1", "handle", "10:", "netem", "delay", "1ms"])
            elif kind != "tbf":
                steps = [["root", kind]]
            for step in steps:
                proc = _tc(probe, "qdisc", "add", "dev", "v0", *step, check=False)
                if proc.returncode != 0:
                    return f"tc qdisc {kind} is not available here: {proc.stderr.strip()}"
    except NetnsError as exc:
        return f"cannot create a veth pair in a namespace: {exc}"
    finally:
        _ip("netns", "del", probe, check=False)
    return None


TBF_PROBE = ["tbf", "rate", "1mbit", "burst", "32kbit", "latency", "400ms"]


def _tc(netns: str, *args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(
        ["ip", "netns", "exec", netns, "tc", *args], capture_output=True, text=True, timeout=30
    )
    if check and proc.returncode != 0:
        raise NetnsError(f"tc {' '.join(args)}: {proc.stderr.strip() or proc.returncode}")
    return proc


def own_shm(argv: Sequence[str], *, hostname: str | None = None, size: str = "1g") -> list[str]:
    """`argv` run in a mount namespace of its own with an empty tmpfs on /dev/shm (and, if given,
    its own host name), as on a separate machine. Prefix it with `Host.command` or pass it to
    `Host.popen`: ``host.popen(own_shm([...], hostname="thin"))``. Its processes share that
    /dev/shm with each other and with nothing else."""
    script = f"mount -t tmpfs -o size={size} dfd-shm /dev/shm"
    if hostname is not None:
        if not _HOST_NAME_RE.match(hostname):
            raise ValueError(f"host name must match {_HOST_NAME_RE.pattern}, got {hostname!r}")
        script += f" && hostname {hostname}"
    uts = ["--uts"] if hostname is not None else []
    return ["unshare", "--mount", *uts, "sh", "-c", script + ' && exec "$@"', "sh", *argv]


DELAY_PROXY = r"""
import collections, socket, sys, threading, time

listen_port, host, port, delay = int(sys.argv[1]), sys.argv[2], int(sys.argv[3]), float(sys.argv[4])


def pump(src, dst):
    # every chunk read from src is written to dst `delay` seconds after it was read, in order
    queue, cv, done = collections.deque(), threading.Condition(), []

    def send():
        while True:
            with cv:
                while not queue and not done:
                    cv.wait()
                if not queue:
                    break
                due, data = queue.popleft()
            time.sleep(max(0.0, due - time.monotonic()))
            try:
                dst.sendall(data)
            except OSError:
                break
        try:
            dst.shutdown(socket.SHUT_WR)
        except OSError:
            pass

    sender = threading.Thread(target=send, daemon=True)
    sender.start()
    while True:
        try:
            data = src.recv(65536)
        except OSError:
            data = b""
        with cv:
            if data:
                queue.append((time.monotonic() + delay, data))
            else:
                done.append(True)
            cv.notify()
        if not data:
            break
    sender.join()


srv = socket.create_server(("127.0.0.1", listen_port))
print("ready", flush=True)
while True:
    conn, _ = srv.accept()
    try:
        up = socket.create_connection((host, port), timeout=5)
    except OSError:
        conn.close()
        continue
    up.settimeout(None)
    for s in (conn, up):
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    for a, b in ((conn, up), (up, conn)):
        threading.Thread(target=pump, args=(a, b), daemon=True).start()
"""
"""A TCP relay that delays each direction by a fixed time: `python -c DELAY_PROXY LISTEN_PORT
HOST PORT DELAY_S` listens on 127.0.0.1:LISTEN_PORT and relays every connection to HOST:PORT,
printing "ready" once it listens. It stands in for netem's delay where the kernel lacks sch_netem:
run it on a host whose link `shape()` limits, and the delay is added on the host, the rate on the
wire."""


def remove_stale_namespaces() -> list[str]:
    """Delete namespaces named by this module whose creating process no longer exists."""
    proc = _ip("netns", "list", check=False)
    removed = []
    for line in proc.stdout.splitlines():
        name = line.split()[0] if line.split() else ""
        m = _NAME_RE.match(name)
        if m is None:
            continue
        pid = int(m.group(1))
        if pid == os.getpid() or _pid_alive(pid):
            continue
        _kill_namespace_processes(name)
        if _ip("netns", "del", name, check=False).returncode == 0:
            removed.append(name)
    return removed


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _kill_namespace_processes(netns: str) -> None:
    """SIGKILL whatever still runs inside one of this module's namespaces."""
    proc = _ip("netns", "pids", netns, check=False)
    for pid_s in proc.stdout.split():
        try:
            os.kill(int(pid_s), signal.SIGKILL)
        except (ProcessLookupError, ValueError):
            pass


def _setns(fd: int) -> None:
    setns = getattr(os, "setns", None)
    if setns is not None:
        setns(fd, _CLONE_NEWNET)
        return
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.setns(fd, _CLONE_NEWNET) != 0:
        err = ctypes.get_errno()
        raise OSError(err, os.strerror(err))


class Host:
    """One test host: a network namespace with `eth0` on the lab's bridge."""

    def __init__(self, lab: NetnsLab, name: str, netns: str, ip: str, port: str) -> None:
        self.lab = lab
        self.name = name
        """The short name given to `add_host`."""
        self.netns = netns
        """The namespace's name (for `ip netns exec`)."""
        self.ip = ip
        """The host's address on the lab subnet."""
        self.hub_port = port
        """Its veth end on the hub's bridge."""

    def __repr__(self) -> str:
        return f"Host({self.name!r}, ip={self.ip!r}, netns={self.netns!r})"

    def command(self, argv: Sequence[str]) -> list[str]:
        """`argv` prefixed so that it runs inside this host."""
        return ["ip", "netns", "exec", self.netns, *argv]

    def popen(self, argv: Sequence[str], **kwargs: Any) -> subprocess.Popen:
        """Start `argv` inside this host; it is terminated when the lab closes.

        It runs in its own session (process group), so the lab can stop its children too.
        """
        kwargs.setdefault("start_new_session", True)
        proc = subprocess.Popen(self.command(argv), **kwargs)
        self.lab._procs.append((proc, bool(kwargs["start_new_session"])))
        return proc

    def run(
        self, argv: Sequence[str], *, timeout: float = 30.0, check: bool = True, **kwargs: Any
    ) -> subprocess.CompletedProcess:
        """Run `argv` inside this host to completion (bounded by `timeout`)."""
        kwargs.setdefault("capture_output", True)
        kwargs.setdefault("text", True)
        return subprocess.run(self.command(argv), timeout=timeout, check=check, **kwargs)

    def socket(self, family: int = socket.AF_INET, type: int = socket.SOCK_STREAM) -> socket.socket:
        """A socket of the calling process that lives in this host's network namespace.

        It is created on a short-lived thread that joins the namespace (a thread's network
        namespace is its own), so the calling thread never leaves the namespace it is in.
        """
        made: list[socket.socket] = []
        errors: list[BaseException] = []

        def make() -> None:
            try:
                fd = os.open(f"/run/netns/{self.netns}", os.O_RDONLY)
                try:
                    _setns(fd)
                finally:
                    os.close(fd)
                made.append(socket.socket(family, type))
            except BaseException as exc:  # re-raised on the caller's thread
                errors.append(exc)

        thread = threading.Thread(target=make, name=f"setns-{self.name}")
        thread.start()
        thread.join()
        if errors:
            raise NetnsError(f"cannot open a socket in {self.netns}: {errors[0]}") from errors[0]
        return made[0]

    def link_bytes(self) -> tuple[int, int]:
        """(received, sent) bytes on the host's `eth0` so far, from its interface counters."""
        out = _ip("-n", self.netns, "-j", "-s", "link", "show", "eth0").stdout
        stats = json.loads(out)[0]["stats64"]
        return int(stats["rx"]["bytes"]), int(stats["tx"]["bytes"])

    def tcp_bytes(self, peer_port: int) -> tuple[int, int, int]:
        """(payload bytes received, segments in, data segments in), summed over this host's
        established TCP connections to `peer_port`, from the kernel's socket counters (`ss -ti`):
        what the peers sent, without TCP/IP headers and bare ACKs. A connection closed meanwhile
        takes its counts with it."""
        out = self.run(["ss", "-tinH", "state", "established", f"( dport = :{peer_port} )"]).stdout
        total = [0, 0, 0]
        for i, key in enumerate(("bytes_received", "segs_in", "data_segs_in")):
            for m in re.finditer(rf"\b{key}:(\d+)", out):
                total[i] += int(m.group(1))
        return total[0], total[1], total[2]

    def shape(self, rate: str = "1mbit", delay_ms: float = 0.0) -> None:
        """A thin link both ways: tbf at `rate` (burst 32 kbit, queue up to 400 ms) on the host's
        `eth0` and on its hub port, each with a netem `delay_ms` (one way) below it if non-zero.
        Check `tc_unavailable_reason("tbf", "netem")` first."""
        for netns, dev in ((self.netns, "eth0"), (self.lab.hub, self.hub_port)):
            tbf = ["tbf", "rate", rate, "burst", "32kbit", "latency", "400ms"]
            _tc(netns, "qdisc", "replace", "dev", dev, "root", "handle", "1:", *tbf)
            if delay_ms:
                netem = ["netem", "delay", f"{delay_ms:g}ms", "limit", "10000"]
                _tc(netns, "qdisc", "replace", "dev", dev, "parent", "1:1", "handle", "10:", *netem)

    @property
    def link_up(self) -> bool:
        """Whether the host's hub port is up."""
        out = _ip("-n", self.lab.hub, "-o", "link", "show", self.hub_port).stdout
        flags = out.partition("<")[2].partition(">")[0].split(",")
        return "UP" in flags

    def cut(self) -> None:
        """Unplug the host: its hub port goes down; sockets and addresses stay as they are."""
        _ip("-n", self.lab.hub, "link", "set", self.hub_port, "down")

    def restore(self) -> None:
        """Plug the host back in."""
        _ip("-n", self.lab.hub, "link", "set", self.hub_port, "up")

    @contextmanager
    def link_down(self) -> Iterator[Host]:
        """The host is cut inside the block and restored on leaving it, whatever happens."""
        self.cut()
        try:
            yield self
        finally:
            self.restore()


class NetnsLab:
    """A set of test hosts on one private bridge. Use as a context manager."""

    def __init__(self, subnet: str = DEFAULT_SUBNET) -> None:
        net = ipaddress.ip_network(subnet)
        if not isinstance(net, ipaddress.IPv4Network) or net.prefixlen < 16 or not net.is_private:
            raise ValueError(f"lab subnet must be a private IPv4 /16../30 network, got {subnet!r}")
        self.subnet = net
        self.id = f"{PREFIX}{os.getpid()}x{next(_counter)}"
        self.hub = f"{self.id}-hub"
        self.hosts: dict[str, Host] = {}
        self._addresses = net.hosts()
        self._procs: list[tuple[subprocess.Popen, bool]] = []
        self._namespaces: list[str] = []
        self._closed = False
        remove_stale_namespaces()
        _live_labs.add(self)
        try:
            self._add_namespace(self.hub)
            _ip("-n", self.hub, "link", "add", "br0", "type", "bridge")
            _ip("-n", self.hub, "link", "set", "br0", "up")
        except BaseException:
            self.close()
            raise

    def __enter__(self) -> NetnsLab:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _add_namespace(self, name: str) -> None:
        _ip("netns", "add", name)
        self._namespaces.append(name)
        _ip("-n", name, "link", "set", "lo", "up")

    def add_host(self, name: str) -> Host:
        """A new host with the next free address on the subnet."""
        if self._closed:
            raise NetnsError("the lab is closed")
        if not _HOST_NAME_RE.match(name):
            raise ValueError(f"host name must match {_HOST_NAME_RE.pattern}, got {name!r}")
        if name in self.hosts:
            raise ValueError(f"host {name!r} already exists")
        try:
            ip = str(next(self._addresses))
        except StopIteration:
            raise NetnsError(f"no free address left in {self.subnet}") from None
        netns = f"{self.id}-{name}"
        port = f"p{len(self.hosts)}"
        self._add_namespace(netns)
        _ip(
            "-n",
            self.hub,
            "link",
            "add",
            port,
            "type",
            "veth",
            "peer",
            "name",
            "eth0",
            "netns",
            netns,
        )
        _ip("-n", self.hub, "link", "set", port, "master", "br0")
        _ip("-n", self.hub, "link", "set", port, "up")
        _ip("-n", netns, "addr", "add", f"{ip}/{self.subnet.prefixlen}", "dev", "eth0")
        _ip("-n", netns, "link", "set", "eth0", "up")
        host = Host(self, name, netns, ip, port)
        self.hosts[name] = host
        return host

    def close(self) -> None:
        """Stop every process started in the lab, then delete its namespaces. Idempotent."""
        if self._closed:
            return
        self._closed = True
        for proc, own_group in self._procs:
            _stop(proc, own_group)
        for netns in reversed(self._namespaces):
            _kill_namespace_processes(netns)
            res = _ip("netns", "del", netns, check=False)
            if res.returncode != 0:
                log.warning("could not delete namespace %s: %s", netns, res.stderr.strip())
        self._namespaces.clear()
        _live_labs.discard(self)


def _stop(proc: subprocess.Popen, own_group: bool, grace: float = 3.0) -> None:
    """SIGTERM, then SIGKILL after `grace` s: the process's own group if it has one."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        if proc.poll() is not None:
            break
        try:
            if own_group:
                os.killpg(proc.pid, sig)
            else:
                proc.send_signal(sig)
        except ProcessLookupError:
            pass
        try:
            proc.wait(grace)
        except subprocess.TimeoutExpired:
            continue


@atexit.register
def _close_all_labs() -> None:
    for lab in list(_live_labs):
        lab.close()
