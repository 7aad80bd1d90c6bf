"""deploy/k8s against the Kubernetes API schemas (strict, vendored) and against the topology.

Every manifest `kubectl apply -k` would send for deploy/k8s, deploy/k8s/base and
deploy/k8s/secure is rendered offline with `kubectl kustomize` and validated; then the objects
are checked against each other (Service selectors and ports, ConfigMap and volume references),
against the Compose file and the image (same router pin, same user), and the secure overlay
against the TLS configs it loads and the Secrets deploy/README.md tells how to create.
"""

from __future__ import annotations

import copy
import json
import re
import shlex
from pathlib import Path
from typing import Any

import pytest
import zenoh

from dfd.protocol.noise import DEFAULT_TABLE_SIZE

from .support import (
    K8S_DIRS,
    K8S_SCHEMA_DIR,
    REPO,
    by_kind_name,
    compose,
    container_env,
    dockerfile,
    image_paths,
    k8s_bytes,
    k8s_validator,
    kustomize,
    pod_spec,
    pyproject,
    sha256,
    sha256_sums,
    yaml_docs,
)

NOISE_TABLE_BYTES = DEFAULT_TABLE_SIZE * 4  # float32
BASE = REPO / "deploy/k8s/base"


def rendered(directory: str) -> list[dict[str, Any]]:
    return kustomize(directory)


def dfd_containers(docs: list[dict[str, Any]]) -> dict[str, tuple[dict, dict]]:
    """component label -> (workload, its dfd container) for the learner and the workers."""
    out = {}
    for doc in docs:
        spec = pod_spec(doc)
        if spec is None:
            continue
        for c in spec["containers"]:
            if c["image"].split(":")[0] == "dfd":
                out[doc["metadata"]["labels"]["app.kubernetes.io/component"]] = (doc, c)
    return out


def test_vendored_schemas_are_the_published_files() -> None:
    sums = sha256_sums(K8S_SCHEMA_DIR)
    present = {p.name for p in K8S_SCHEMA_DIR.glob("*.json")}
    assert present == set(sums)
    for name, digest in sums.items():
        assert sha256(K8S_SCHEMA_DIR / name) == digest, f"{name} differs from its source"


@pytest.mark.parametrize("directory", K8S_DIRS)
def test_manifests_follow_the_kubernetes_schemas(directory: str) -> None:
    docs = rendered(directory)
    assert docs
    for doc in docs:
        errors = [
            f"{doc['kind']}/{doc['metadata']['name']} {'/'.join(map(str, e.absolute_path))}: "
            f"{e.message}"
            for e in k8s_validator(doc).iter_errors(doc)
        ]
        assert errors == []


@pytest.mark.parametrize(
    ("kind", "path", "value"),
    [
        ("Deployment", ("spec", "replica"), 4),  # misspelt
        ("StatefulSet", ("spec", "template", "spec", "containers", 0, "envFrom", 0, "x"), {}),
        ("Service", ("spec", "ports", 0, "port"), "7447"),  # string for an integer
    ],
)
def test_strict_schemas_refuse_broken_manifests(
    kind: str, path: tuple[str | int, ...], value: Any
) -> None:
    # The validation above is only worth something if mistakes like these fail it.
    doc = copy.deepcopy(next(d for d in rendered("deploy/k8s/base") if d["kind"] == kind))
    node: Any = doc
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    assert list(k8s_validator(doc).iter_errors(doc)), f"{kind} {path} was accepted"


def test_base_kustomization_lists_every_manifest() -> None:
    kustomization = yaml_docs(BASE / "kustomization.yaml")[0]
    listed = set(kustomization["resources"])
    assert listed == {p.name for p in BASE.glob("*.yaml")} - {"kustomization.yaml"}
    # `kubectl apply -f deploy/k8s/base/<file>` and `-k` send the same objects.
    plain = [d for name in sorted(listed) for d in yaml_docs(BASE / name)]
    assert by_kind_name(plain) == by_kind_name(rendered("deploy/k8s/base"))
    assert by_kind_name(rendered("deploy/k8s")) == by_kind_name(plain)


def test_no_secret_is_committed() -> None:
    for path in (REPO / "deploy/k8s").rglob("*.yaml"):
        for doc in yaml_docs(path):
            assert doc.get("kind") != "Secret", f"{path} holds a Secret"


def test_router_config_map_is_the_shipped_router_config() -> None:
    docs = by_kind_name(rendered("deploy/k8s/base"))
    router = docs[("Deployment", "dfd-router")]
    (container,) = router["spec"]["template"]["spec"]["containers"]
    config_path = Path(container["args"][container["args"].index("-c") + 1])
    mount = next(m for m in container["volumeMounts"] if Path(m["mountPath"]) == config_path.parent)
    volume = next(
        v for v in router["spec"]["template"]["spec"]["volumes"] if v["name"] == mount["name"]
    )
    data = docs[("ConfigMap", volume["configMap"]["name"])]["data"]
    assert data[config_path.name] == (REPO / "deploy/zenoh/router.json5").read_text()


