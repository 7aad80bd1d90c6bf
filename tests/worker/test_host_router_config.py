"""The host router's Zenoh config: the worker's file upstream, one unix socket below."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import zenoh

from dfd.worker.options import WorkerOptionError, WorkerOptions
from dfd.worker.transport import host_router_config

DEPLOY = Path(__file__).resolve().parents[2] / "deploy" / "zenoh"
ENDPOINT = "unixsock-stream//tmp/dfd-worker-x/router.sock"


def _get(config: zenoh.Config, key: str) -> object:
    return json.loads(config.get_json(key))


@pytest.mark.parametrize("file", [None, "worker-tls.json5", "worker-auth.json5"])
def test_router_listens_on_its_socket_only_and_keeps_the_files_security(file):
    path = DEPLOY / file if file else None
    config = host_router_config(
        connect=("tls/learner.example.org:7447",), config_file=path, endpoint=ENDPOINT
    )
    assert _get(config, "mode") == "router"
    assert _get(config, "listen/endpoints") == [ENDPOINT]
    assert _get(config, "connect/endpoints") == ["tls/learner.example.org:7447"]
    assert _get(config, "scouting/gossip/enabled") is False
    assert _get(config, "scouting/multicast/enabled") is False
    if file == "worker-tls.json5":
        tls = _get(config, "transport/link/tls")
        assert tls["connect_certificate"] == "/etc/dfd/tls/worker.pem"
        assert tls["enable_mtls"] is True and tls["verify_name_on_connect"] is True
    if file == "worker-auth.json5":
        assert _get(config, "transport/auth/usrpwd/user") == "worker"


def test_a_files_listen_endpoints_are_replaced_and_protocols_extended(tmp_path):
    f = tmp_path / "w.json5"
    f.write_text(
        '{mode: "client", listen: {endpoints: ["tcp/0.0.0.0:7447"]},'
        ' transport: {link: {protocols: ["tls"]}}}'
    )
    config = host_router_config(connect=("tls/l:7447",), config_file=f, endpoint=ENDPOINT)
    assert _get(config, "listen/endpoints") == [ENDPOINT]
    assert _get(config, "transport/link/protocols") == ["tls", "unixsock-stream"]


def test_host_link_option():
    assert WorkerOptions().validate().host_link == "router"
    assert WorkerOptions(host_link="direct").validate().host_link == "direct"
    with pytest.raises(WorkerOptionError, match="--host-link"):
        WorkerOptions(host_link="mesh").validate()
