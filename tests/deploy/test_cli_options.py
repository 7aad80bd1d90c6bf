"""The deployment files against the CLIs they start.

Every command line a container runs (Dockerfile CMD, compose `command`, Kubernetes `args`) must
name a console script of pyproject's [project.scripts] and a command it has; every DFD_*
variable handed to a container must be an option of that command (the `envvar` of a parameter of
the typer app, read by introspection), and the container's whole DFD_* environment must parse as
the CLI parses it at start-up. A misspelt or removed option would otherwise be ignored silently,
and a value the CLI refuses would only show when the container starts.
"""

from __future__ import annotations

from typing import Any

import pytest

from .support import (
    K8S_DIRS,
    REPO,
    ResolvedCommand,
    compose,
    console_scripts,
    container_env,
    dockerfile,
    env_of,
    envvars,
    exec_form,
    image_paths,
    interpolate,
    kustomize,
    parse_env,
    pod_spec,
    resolve_argv,
    service_env,
)

SOURCES = ("docker-compose.yml", *K8S_DIRS)


def image_cmd() -> list[str]:
    return exec_form(dockerfile()[-1].last("CMD"))


def image_env() -> dict[str, str]:
    return {k: v for k, v in env_of(dockerfile()[-1]).items() if k.startswith("DFD_")}


def launches(source: str) -> list[tuple[str, list[str], dict[str, str | None]]]:
    """(where, argv, DFD_* variables it sets) for every dfd process `source` starts."""
    out = []
    if source == "docker-compose.yml":
        for name, service in compose()["services"].items():
            if service["image"].split(":")[0] != "dfd":
                continue
            env = {
                k: (None if v is None else interpolate(v))
                for k, v in service_env(service).items()
                if k.startswith("DFD_")
            }
            out.append((f"{source}:{name}", service.get("command", image_cmd()), env))
        return out
    docs = kustomize(source)
    for doc in docs:
        spec = pod_spec(doc)
        for c in spec["containers"] if spec else []:
            if c["image"].split(":")[0] != "dfd":
                continue
            env = {k: v for k, v in container_env(c, docs).items() if k.startswith("DFD_")}
            out.append((f"{source}:{doc['metadata']['name']}", c.get("args", image_cmd()), env))
    return out


def parsed(where: str, resolved: ResolvedCommand, env: dict[str, str]) -> dict[str, Any]:
    """The CLI's parameter values for `env`; AssertionError with the CLI's message if refused."""
    for value in env.values():
        # A file the image ships (a Zenoh config) must exist in the repository.
        for in_image, in_repo in image_paths().items():
            if value.startswith(in_image):
                shipped = REPO / in_repo / value[len(in_image) :]
                assert shipped.is_file(), f"{where}: {value} is not in {in_repo}"
    try:
        return parse_env(resolved, env)
    except Exception as e:
        if not hasattr(e, "format_message"):
            raise
        message = e.format_message()
        raise AssertionError(f"{where}: {resolved.script} refuses {env}: {message}") from None


def effective_env(resolved: ResolvedCommand, env: dict[str, str | None]) -> dict[str, str]:
    """What the process sees: the image's ENV under the container's own variables; unset
    pass-through variables (None) left to the CLI's defaults."""
    accepted = envvars(resolved)
    merged = {**image_env(), **env}
    return {k: v for k, v in merged.items() if v is not None and k in accepted}


# the command each console script runs in a container (dfd-learner is a group: `serve`)
RUNS = {"dfd-learner": ["dfd-learner", "serve"], "dfd-worker": ["dfd-worker"]}


def test_console_scripts_are_typer_apps() -> None:
    assert set(console_scripts()) == set(RUNS)
    for script in console_scripts():
        resolve_argv(RUNS[script])


def test_image_command_is_a_console_script() -> None:
    resolve_argv(image_cmd())


@pytest.mark.parametrize("source", SOURCES)
def test_container_options_are_cli_options(source: str) -> None:
    started = launches(source)
    assert {argv[0] for _, argv, _ in started} == set(console_scripts())
    for where, argv, env in started:
        resolved = resolve_argv(argv)
        unknown = sorted(set(env) - set(envvars(resolved)))
        assert unknown == [], f"{where}: {' '.join(argv)} has no option for {unknown}"
        parsed(where, resolved, effective_env(resolved, env))


def test_image_environment_is_understood_by_a_cli() -> None:
    resolved = [resolve_argv(RUNS[s]) for s in console_scripts()]
    for name, value in image_env().items():
        takers = [r for r in resolved if name in envvars(r)]
        assert takers, f"Dockerfile ENV {name}: no CLI has this option"
        for r in takers:
            parsed("Dockerfile", r, {name: value})


@pytest.mark.parametrize("source", SOURCES)
def test_restarted_learner_resumes(source: str) -> None:
    learners = [(w, a, e) for w, a, e in launches(source) if a[0] == "dfd-learner"]
    assert learners
    for where, argv, env in learners:
        resolved = resolve_argv(argv)
        assert env.get("DFD_RESUME"), f"{where}: the learner does not resume from its checkpoint"
        values = parsed(where, resolved, effective_env(resolved, env))
        resume = values[envvars(resolved)["DFD_RESUME"].name]
        assert resume in (True, "auto"), f"{where}: DFD_RESUME={env['DFD_RESUME']!r} -> {resume!r}"
