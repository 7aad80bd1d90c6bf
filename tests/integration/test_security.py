"""Secure Zenoh endpoints with real sessions on 127.0.0.1: mTLS, user/password and access control.

The shipped example configs in deploy/zenoh/ are used as they are, with only endpoints and file
paths overridden; certificates come from running deploy/tls/gen-certs.sh into a temporary
directory.

Topology everywhere: the learner is a peer that listens; workers are clients of the learner, so
every worker's traffic, including worker-to-worker, passes through the learner's session, which is
the one holding the TLS, credentials and access-control configuration.

How a refused session shows up, as measured with zenoh 1.10:
- a client (connect timeout 0) gets `zenoh.ZError` from `zenoh.open`;
- a peer's `zenoh.open` returns anyway (peers keep retrying in the background), but the session
  has no peer and nothing it puts is delivered.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh

from dfd.protocol.keys import DISCOVER_CONFIG, Keys
from dfd.protocol.zenoh_config import build_config
from tests.conftest import generate_certs

DEPLOY = Path(__file__).resolve().parents[2] / "deploy" / "zenoh"
CREDENTIALS = DEPLOY / "credentials.example.txt"
K = Keys("sec")
WAIT_S = 60.0  # bound for anything that should arrive: only a hang reaches it, however busy
QUIET_S = 1.5  # how long something that must not arrive is given to arrive anyway

Opener = Callable[[zenoh.Config], zenoh.Session]


class Inbox:
    """Callback that records (key, payload) pairs and lets a test wait for one."""

    def __init__(self) -> None:
        self.items: list[tuple[str, bytes]] = []
        self._cond = threading.Condition()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._cond:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes()))
            self._cond.notify_all()

    def payloads(self) -> list[bytes]:
        with self._cond:
            return [p for _, p in self.items]

    def wait_for(self, payload: bytes, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        with self._cond:
            while payload not in (p for _, p in self.items):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return True


def put_until(
    sender: zenoh.Session | zenoh.Publisher, key: str | None, payload: bytes, inbox: Inbox
) -> bool:
    """Put until `inbox` has the payload: declarations take a moment to reach the other side.

    `sender` is a session (with `key`) or a publisher (`key` None).
    """
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        if key is None:
            sender.put(payload)
        else:
            sender.put(key, payload)
        if inbox.wait_for(payload, 0.1):
            return True
    return False


def get_payloads(session: zenoh.Session, key: str) -> list[bytes]:
    return [r.ok.payload.to_bytes() for r in session.get(key, timeout=WAIT_S) if r.ok is not None]


# ------------------------------------------------------------------ configs


def tls_paths(tls_dir: Path, role: str) -> dict[str, object]:
    side = "listen" if role == "learner" else "connect"
    return {
        "transport/link/tls/root_ca_certificate": str(tls_dir / "ca.pem"),
        f"transport/link/tls/{side}_certificate": str(tls_dir / f"{role}.pem"),
        f"transport/link/tls/{side}_private_key": str(tls_dir / f"{role}.key"),
    }


def learner_tls(tls_dir: Path, port: int, file: str = "learner-tls.json5") -> zenoh.Config:
    return build_config(
        config_file=DEPLOY / file,
        listen=[f"tls/127.0.0.1:{port}"],
        overrides=tls_paths(tls_dir, "learner"),
    )


def worker_tls(tls_dir: Path, port: int, **overrides: object) -> zenoh.Config:
    return build_config(
        config_file=DEPLOY / "worker-tls.json5",
        connect=[f"tls/127.0.0.1:{port}"],
        connect_timeout_s=0,
        overrides={**tls_paths(tls_dir, "worker"), **overrides},
    )


def learner_auth(port: int, file: str = "learner-auth.json5", **overrides: object) -> zenoh.Config:
    return build_config(
        config_file=DEPLOY / file,
        listen=[f"tcp/127.0.0.1:{port}"],
        overrides={"transport/auth/usrpwd/dictionary_file": str(CREDENTIALS), **overrides},
    )


def worker_auth(port: int, **overrides: object) -> zenoh.Config:
    return build_config(
        config_file=DEPLOY / "worker-auth.json5",
        connect=[f"tcp/127.0.0.1:{port}"],
        connect_timeout_s=0,
        overrides=overrides,
    )


def serve_config(learner: zenoh.Session) -> None:
    learner.declare_queryable(K.config, lambda q: q.reply(q.key_expr, b"run-config"))


# ------------------------------------------------------------------ TLS


def test_mtls_worker_puts_and_queries(tls_dir: Path, free_port: int, zenoh_session: Opener):
    learner = zenoh_session(learner_tls(tls_dir, free_port))
    results = Inbox()
    learner.declare_subscriber(K.results_all, results)
    serve_config(learner)

    worker = zenoh_session(worker_tls(tls_dir, free_port))
    theta = Inbox()
    worker.declare_subscriber(K.theta, theta)

    assert put_until(worker, K.results_for(7), b"result", results)
    assert (K.results_for(7), b"result") in results.items
    assert get_payloads(worker, K.config) == [b"run-config"]
    assert put_until(learner, K.theta, b"theta", theta)


@pytest.mark.parametrize("mode", ["client", "peer"])
@pytest.mark.parametrize("cert", ["none", "foreign-ca", "not-sent"])
def test_worker_without_valid_client_cert_is_refused(
    tls_dir: Path, tmp_path: Path, free_port: int, zenoh_session: Opener, mode: str, cert: str
):
    """No certificate, one from another CA, or one configured without enable_mtls: refused.

    The same learner then admits a correctly configured worker (the positive control), so the
    refusal is the certificate's doing and not a dead endpoint.
    """
    learner = zenoh_session(learner_tls(tls_dir, free_port))
    results = Inbox()
    learner.declare_subscriber(K.results_all, results)

    overrides: dict[str, object] = {"mode": mode}
    if cert == "none":  # a plain TLS client
        overrides.update(
            {
                "transport/link/tls/connect_certificate": None,
                "transport/link/tls/connect_private_key": None,
                "transport/link/tls/enable_mtls": False,
            }
        )
    elif cert == "foreign-ca":
        foreign = generate_certs(tmp_path / "foreign")
        overrides.update(tls_paths(foreign, "worker"))
        # trusts the real CA, presents a certificate the learner cannot verify
        overrides["transport/link/tls/root_ca_certificate"] = str(tls_dir / "ca.pem")
    else:  # certificate and key configured, but Zenoh only sends them with enable_mtls
        overrides["transport/link/tls/enable_mtls"] = False
    config = worker_tls(tls_dir, free_port, **overrides)

    if mode == "client":
        with pytest.raises(zenoh.ZError):
            zenoh_session(config)
    else:
        rogue = zenoh_session(config)
        deadline = time.monotonic() + QUIET_S
        while time.monotonic() < deadline:
            rogue.put(K.results_for(1), b"rogue")
            time.sleep(0.1)
        assert list(rogue.info.peers_zid()) == []
        assert b"rogue" not in results.payloads()

    worker = zenoh_session(worker_tls(tls_dir, free_port))
    assert put_until(worker, K.results_for(1), b"good", results)
    assert b"rogue" not in results.payloads()


# ------------------------------------------------------------------ user / password


def test_user_password_right_credentials_deliver(free_port: int, zenoh_session: Opener):
    learner = zenoh_session(learner_auth(free_port))
    results = Inbox()
    learner.declare_subscriber(K.results_all, results)
    serve_config(learner)
    # the shipped worker-auth.json5 and credentials.example.txt agree
    worker = zenoh_session(worker_auth(free_port))
    assert put_until(worker, K.results_for(3), b"result", results)
    assert get_payloads(worker, K.config) == [b"run-config"]


@pytest.mark.parametrize(
    "credentials",
    [
        {"transport/auth/usrpwd/password": "wrong"},
        {"transport/auth/usrpwd/user": "intruder"},
        {"transport/auth/usrpwd/user": None, "transport/auth/usrpwd/password": None},
    ],
    ids=["wrong-password", "unknown-user", "no-credentials"],
)
def test_user_password_wrong_or_missing_cannot_connect(
    free_port: int, zenoh_session: Opener, credentials: dict[str, object]
):
    learner = zenoh_session(learner_auth(free_port))
    results = Inbox()
    learner.declare_subscriber(K.results_all, results)
    with pytest.raises(zenoh.ZError):
        zenoh_session(worker_auth(free_port, **credentials))
    # positive control: the learner is up and admits the right pair
    worker = zenoh_session(worker_auth(free_port))
    assert put_until(worker, K.results_for(3), b"good", results)


# ------------------------------------------------------------------ access control


@pytest.mark.parametrize("identity", ["cert", "user"])
def test_acl_worker_cannot_publish_learner_keys(
    tls_dir: Path, free_port: int, zenoh_session: Opener, identity: str
):
    """With deploy/zenoh/learner-acl.json5, an authenticated worker's allowed traffic keeps
    flowing, and its puts on θ, control, config and latest_theta, its deletion of θ and its config
    queryable reach nobody.

    The learner and worker A declare what the real transports declare (the learner's subscribers
    on results, obs_stats and status; A's publishers), since the rules must also let those
    declarations through. Worker A then misbehaves with plain session puts; worker B is an honest
    worker. Messages on one link keep their order, so once A's later allowed result has reached
    the learner, its earlier puts have been delivered or dropped there; and once the learner's
    later θ has reached B, anything the learner forwarded to B before it has arrived.
    """
    if identity == "cert":
        learner_cfg = learner_tls(tls_dir, free_port, file="learner-acl.json5")

        def worker_cfg() -> zenoh.Config:
            return worker_tls(tls_dir, free_port)
    else:
        learner_cfg = learner_auth(
            free_port, file="learner-acl.json5", **{"transport/link/protocols": ["tcp"]}
        )

        def worker_cfg() -> zenoh.Config:
            return worker_auth(free_port)

    learner = zenoh_session(learner_cfg)
    at_learner = Inbox()
    for key in (K.results_all, K.obs_stats, K.status_all):
        learner.declare_subscriber(key, at_learner)
    forged_at_learner = Inbox()
    for key in (K.theta, K.control, K.config, K.latest_theta):
        learner.declare_subscriber(key, forged_at_learner)
    serve_config(learner)
    learner.declare_queryable(K.latest_theta, lambda q: q.reply(q.key_expr, b"theta-0"))
    theta_pub = learner.declare_publisher(K.theta, congestion_control=zenoh.CongestionControl.BLOCK)

    a = zenoh_session(worker_cfg())
    b = zenoh_session(worker_cfg())
    at_b = Inbox()
    for key in (K.theta, K.control, K.results_all, K.config):
        b.declare_subscriber(key, at_b)
    a.declare_queryable(K.config, lambda q: q.reply(q.key_expr, b"forged-config"))
    token = a.liveliness().declare_token(K.worker("a"))
    results_pub = a.declare_publisher(K.results_for(42))
    obs_pub = a.declare_publisher(K.obs_stats)
    status_pub = a.declare_publisher(K.status("a"))

    # allowed, both directions: results, stats and status in; θ out; queries answered
    assert put_until(results_pub, None, b"result-1", at_learner)
    assert put_until(obs_pub, None, b"obs-1", at_learner)
    assert put_until(status_pub, None, b"status-1", at_learner)
    assert put_until(theta_pub, None, b"theta-1", at_b)
    assert get_payloads(b, K.latest_theta) == [b"theta-0"]
    querier = b.declare_querier(K.latest_theta, timeout=WAIT_S)  # kept: dropping it undeclares
    replies = [r.ok.payload.to_bytes() for r in querier.get() if r.ok is not None]
    assert replies == [b"theta-0"]
    assert [str(r.ok.key_expr) for r in learner.liveliness().get(K.workers) if r.ok] == [
        K.worker("a")
    ]

    # denied: A impersonates the learner
    for name in ("theta", "control", "config", "latest_theta"):
        a.put(getattr(K, name), b"forged-" + name.encode())
    a.delete(K.theta)
    time.sleep(0.5)  # publishers keep sending well after their first samples
    results_pub.put(b"result-2")  # allowed, after the forged ones on the same link
    assert at_learner.wait_for(b"result-2", WAIT_S)
    assert put_until(theta_pub, None, b"theta-2", at_b)

    # the only config answer anyone gets is the learner's, also when discovering runs
    assert get_payloads(b, K.config) == [b"run-config"]
    assert get_payloads(b, DISCOVER_CONFIG) == [b"run-config"]
    assert get_payloads(learner, K.config) == [b"run-config"]
    token.undeclare()

    # the learner's own θ puts reach its local subscriber; nothing of A's does
    forged = forged_at_learner.items
    assert all(p in (b"theta-1", b"theta-2") for _, p in forged), forged
    seen_by_b = at_b.payloads()
    assert not [p for p in seen_by_b if p.startswith(b"forged")], seen_by_b
    # B sees θ but not other workers' results, statistics or status
    assert not {b"result-1", b"result-2", b"obs-1", b"status-1"} & set(seen_by_b)
    assert {b"theta-1", b"theta-2"} <= set(seen_by_b)
