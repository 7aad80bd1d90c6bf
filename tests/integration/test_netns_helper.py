"""tests/netns.py: two namespaced hosts on the lab bridge reach each other over TCP, not while one
is cut, and again once it is restored; the lab leaves nothing behind."""

from __future__ import annotations

import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Iterator

import pytest

from tests.netns import (
    PREFIX,
    Host,
    NetnsError,
    NetnsLab,
    netns_unavailable_reason,
    remove_stale_namespaces,
)

pytestmark = pytest.mark.netns

PORT = 9000  # inside the lab's own namespaces, so it cannot clash with anything

ECHO_SERVER = """
import socket, sys, threading
def serve(conn):
    with conn:
        while data := conn.recv(65536):
            conn.sendall(data)
srv = socket.create_server((sys.argv[1], int(sys.argv[2])))
print("ready", flush=True)
while True:
    conn, _ = srv.accept()
    threading.Thread(target=serve, args=(conn,), daemon=True).start()
"""


@pytest.fixture(scope="module")
def netns_ok() -> None:
    reason = netns_unavailable_reason()
    if reason is not None:
        pytest.skip(f"cannot build network-namespace test hosts: {reason}")


@pytest.fixture
def lab(netns_ok: None) -> Iterator[NetnsLab]:
    with NetnsLab() as lab:
        yield lab


def wait_for_line(proc: subprocess.Popen, expected: str, timeout: float) -> None:
    line: list[str] = []
    reader = threading.Thread(target=lambda: line.append(proc.stdout.readline()), daemon=True)
    reader.start()
    reader.join(timeout)
    if not line or line[0].strip() != expected:
        raise AssertionError(f"expected {expected!r} from the server within {timeout} s: {line}")


def echo_once(lab_host: Host, ip: str, payload: bytes, timeout: float = 2.0) -> bytes:
    """Connect from `lab_host` to the echo server at `ip`, send `payload`, return the echo."""
    with lab_host.socket() as s:
        s.settimeout(timeout)
        s.connect((ip, PORT))
        s.sendall(payload)
        return s.recv(len(payload))


def echo_eventually(lab_host: Host, ip: str, payload: bytes, within: float) -> bytes:
    deadline = time.monotonic() + within
    while True:
        try:
            return echo_once(lab_host, ip, payload, timeout=1.0)
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


def start_echo_server(host: Host) -> subprocess.Popen:
    proc = host.popen(
        [sys.executable, "-c", ECHO_SERVER, host.ip, str(PORT)], stdout=subprocess.PIPE, text=True
    )
    wait_for_line(proc, "ready", 10.0)
    return proc


def test_tcp_echo_across_namespaces_cut_and_restore(lab: NetnsLab) -> None:
    a, b = lab.add_host("a"), lab.add_host("b")
    assert a.ip != b.ip and a.ip.startswith("10.77.0.") and b.ip.startswith("10.77.0.")
    start_echo_server(b)

    assert echo_eventually(a, b.ip, b"hello", within=5.0) == b"hello"

    # an established connection survives a cut: data sent during it arrives after restore
    held = a.socket()
    try:
        held.settimeout(2.0)
        held.connect((b.ip, PORT))
        held.sendall(b"before")
        assert held.recv(6) == b"before"

        with b.link_down():
            assert not b.link_up
            with pytest.raises(OSError):  # timeout or host unreachable
                echo_once(a, b.ip, b"during", timeout=1.5)
            held.sendall(b"held")
            held.settimeout(1.0)
            with pytest.raises(TimeoutError):
                held.recv(4)
        assert b.link_up

        assert echo_eventually(a, b.ip, b"again", within=10.0) == b"again"
        held.settimeout(10.0)
        assert held.recv(4) == b"held"
    finally:
        held.close()


def test_hosts_have_no_route_out(lab: NetnsLab) -> None:
    host = lab.add_host("solo")
    routes = host.run(["ip", "route", "show"]).stdout
    assert "default" not in routes
    assert f"{lab.subnet} dev eth0" in routes
    # and the lab added nothing to the namespace the tests run in
    outside = subprocess.run(["ip", "-o", "addr", "show"], capture_output=True, text=True).stdout
    assert host.ip not in outside


