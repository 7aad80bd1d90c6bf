"""The one place a Zenoh config is built from a process's flags.

The paper's learner transmits θ_u and u to asynchronous workers and collects their results
(Section 3.2, Algorithms 1 and 2); every dfd process opens its Zenoh session from a config built
here, so the learner and the workers agree on how they find each other.

Order of precedence, lowest first: Zenoh's own defaults, then the `config_file`
(`zenoh.Config.from_file`, JSON5 in Zenoh's schema: TLS, user/password, access control ...), then
the flags given here (`mode`, `listen`, `connect`, `connect_timeout_s`, `multicast`), then
`overrides` (one `insert_json5` per key). Defaults filled in by this module only where neither
the file nor a flag set a value:

- `mode` is "peer".
- Multicast scouting is off unless `multicast=True`: with explicit endpoints it only makes
  processes connect to whatever Zenoh node happens to share the LAN. (A file cannot turn it on;
  the flag decides.)
- Client mode disables gossip scouting: a worker talks to its learner or router only.
- `connect/timeout_ms` is -1 (retry forever) and `connect/retry` starts at 250 ms, doubling up to
  4 s, so a worker started before its learner waits for it, and reconnects after the learner
  restarts. In client mode `zenoh.open` blocks until connected (and Ctrl-C is not delivered to
  Python while it blocks); pass `connect_timeout_s` to bound the wait. A peer opens at once and
  keeps connecting in the background.
- `transport/link/rx/max_message_size` must be at least `MIN_RX_MESSAGE_BYTES`: a θ message for
  d = 10^6 float32 parameters is about 4 MB, and Zenoh drops larger messages without an error.

Endpoints use Zenoh's own syntax, `<proto>/<address>[?metadata][#config]`, e.g.
`tcp/127.0.0.1:7447`, `tls/learner:7447`, `tcp/[::1]:7447`; they are checked here so a typo fails
with a `ValueError` naming the endpoint (Zenoh itself accepts `tcp/foo` and fails later).
"""

from __future__ import annotations

import ipaddress
import json
import re
from collections.abc import Mapping, Sequence
from pathlib import Path

import zenoh

MODES = ("peer", "client", "router")
"""Zenoh session modes."""

IP_PROTOCOLS = ("tcp", "tls", "udp", "quic", "ws")
"""Endpoint protocols whose address is `host:port`."""

PATH_PROTOCOLS = ("unixsock-stream",)
"""Endpoint protocols whose address is a filesystem path."""

MIN_RX_MESSAGE_BYTES = 16 * 2**20
"""Smallest accepted `transport/link/rx/max_message_size`: four times a θ message for d = 10^6."""

CONNECT_RETRY = {"period_init_ms": 250, "period_max_ms": 4000, "period_increase_factor": 2}
"""Default `connect/retry` back-off."""

_PROTO_RE = re.compile(r"^([a-z][a-z0-9-]*)/(.+)$")
_HOST_LABEL_RE = re.compile(r"^(?!-)[A-Za-z0-9-]{1,63}(?<!-)$")


def validate_endpoint(endpoint: str, *, listen: bool = False) -> str:
    """Return `endpoint` unchanged if it is a well-formed Zenoh endpoint, else raise ValueError.

    Port 0 (any free port) is only accepted for a listen endpoint.
    """
    if not isinstance(endpoint, str):
        raise ValueError(f"invalid Zenoh endpoint {endpoint!r}: must be a string")
    m = _PROTO_RE.match(endpoint)
    if m is None:
        raise ValueError(
            f"invalid Zenoh endpoint {endpoint!r}: expected <proto>/<address>, "
            "e.g. tcp/127.0.0.1:7447"
        )
    proto, rest = m.groups()
    address = re.split(r"[?#]", rest, maxsplit=1)[0]
    if proto in PATH_PROTOCOLS:
        if not address:
            raise ValueError(f"invalid Zenoh endpoint {endpoint!r}: empty socket path")
        return endpoint
    if proto not in IP_PROTOCOLS:
        known = ", ".join(IP_PROTOCOLS + PATH_PROTOCOLS)
        raise ValueError(
            f"invalid Zenoh endpoint {endpoint!r}: unknown protocol {proto!r} "
            f"(expected one of {known})"
        )
    host, sep, port_s = address.rpartition(":")
    if not sep or not host:
        raise ValueError(f"invalid Zenoh endpoint {endpoint!r}: expected {proto}/<host>:<port>")
    if not port_s.isdigit() or not 0 <= int(port_s) <= 65535:
        raise ValueError(f"invalid Zenoh endpoint {endpoint!r}: port must be 0..65535")
    if int(port_s) == 0 and not listen:
        raise ValueError(f"invalid Zenoh endpoint {endpoint!r}: cannot connect to port 0")
    if host.startswith("["):
        if not host.endswith("]"):
            raise ValueError(f"invalid Zenoh endpoint {endpoint!r}: unclosed '[' in IPv6 address")
        try:
            ipaddress.IPv6Address(host[1:-1])
        except ValueError:
            raise ValueError(
                f"invalid Zenoh endpoint {endpoint!r}: {host[1:-1]!r} is not an IPv6 address"
            ) from None
    elif ":" in host:
        raise ValueError(
            f"invalid Zenoh endpoint {endpoint!r}: write an IPv6 address in brackets, e.g. [::1]"
        )
    elif not all(_HOST_LABEL_RE.match(label) for label in host.split(".")):
        raise ValueError(f"invalid Zenoh endpoint {endpoint!r}: {host!r} is not a valid host name")
    return endpoint