@pytest.mark.parametrize("directory", K8S_DIRS)
def test_objects_reference_each_other_consistently(directory: str) -> None:
    docs = rendered(directory)
    objects = by_kind_name(docs)
    workloads = [d for d in docs if pod_spec(d) is not None]
    for doc in workloads:
        spec = pod_spec(doc)
        assert doc["spec"]["selector"]["matchLabels"].items() <= (
            doc["spec"]["template"]["metadata"]["labels"].items()
        )
        claims = {t["metadata"]["name"] for t in doc["spec"].get("volumeClaimTemplates", [])}
        volumes = {v["name"]: v for v in spec.get("volumes", [])}
        for c in spec["containers"]:
            container_env(c, docs)  # every envFrom ConfigMap exists
            for m in c.get("volumeMounts", []):
                assert m["name"] in volumes or m["name"] in claims, m["name"]
        for v in volumes.values():
            if "configMap" in v:
                assert ("ConfigMap", v["configMap"]["name"]) in objects
        if doc["kind"] == "StatefulSet":
            governing = objects[("Service", doc["spec"]["serviceName"])]
            assert governing["spec"].get("clusterIP") == "None"

    for svc in (d for d in docs if d["kind"] == "Service"):
        selector = svc["spec"]["selector"].items()
        targets = [
            w for w in workloads if selector <= w["spec"]["template"]["metadata"]["labels"].items()
        ]
        assert len(targets) == 1, f"Service {svc['metadata']['name']} selects {len(targets)}"
        ports = {
            p.get("name"): p["containerPort"]
            for c in pod_spec(targets[0])["containers"]
            for p in c.get("ports", [])
        }
        for port in svc["spec"]["ports"]:
            target = port.get("targetPort", port["port"])
            assert target in ports or target in ports.values(), (
                f"{svc['metadata']['name']}:{target}"
            )


def service_endpoint(docs: list[dict[str, Any]], name: str, proto: str) -> str:
    svc = by_kind_name(docs)[("Service", name)]
    (port,) = svc["spec"]["ports"]
    return f"{proto}/{name}:{port['port']}"


def test_base_learner_and_workers_are_clients_of_the_router() -> None:
    docs = rendered("deploy/k8s/base")
    router_endpoint = service_endpoint(docs, "dfd-router", "tcp")
    config = zenoh.Config.from_file(str(REPO / "deploy/zenoh/router.json5"))
    (listen,) = json.loads(config.get_json("listen/endpoints"))
    assert router_endpoint.rsplit(":", 1)[1] == listen.rsplit(":", 1)[1]
    envs = {k: container_env(c, docs) for k, (_, c) in dfd_containers(docs).items()}
    assert set(envs) == {"learner", "worker"}
    for env in envs.values():
        assert env["DFD_MODE"] == "client"
        assert env["DFD_CONNECT"] == router_endpoint
    assert envs["learner"]["DFD_RUN_ID"] == envs["worker"]["DFD_RUN_ID"]


def test_router_image_matches_the_compose_pin() -> None:
    docs = by_kind_name(rendered("deploy/k8s/base"))
    (container,) = docs[("Deployment", "dfd-router")]["spec"]["template"]["spec"]["containers"]
    assert container["image"] == compose()["services"]["router"]["image"]


@pytest.mark.parametrize("directory", K8S_DIRS)
def test_dfd_pods_match_the_image(directory: str) -> None:
    docs = rendered(directory)
    uid, _, gid = dockerfile()[-1].last("USER").args.partition(":")
    for workload, container in dfd_containers(docs).values():
        assert container["image"] == f"dfd:{pyproject()['project']['version']}"
        assert "command" not in container, "keep the image's ENTRYPOINT (tini)"
        security = pod_spec(workload)["securityContext"]
        assert security["runAsNonRoot"] is True
        assert str(security["runAsUser"]) == uid
        if gid:
            assert str(security["runAsGroup"]) == gid


@pytest.mark.parametrize("directory", K8S_DIRS)
def test_shm_holds_the_noise_table(directory: str) -> None:
    for workload, container in dfd_containers(rendered(directory)).values():
        mount = next(m for m in container["volumeMounts"] if m["mountPath"] == "/dev/shm")
        volume = next(v for v in pod_spec(workload)["volumes"] if v["name"] == mount["name"])
        assert volume["emptyDir"]["medium"] == "Memory"
        assert k8s_bytes(volume["emptyDir"]["sizeLimit"]) >= 2 * NOISE_TABLE_BYTES
        limit = container["resources"]["limits"]["memory"]
        # A memory-backed emptyDir is charged to the container's memory.
        assert k8s_bytes(limit) > k8s_bytes(volume["emptyDir"]["sizeLimit"])


