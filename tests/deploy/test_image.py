"""The Dockerfile and its build context, read as text (no Docker engine runs in CI).

Checks what `docker build` and `docker run` would trip over: an unpinned or unsupported base
image, files the build copies that the repository lacks or .dockerignore drops, key material
that would land in the image, a root user, and an entrypoint that is not an installed program.
"""

from __future__ import annotations

import re

import pytest
from packaging.specifiers import SpecifierSet

from .support import (
    REPO,
    DockerIgnore,
    console_scripts,
    copies_of,
    dockerfile,
    dockerignore,
    env_of,
    exec_form,
    pyproject,
    tracked_files,
)

PYTHON_IMAGE = re.compile(r"^python:(\d+\.\d+\.\d+)-slim(?:-[a-z]+)?$")
# Files that must never be baked into the image, whatever directory they sit in.
SECRET_LIKE = re.compile(r"\.(pem|key|crt|p12|secret)$|credentials|password", re.IGNORECASE)


def test_base_image_is_a_pinned_slim_python_the_project_supports() -> None:
    requires = SpecifierSet(pyproject()["project"]["requires-python"])
    for stage in dockerfile():
        if stage.image in {s.name for s in dockerfile() if s.name}:
            continue
        m = PYTHON_IMAGE.match(stage.image)
        assert m, f"{stage.image!r} is not python:X.Y.Z-slim[-release]"
        assert m.group(1) in requires


def test_runs_as_an_unprivileged_numeric_user() -> None:
    final = dockerfile()[-1]
    user = final.last("USER")
    assert user is not None
    uid, _, gid = user.args.partition(":")
    # Numeric, so that Kubernetes' runAsNonRoot can verify it without /etc/passwd.
    assert uid.isdigit() and int(uid) > 0
    assert gid == "" or (gid.isdigit() and int(gid) > 0)
    # USER must come after every RUN that needs root (apt-get, pip, useradd).
    assert all(r.line < user.line for r in final.all("RUN"))


def test_entrypoint_and_command_run_an_installed_console_script() -> None:
    final = dockerfile()[-1]
    entrypoint = exec_form(final.last("ENTRYPOINT"))
    cmd = exec_form(final.last("CMD"))
    # The entrypoint is an init that execs its arguments; it must be installed in this stage.
    assert entrypoint[-1] == "--"
    init = entrypoint[0].rsplit("/", 1)[-1]
    assert any(re.search(rf"\binstall\b.*\b{init}\b", r.args) for r in final.all("RUN"))
    assert cmd[0] in console_scripts()


def test_build_copies_exist_and_survive_dockerignore() -> None:
    ignore = dockerignore()
    stages = dockerfile()
    for stage in stages:
        for cp in copies_of(stage):
            if cp.from_stage is not None:
                assert cp.from_stage in {s.name for s in stages}
                continue
            for source in cp.sources:
                path = REPO / source
                assert path.exists(), f"COPY {source} (line {cp.line}): no such file"
                assert not ignore.excludes(source.rstrip("/")), f"{source} is dockerignored"
                files = tracked_files(source) if path.is_dir() else [source]
                dropped = [f for f in files if ignore.excludes(f) and not SECRET_LIKE.search(f)]
                assert dropped == [], f"COPY {source}: .dockerignore drops {dropped}"
                kept = [f for f in files if SECRET_LIKE.search(f) and not ignore.excludes(f)]
                assert kept == [], f"COPY {source} would put {kept} into the image"


def test_pyproject_packages_are_all_copied_into_the_build() -> None:
    package_dirs = set(pyproject()["tool"]["setuptools"]["package-dir"].values())
    build = dockerfile()[0]
    copied = {s.rstrip("/") for cp in copies_of(build) for s in cp.sources}
    assert package_dirs <= copied
    readme = pyproject()["project"].get("readme")
    if readme:
        assert readme in copied


@pytest.mark.parametrize(
    "path",
    [
        "deploy/tls/ca.pem",
        "deploy/tls/out/worker-key.pem",
        "deploy/zenoh/learner.key",
        "deploy/zenoh/credentials.txt",
        "certs/router.crt",
        "runs/hopper-dfd/checkpoint/theta.npy",
        ".git/config",
    ],
)
def test_key_material_and_runs_stay_out_of_the_build_context(path: str) -> None:
    assert dockerignore().excludes(path)


def test_dockerignore_matcher_follows_docker_rules() -> None:
    # The matcher the two tests above rely on, against Docker's documented semantics.
    ig = DockerIgnore.parse("**/*.pem\n*.md\n!README.md\ndocs\nbuild/*.o\n")
    assert ig.excludes("a/b/c.pem") and ig.excludes("c.pem")
    assert ig.excludes("NOTES.md") and not ig.excludes("README.md")
    assert not ig.excludes("sub/NOTES.md")  # `*` does not cross a /
    assert ig.excludes("docs/x/y.txt")  # a matched directory drops its contents
    assert ig.excludes("build/a.o") and not ig.excludes("build/sub/a.o")


def test_exposed_port_is_the_learner_listen_port() -> None:
    final = dockerfile()[-1]
    listen = env_of(final)["DFD_LISTEN"]
    proto, _, hostport = listen.partition("/")
    host, _, port = hostport.rpartition(":")
    assert proto == "tcp" and host == "0.0.0.0"  # reachable from outside the container
    exposed = {w for e in final.all("EXPOSE") for w in e.args.split()}
    assert f"{port}/tcp" in exposed
