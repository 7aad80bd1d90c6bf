"""build_config: precedence (defaults < file < flags < overrides), endpoint checks, and the
connect-retry behaviour with real sessions over TCP on 127.0.0.1."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest
import zenoh

from dfd.protocol.zenoh_config import (
    CONNECT_RETRY,
    MIN_RX_MESSAGE_BYTES,
    build_config,
    validate_endpoint,
)

DEPLOY_ZENOH = Path(__file__).resolve().parents[2] / "deploy" / "zenoh"
SECURE_CONFIGS = sorted(
    p for p in DEPLOY_ZENOH.glob("*.json5") if any(s in p.name for s in ("tls", "auth", "acl"))
)


def get(config: zenoh.Config, key: str) -> object:
    return json.loads(config.get_json(key))


def write(tmp_path: Path, text: str, name: str = "z.json5") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


# ------------------------------------------------------------------ defaults


def test_defaults_peer_no_multicast_retry_forever() -> None:
    config = build_config()
    assert get(config, "mode") == "peer"
    assert get(config, "scouting/multicast/enabled") is False
    assert get(config, "connect/timeout_ms") == -1
    assert get(config, "connect/retry") == CONNECT_RETRY
    assert get(config, "transport/link/rx/max_message_size") >= MIN_RX_MESSAGE_BYTES
    assert get(config, "connect/endpoints") == []


def test_client_mode_disables_gossip_and_sets_endpoints() -> None:
    config = build_config(mode="client", connect=["tcp/127.0.0.1:7447", "tls/learner:7448"])
    assert get(config, "mode") == "client"
    assert get(config, "scouting/gossip/enabled") is False
    assert get(config, "connect/endpoints") == ["tcp/127.0.0.1:7447", "tls/learner:7448"]


def test_peer_mode_keeps_gossip_default() -> None:
    assert get(build_config(mode="peer"), "scouting/gossip/enabled") is None


def test_listen_endpoints() -> None:
    config = build_config(mode="router", listen=["tcp/0.0.0.0:7447", "tcp/[::]:0"])
    assert get(config, "listen/endpoints") == ["tcp/0.0.0.0:7447", "tcp/[::]:0"]
    assert get(config, "mode") == "router"


def test_multicast_on_request() -> None:
    assert get(build_config(multicast=True), "scouting/multicast/enabled") is True


def test_client_without_endpoint_is_rejected() -> None:
    with pytest.raises(ValueError, match="client mode needs a connect endpoint"):
        build_config(mode="client")
    # multicast scouting is the other way to find a router
    build_config(mode="client", multicast=True)


def test_bad_mode() -> None:
    with pytest.raises(ValueError, match="'worker'"):
        build_config(mode="worker")


def test_single_string_instead_of_sequence() -> None:
    with pytest.raises(ValueError, match="sequence"):
        build_config(connect="tcp/127.0.0.1:7447")  # type: ignore[arg-type]


# ------------------------------------------------------------------ endpoints

GOOD_CONNECT = [
    "tcp/127.0.0.1:7447",
    "tls/localhost:7447",
    "tls/learner.example.org:443",
    "tcp/[::1]:7447",
    "udp/10.77.0.1:7447",
    "quic/learner:7447",
    "ws/learner:8080",
    "tcp/127.0.0.1:7447#iface=lo",
    "tcp/127.0.0.1:7447?prio=1-5",
    "unixsock-stream//tmp/dfd.sock",
]

BAD = [
    ("", "expected <proto>/<address>"),
    ("127.0.0.1:7447", "expected <proto>/<address>"),
    ("tcp/learner", "expected tcp/<host>:<port>"),
    ("tcp/:7447", "expected tcp/<host>:<port>"),
    ("tcp/127.0.0.1:99999", "port must be 0..65535"),
    ("tcp/127.0.0.1:http", "port must be 0..65535"),
    ("tcp/127.0.0.1:0", "cannot connect to port 0"),
    ("bogus/127.0.0.1:7447", "unknown protocol 'bogus'"),
    ("TCP/127.0.0.1:7447", "expected <proto>/<address>"),
    ("tcp/::1:7447", "IPv6 address in brackets"),
    ("tcp/[::1:7447", r"unclosed '\['"),
    ("tcp/[not-v6]:7447", "not an IPv6 address"),
    ("tcp/bad_host:7447", "not a valid host name"),
    ("tcp/-learner:7447", "not a valid host name"),
    ("tcp/a..b:7447", "not a valid host name"),
    ("unixsock-stream/", "expected <proto>/<address>"),
]


@pytest.mark.parametrize("endpoint", GOOD_CONNECT)
def test_good_endpoints(endpoint: str) -> None:
    assert validate_endpoint(endpoint) == endpoint
    assert get(build_config(connect=[endpoint]), "connect/endpoints") == [endpoint]


@pytest.mark.parametrize(("endpoint", "why"), BAD)
def test_bad_connect_endpoint_named_in_error(endpoint: str, why: str) -> None:
    with pytest.raises(ValueError, match=why) as info:
        build_config(mode="client", connect=["tcp/127.0.0.1:7447", endpoint])
    assert repr(endpoint) in str(info.value)


def test_port_zero_is_fine_for_listen_only() -> None:
    assert validate_endpoint("tcp/127.0.0.1:0", listen=True)
    with pytest.raises(ValueError, match="'tcp/127.0.0.1:0'"):
        build_config(connect=["tcp/127.0.0.1:0"])


def test_bad_listen_endpoint() -> None:
    with pytest.raises(ValueError, match="'tls/0.0.0.0'"):
        build_config(listen=["tls/0.0.0.0"])


def test_non_string_endpoint() -> None:
    with pytest.raises(ValueError, match="must be a string"):
        build_config(connect=[7447])  # type: ignore[list-item]


def test_bad_endpoint_in_file_is_caught(tmp_path: Path) -> None:
    path = write(tmp_path, '{ mode: "client", connect: { endpoints: ["tcp/learner"] } }')
    with pytest.raises(ValueError, match="'tcp/learner'"):
        build_config(config_file=path)


# ------------------------------------------------------------------ precedence


def test_file_values_kept_when_no_flag(tmp_path: Path) -> None:
    path = write(
        tmp_path,
        """{
          mode: "client",
          connect: { endpoints: ["tcp/10.77.0.1:7447"], timeout_ms: 1500,
                     retry: { period_init_ms: 100, period_max_ms: 200,
                              period_increase_factor: 2 } },
          transport: { link: { tx: { lease: 3000 } } },
        }""",
    )
    config = build_config(config_file=path)
    assert get(config, "mode") == "client"
    assert get(config, "connect/endpoints") == ["tcp/10.77.0.1:7447"]
    assert get(config, "connect/timeout_ms") == 1500
    assert get(config, "connect/retry")["period_init_ms"] == 100
    assert get(config, "transport/link/tx/lease") == 3000


def test_flags_win_over_file(tmp_path: Path) -> None:
    path = write(
        tmp_path,
        """{ mode: "client", connect: { endpoints: ["tcp/10.77.0.1:7447"], timeout_ms: 1500 },
             listen: { endpoints: ["tcp/127.0.0.1:0"] },
             scouting: { multicast: { enabled: true } } }""",
    )
    config = build_config(
        config_file=path,
        mode="peer",
        connect=["tcp/127.0.0.1:7000"],
        listen=["tcp/127.0.0.1:7001"],
        connect_timeout_s=2.5,
    )
    assert get(config, "mode") == "peer"
    assert get(config, "connect/endpoints") == ["tcp/127.0.0.1:7000"]
    assert get(config, "listen/endpoints") == ["tcp/127.0.0.1:7001"]
    assert get(config, "connect/timeout_ms") == 2500
    # multicast is decided by the flag alone
    assert get(config, "scouting/multicast/enabled") is False


def test_file_gossip_setting_kept_in_client_mode(tmp_path: Path) -> None:
    path = write(tmp_path, "{ scouting: { gossip: { enabled: true } } }")
    config = build_config(config_file=path, mode="client", connect=["tcp/127.0.0.1:7447"])
    assert get(config, "scouting/gossip/enabled") is True


def test_overrides_win_over_flags() -> None:
    config = build_config(
        mode="client",
        connect=["tcp/127.0.0.1:7447"],
        overrides={"connect/timeout_ms": 0, "transport/link/tx/lease": 4000, "mode": "peer"},
    )
    assert get(config, "connect/timeout_ms") == 0
    assert get(config, "transport/link/tx/lease") == 4000
    assert get(config, "mode") == "peer"


def test_bad_override_key_named() -> None:
    with pytest.raises(ValueError, match="'transport/no_such_key'"):
        build_config(overrides={"transport/no_such_key": 1})


def test_bad_override_value_named() -> None:
    with pytest.raises(ValueError, match="'transport/link/tx/lease'"):
        build_config(overrides={"transport/link/tx/lease": "soon"})


@pytest.mark.parametrize("timeout", [-1, -0.5, float("nan")])
def test_bad_connect_timeout(timeout: float) -> None:
    with pytest.raises(ValueError, match="connect_timeout_s"):
        build_config(connect_timeout_s=timeout)


def test_connect_timeout_zero_means_single_try() -> None:
    assert get(build_config(connect_timeout_s=0), "connect/timeout_ms") == 0


# ------------------------------------------------------------------ message size


def test_small_max_message_size_rejected_from_override() -> None:
    with pytest.raises(ValueError, match="max_message_size is 65536"):
        build_config(overrides={"transport/link/rx/max_message_size": 65536})


def test_small_max_message_size_rejected_from_file(tmp_path: Path) -> None:
    path = write(tmp_path, "{ transport: { link: { rx: { max_message_size: 1000000 } } } }")
    with pytest.raises(ValueError, match="max_message_size is 1000000"):
        build_config(config_file=path)


def test_min_message_size_covers_the_largest_theta() -> None:
    codec = pytest.importorskip("dfd.protocol.codec")
    assert codec.MAX_THETA_BYTES <= MIN_RX_MESSAGE_BYTES


# ------------------------------------------------------------------ files


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="nope.json5"):
        build_config(config_file=tmp_path / "nope.json5")


@pytest.mark.parametrize("text", ["{ mode: ", "{ no_such_section: 1 }", '{ mode: "boss" }'])
def test_malformed_file_named(tmp_path: Path, text: str) -> None:
    path = write(tmp_path, text, "broken.json5")
    with pytest.raises(ValueError, match="broken.json5"):
        build_config(config_file=path)


@pytest.mark.parametrize("path", SECURE_CONFIGS, ids=lambda p: p.name)
def test_deploy_configs_load(path: Path) -> None:
    config = build_config(config_file=path)
    assert get(config, "scouting/multicast/enabled") is False
    assert get(config, "mode") in ("peer", "client")


def test_deploy_configs_exist() -> None:
    names = {p.name for p in SECURE_CONFIGS}
    assert {
        "learner-tls.json5",
        "worker-tls.json5",
        "learner-auth.json5",
        "worker-auth.json5",
        "learner-acl.json5",
    } <= names


# ------------------------------------------------------------------ real sessions


class Inbox:
    def __init__(self) -> None:
        self.payloads: list[bytes] = []
        self.event = threading.Event()

    def __call__(self, sample: zenoh.Sample) -> None:
        self.payloads.append(sample.payload.to_bytes())
        self.event.set()


def put_until_received(session: zenoh.Session, key: str, inbox: Inbox, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        session.put(key, b"ping")
        if inbox.event.wait(0.05):
            return True
    return False


def test_worker_started_before_learner_waits_and_reconnects(free_port: int) -> None:
    """A client opened before its learner exists blocks in zenoh.open until the learner listens,
    and delivers again after the learner restarts on the same endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_port}"
    learner_config = build_config(mode="peer", listen=[endpoint])
    # bounded so that a regression fails the test instead of hanging it
    worker_config = build_config(mode="client", connect=[endpoint], connect_timeout_s=20)
    opened: list[zenoh.Session] = []
    errors: list[BaseException] = []

    def open_worker() -> None:
        try:
            opened.append(zenoh.open(worker_config))
        except BaseException as exc:  # reported by the assertion below
            errors.append(exc)

    thread = threading.Thread(target=open_worker, daemon=True)
    thread.start()
    sessions: list[zenoh.Session] = []
    try:
        time.sleep(0.5)
        assert thread.is_alive(), f"zenoh.open returned before the learner existed: {errors}"
        learner = zenoh.open(learner_config)
        sessions.append(learner)
        inbox = Inbox()
        learner.declare_subscriber("dfd/t/results/1", inbox)
        thread.join(60)
        assert not thread.is_alive() and not errors and opened, errors
        worker = opened[0]
        # the bounds only catch a hang: a busy machine takes longer to route the first put
        assert put_until_received(worker, "dfd/t/results/1", inbox, 60.0)

        learner.close()
        sessions.remove(learner)
        learner = zenoh.open(learner_config)
        sessions.append(learner)
        inbox = Inbox()
        learner.declare_subscriber("dfd/t/results/1", inbox)
        assert put_until_received(worker, "dfd/t/results/1", inbox, 60.0)
    finally:
        thread.join(20)
        for s in opened + sessions:
            s.close()


def test_client_with_zero_timeout_fails_fast(free_port: int) -> None:
    config = build_config(
        mode="client", connect=[f"tcp/127.0.0.1:{free_port}"], connect_timeout_s=0
    )
    with pytest.raises(zenoh.ZError):
        zenoh.open(config).close()
