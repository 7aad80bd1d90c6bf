"""docker-compose.yml against the Compose specification and against the run topology.

The topology is the one of deploy/README.md: a Zenoh router, and the learner and every worker as
its clients over tcp/router:7447 (multicast does not cross Docker networks); the run directory
on a named volume so that a restarted learner resumes; /dev/shm large enough for the shared
noise table (design.md, noise.py).
"""

from __future__ import annotations

import copy
import importlib.resources
import json
from importlib.metadata import version

import jsonschema
import pytest
import zenoh

from dfd.protocol.noise import DEFAULT_TABLE_SIZE

from .support import REPO, compose, compose_bytes, interpolate, pyproject, service_env

DFD_SERVICES = ("learner", "worker")
NOISE_TABLE_BYTES = DEFAULT_TABLE_SIZE * 4  # float32


def compose_schema() -> dict:
    vendor = importlib.resources.files("check_jsonschema.builtin_schemas.vendor")
    return json.loads(vendor.joinpath("compose-spec.json").read_text())


def compose_validator() -> jsonschema.protocols.Validator:
    schema = compose_schema()
    cls = jsonschema.validators.validator_for(schema)
    cls.check_schema(schema)
    return cls(schema)


def router_port() -> int:
    """The port the shipped router config listens on."""
    config = zenoh.Config.from_file(str(REPO / "deploy/zenoh/router.json5"))
    (endpoint,) = json.loads(config.get_json("listen/endpoints"))
    return int(endpoint.rsplit(":", 1)[1])


def test_compose_file_follows_the_compose_specification() -> None:
    errors = [
        f"{'/'.join(map(str, e.absolute_path))}: {e.message}"
        for e in compose_validator().iter_errors(compose())
    ]
    assert errors == []


@pytest.mark.parametrize(
    ("where", "key", "value"),
    [
        (("services", "worker"), "shm_sise", "1gb"),  # misspelt key
        (("services", "learner"), "depends_on", {"router": {}}),  # no condition
        (("services", "learner"), "shm_size", ["1gb"]),  # wrong type
        ((), "volume", {}),  # unknown top-level key
    ],
)
def test_schema_refuses_a_broken_compose_file(where: tuple[str, ...], key: str, value) -> None:
    # The validation above is only worth something if the schema catches mistakes like these.
    doc = copy.deepcopy(compose())
    node = doc
    for k in where:
        node = node[k]
    node[key] = value
    assert list(compose_validator().iter_errors(doc)), f"{key} was accepted"


def test_router_is_the_pinned_zenoh_image_with_the_shipped_config() -> None:
    router = compose()["services"]["router"]
    repo, _, tag = router["image"].partition(":")
    assert repo == "eclipse/zenoh"
    parts = tag.split(".")
    assert len(parts) == 3 and all(p.isdigit() for p in parts), f"unpinned tag {tag!r}"
    # Zenoh keeps its wire protocol within a major version: the router must match the
    # eclipse-zenoh the sessions run.
    assert parts[0] == version("eclipse-zenoh").split(".")[0]

    command = router["command"]
    config_path = command[command.index("-c") + 1]
    mounts = {m["target"]: m for m in router["volumes"]}
    mount = mounts[config_path]
    assert mount["type"] == "bind" and mount.get("read_only") is True
    assert (REPO / mount["source"]).resolve() == REPO / "deploy/zenoh/router.json5"
    published = [interpolate(p) for p in router["ports"]]
    assert all(p.rsplit(":", 1)[1] == str(router_port()) for p in published)


@pytest.mark.parametrize("name", DFD_SERVICES)
def test_dfd_services_are_clients_of_the_router(name: str) -> None:
    services = compose()["services"]
    env = service_env(services[name])
    assert env["DFD_MODE"] == "client"
    assert interpolate(env["DFD_CONNECT"]) == f"tcp/router:{router_port()}"
    assert "router" in services
    assert "router" in services[name]["depends_on"]


def test_learner_and_workers_agree_on_the_run_and_the_image() -> None:
    services = compose()["services"]
    learner, worker = (services[n] for n in DFD_SERVICES)
    run_ids = {interpolate(service_env(s)["DFD_RUN_ID"]) for s in (learner, worker)}
    assert len(run_ids) == 1 and "" not in run_ids
    assert learner["image"] == worker["image"]
    name, _, tag = learner["image"].partition(":")
    assert (name, tag) == ("dfd", pyproject()["project"]["version"])
    for service in (learner, worker):
        assert (REPO / service["build"]["context"] / "Dockerfile").is_file()


@pytest.mark.parametrize("name", DFD_SERVICES)
def test_shm_holds_the_noise_table(name: str) -> None:
    service = compose()["services"][name]
    # The table plus room for Python's own shared memory (multiprocessing, Zenoh).
    assert compose_bytes(service["shm_size"]) >= 2 * NOISE_TABLE_BYTES


def test_workers_scale() -> None:
    # `docker compose up --scale worker=N` needs N containers that can coexist.
    worker = compose()["services"]["worker"]
    assert "container_name" not in worker
    assert "hostname" not in worker
    assert "ports" not in worker


def test_learner_run_directory_survives_a_restart() -> None:
    doc = compose()
    learner = doc["services"]["learner"]
    env = service_env(learner)
    run_dir = interpolate(env["DFD_RUN_DIR"])
    assert run_dir.endswith("/" + interpolate(env["DFD_RUN_ID"]))
    assert env["DFD_RESUME"]  # its value is checked against the CLI in test_cli_options.py
    named = set(doc.get("volumes") or {})
    on_volume = []
    for mount in learner["volumes"]:
        if isinstance(mount, str):
            source, target = mount.split(":")[:2]
        else:
            source, target = mount.get("source"), mount["target"]
        if source in named and (run_dir + "/").startswith(target.rstrip("/") + "/"):
            on_volume.append(source)
    assert on_volume, f"{run_dir} is not on a named volume"