def _insert(config: zenoh.Config, key: str, value: object) -> None:
    try:
        config.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        raise ValueError(f"Zenoh config: cannot set {key!r} to {value!r}: {exc}") from None


def _get(config: zenoh.Config, key: str) -> object:
    try:
        return json.loads(config.get_json(key))
    except zenoh.ZError:
        return None


def _for_mode(value: object, mode: str) -> object:
    """Resolve a Zenoh mode-dependent value ({router: .., peer: .., client: ..})."""
    if isinstance(value, dict) and set(value) <= set(MODES):
        return value.get(mode)
    return value


def build_config(
    *,
    mode: str | None = None,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    config_file: str | Path | None = None,
    multicast: bool = False,
    overrides: Mapping[str, object] | None = None,
    connect_timeout_s: float | None = None,
) -> zenoh.Config:
    """Build the Zenoh config of a dfd process.

    mode: "peer", "client" or "router"; None keeps the file's mode, else "peer".
    listen, connect: endpoints in Zenoh syntax; non-empty replaces the file's list.
    config_file: a Zenoh JSON5 config loaded first.
    multicast: enable multicast scouting (off otherwise, whatever the file says).
    overrides: Zenoh config paths ("transport/link/tx/lease") to JSON-serialisable values,
        applied last.
    connect_timeout_s: how long `zenoh.open` keeps trying the connect endpoints (0 = one try);
        None keeps the file's value, else retries forever.

    Raises ValueError on a bad mode, endpoint, override, file content or a too small
    `transport/link/rx/max_message_size`; FileNotFoundError if `config_file` does not exist.
    """
    if mode is not None and mode not in MODES:
        raise ValueError(f"Zenoh mode must be one of {', '.join(MODES)}, got {mode!r}")
    if isinstance(listen, str) or isinstance(connect, str):
        raise ValueError("listen and connect take a sequence of endpoints, not a single string")
    listen = [validate_endpoint(e, listen=True) for e in listen]
    connect = [validate_endpoint(e) for e in connect]
    if connect_timeout_s is not None and not connect_timeout_s >= 0:
        raise ValueError(f"connect_timeout_s must be >= 0 or None, got {connect_timeout_s!r}")

    if config_file is not None:
        path = Path(config_file)
        if not path.is_file():
            raise FileNotFoundError(f"Zenoh config file not found: {path}")
        try:
            config = zenoh.Config.from_file(str(path))
        except zenoh.ZError as exc:
            raise ValueError(f"Zenoh config file {path}: {exc}") from None
    else:
        config = zenoh.Config()

    file_mode = _get(config, "mode")
    mode = mode or (file_mode if isinstance(file_mode, str) else None) or "peer"
    _insert(config, "mode", mode)
    if listen:
        _insert(config, "listen/endpoints", listen)
    if connect:
        _insert(config, "connect/endpoints", connect)
    _insert(config, "scouting/multicast/enabled", bool(multicast))
    if mode == "client" and _get(config, "scouting/gossip/enabled") is None:
        _insert(config, "scouting/gossip/enabled", False)
    if connect_timeout_s is not None:
        _insert(config, "connect/timeout_ms", round(connect_timeout_s * 1000))
    elif _get(config, "connect/timeout_ms") is None:
        _insert(config, "connect/timeout_ms", -1)
    if _get(config, "connect/retry") is None:
        _insert(config, "connect/retry", CONNECT_RETRY)

    for key, value in (overrides or {}).items():
        _insert(config, key, value)

    max_msg = _get(config, "transport/link/rx/max_message_size")
    if isinstance(max_msg, int) and max_msg < MIN_RX_MESSAGE_BYTES:
        raise ValueError(
            f"transport/link/rx/max_message_size is {max_msg} bytes; dfd needs at least "
            f"{MIN_RX_MESSAGE_BYTES} (θ messages are several MB and larger ones are dropped "
            "silently)"
        )
    final_mode = str(_get(config, "mode"))
    # Endpoints from the file and the overrides get the same check as the flags.
    for key, is_listen in (("listen/endpoints", True), ("connect/endpoints", False)):
        for endpoint in _for_mode(_get(config, key), final_mode) or ():
            validate_endpoint(endpoint, listen=is_listen)
    endpoints = _for_mode(_get(config, "connect/endpoints"), final_mode)
    multicast_on = _get(config, "scouting/multicast/enabled")
    if final_mode == "client" and not endpoints and multicast_on is not True:
        raise ValueError(
            "Zenoh client mode needs a connect endpoint (e.g. tcp/learner:7447) "
            "or multicast scouting"
        )
    return config