@pytest.mark.parametrize("directory", K8S_DIRS)
def test_learner_run_directory_is_on_its_volume_claim(directory: str) -> None:
    docs = rendered(directory)
    workload, container = dfd_containers(docs)["learner"]
    assert workload["kind"] == "StatefulSet" and workload["spec"]["replicas"] == 1
    claims = {t["metadata"]["name"] for t in workload["spec"]["volumeClaimTemplates"]}
    run_dir = container_env(container, docs)["DFD_RUN_DIR"] + "/"
    assert any(
        m["name"] in claims and run_dir.startswith(m["mountPath"].rstrip("/") + "/")
        for m in container["volumeMounts"]
    )


def readme_secrets() -> dict[str, set[str]]:
    """The Secrets deploy/README.md tells how to create: name -> keys."""
    text = (REPO / "deploy/README.md").read_text().replace("\\\n", " ")
    out: dict[str, set[str]] = {}
    for line in text.splitlines():
        if "kubectl create secret generic" not in line:
            continue
        words = shlex.split(line[line.index("kubectl") :])
        name = words[4]
        keys = set()
        for w in words[5:]:
            if w.startswith("--from-file="):
                spec = w.split("=", 1)[1]
                key, sep, path = spec.partition("=")
                keys.add(key if sep else Path(spec).name)
        out[name] = keys
    return out


def test_secure_overlay_has_no_router_and_workers_reach_the_learner_over_tls() -> None:
    docs = rendered("deploy/k8s/secure")
    assert not [d for d in docs if "router" in d["metadata"]["name"]]
    learner_endpoint = service_endpoint(docs, "dfd-learner", "tls")
    envs = {k: container_env(c, docs) for k, (_, c) in dfd_containers(docs).items()}
    assert envs["worker"]["DFD_CONNECT"] == learner_endpoint
    assert "DFD_CONNECT" not in envs["learner"]
    proto, _, hostport = envs["learner"]["DFD_LISTEN"].partition("/")
    assert proto == "tls" and hostport.rsplit(":", 1)[1] == learner_endpoint.rsplit(":", 1)[1]


def test_secure_overlay_mounts_what_its_tls_configs_name() -> None:
    docs = rendered("deploy/k8s/secure")
    secrets = readme_secrets()
    paths = image_paths()
    for component, (workload, container) in dfd_containers(docs).items():
        env = container_env(container, docs)
        in_image = env["DFD_ZENOH_CONFIG"]
        prefix = next(p for p in paths if in_image.startswith(p))
        config_file = REPO / paths[prefix] / in_image[len(prefix) :]
        assert config_file.is_file(), f"{component}: {in_image} is not shipped in the image"
        tls = json.loads(zenoh.Config.from_file(str(config_file)).get_json("transport/link/tls"))
        files = [v for k, v in tls.items() if isinstance(v, str) and re.search("cert|key", k)]
        assert files, f"{config_file.name} names no certificate"
        volumes = {v["name"]: v for v in pod_spec(workload)["volumes"]}
        for f in files:
            mount = next(
                m
                for m in container["volumeMounts"]
                if f.startswith(m["mountPath"].rstrip("/") + "/")
            )
            secret = volumes[mount["name"]]["secret"]["secretName"]
            assert secret in secrets, f"deploy/README.md does not create Secret {secret}"
            assert Path(f).name in secrets[secret], f"Secret {secret} lacks {Path(f).name}"
            # The CA's private key stays off the pods.
            assert "ca.key" not in secrets[secret]


def test_learner_certificate_names_the_host_workers_connect_to() -> None:
    docs = rendered("deploy/k8s/secure")
    host = service_endpoint(docs, "dfd-learner", "tls").split("/", 1)[1].rsplit(":", 1)[0]
    text = (REPO / "deploy/README.md").read_text()
    gen = [
        line
        for line in text.splitlines()
        if "gen-certs.sh" in line and "DFD_TLS_EXTRA_SANS" in line
    ]
    # gen-certs.sh issues localhost, 127.0.0.1, learner and router; the cluster name is extra.
    assert any(f"DNS:{host}" in line for line in gen)


def test_no_leading_zero_numbers() -> None:
    # `0440` is 288 to Kubernetes (YAML 1.1) but 440 to YAML 1.2 readers: write decimals.
    pattern = re.compile(r"^[^#]*:\s+0\d+\s*(#.*)?$", re.MULTILINE)
    for path in [*(REPO / "deploy/k8s").rglob("*.yaml"), REPO / "docker-compose.yml"]:
        assert not pattern.search(path.read_text()), f"{path}: leading-zero number"