def test_close_stops_processes_and_deletes_namespaces(netns_ok: None) -> None:
    lab = NetnsLab()
    try:
        host = lab.add_host("h")
        proc = host.popen([sys.executable, "-c", "import time; time.sleep(600)"])
        names = [lab.hub, host.netns]
        listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
        assert all(n in listed for n in names)
    finally:
        lab.close()
    assert proc.poll() is not None
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert not any(n in listed for n in names)
    lab.close()  # idempotent
    with pytest.raises(NetnsError):
        lab.add_host("late")


def test_bad_arguments(netns_ok: None) -> None:
    with pytest.raises(ValueError, match="private"):
        NetnsLab("8.8.8.0/24")
    with NetnsLab("10.77.0.0/30") as lab:
        lab.add_host("one")
        lab.add_host("two")
        with pytest.raises(NetnsError, match="no free address"):
            lab.add_host("three")
        with pytest.raises(ValueError, match="already exists"):
            lab.add_host("one")
        with pytest.raises(ValueError, match="host name"):
            lab.add_host("Bad Name")


def test_namespaces_of_dead_runs_are_removed(netns_ok: None) -> None:
    gone = subprocess.Popen(["true"])
    gone.wait()  # its pid now names a run that no longer exists
    stale = f"{PREFIX}{gone.pid}x0-left"
    subprocess.run(["ip", "netns", "add", stale], check=True)
    try:
        assert stale in remove_stale_namespaces()
    finally:
        subprocess.run(["ip", "netns", "del", stale], capture_output=True)
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert stale not in listed


def test_own_shm_link_bytes_and_shape(lab: NetnsLab, tmp_path) -> None:
    """own_shm: a /dev/shm and host name of the command's own; link_bytes counts what crosses
    eth0; tcp_bytes the payload of a host's connections to a port; shape puts a tbf on both
    ends of the host's link."""
    import os

    from tests.netns import own_shm, tc_unavailable_reason

    if shutil.which("unshare") is None:
        pytest.skip("unshare (util-linux) is not installed")
    a, b = lab.add_host("a"), lab.add_host("b")
    marker = f"dfd-own-shm-{os.getpid()}"
    script = f"hostname; touch /dev/shm/{marker}; ls /dev/shm"
    out = a.run(own_shm(["sh", "-c", script], hostname="elsewhere")).stdout.split()
    assert out == ["elsewhere", marker]  # an empty tmpfs: only the file just made
    assert not os.path.exists(f"/dev/shm/{marker}")  # and not the machine's /dev/shm
    start_echo_server(b)
    rx0, tx0 = a.link_bytes()
    payload = b"x" * 50_000
    with a.socket() as s:
        s.settimeout(5.0)
        s.connect((b.ip, PORT))
        s.sendall(payload)
        got = b""
        while len(got) < len(payload):
            got += s.recv(65536)
        received, segs, data_segs = a.tcp_bytes(PORT)  # the connection is still open
    rx1, tx1 = a.link_bytes()
    assert tx1 - tx0 >= len(payload) and rx1 - rx0 >= len(payload)
    # the kernel's count of the echo's payload: exactly what came back, no headers
    assert received == len(payload)
    assert segs >= data_segs >= 1
    assert b.tcp_bytes(PORT) == (0, 0, 0)  # b's connection has PORT as its *source* port
    if tc_unavailable_reason("tbf") is None:
        a.shape("1mbit")
        assert "tbf" in a.run(["tc", "qdisc", "show", "dev", "eth0"]).stdout
        hub = subprocess.run(
            ["ip", "netns", "exec", lab.hub, "tc", "qdisc", "show", "dev", a.hub_port],
            capture_output=True, text=True, check=True,
        ).stdout  # fmt: skip
        assert "tbf" in hub
