"""Readers for the deployment files, shared by the offline deployment checks.

Nothing here builds or starts a container: the Dockerfile, .dockerignore, docker-compose.yml and
the Kubernetes manifests are parsed as text and checked against the Compose specification, the
Kubernetes API schemas, pyproject.toml and the CLIs they start (deploy/README.md).
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import json
import os
import re
import shlex
import shutil
import subprocess
from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jsonschema
import referencing
from ruamel.yaml import YAML

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

# ruamel.yaml comes with check-jsonschema (the test extras). YAML 1.2, safe types only: write
# numbers in manifests in decimal (1.1 and 1.2 read a leading-zero octal differently).
_YAML = YAML(typ="safe", pure=True)

REPO = Path(__file__).resolve().parents[2]
SCHEMAS = Path(__file__).resolve().parent / "schemas"
K8S_SCHEMA_DIR = SCHEMAS / "kubernetes" / "v1.33.0-local-strict"
K8S_DIRS = ("deploy/k8s", "deploy/k8s/base", "deploy/k8s/secure")


# --------------------------------------------------------------------------- pyproject


def pyproject() -> dict[str, Any]:
    return tomllib.loads((REPO / "pyproject.toml").read_text())


def console_scripts() -> dict[str, str]:
    """[project.scripts]: console script name -> "module:function"."""
    return dict(pyproject()["project"]["scripts"])


# --------------------------------------------------------------------------- Dockerfile


@dataclass(frozen=True)
class Instruction:
    keyword: str  # upper case
    args: str
    line: int


@dataclass
class Stage:
    image: str  # after ARG substitution
    name: str | None
    instructions: list[Instruction] = field(default_factory=list)

    def all(self, keyword: str) -> list[Instruction]:
        return [i for i in self.instructions if i.keyword == keyword]

    def last(self, keyword: str) -> Instruction | None:
        found = self.all(keyword)
        return found[-1] if found else None


def _logical_lines(text: str) -> Iterable[tuple[int, str]]:
    """Dockerfile lines with comments dropped and backslash continuations joined."""
    buf: list[str] = []
    start = 0
    for n, raw in enumerate(text.splitlines(), 1):
        stripped = raw.strip()
        if not buf:
            start = n
        if stripped.startswith("#"):
            continue
        if not stripped and not buf:
            continue
        if stripped.endswith("\\"):
            buf.append(stripped[:-1].strip())
            continue
        buf.append(stripped)
        yield start, " ".join(part for part in buf if part)
        buf = []
    if buf:
        yield start, " ".join(part for part in buf if part)


_VAR = re.compile(r"\$\{(\w+)\}|\$(\w+)")


def parse_dockerfile(text: str) -> list[Stage]:
    """Stages of a Dockerfile, ARGs declared before the first FROM substituted into FROM."""
    global_args: dict[str, str] = {}
    stages: list[Stage] = []
    for line, logical in _logical_lines(text):
        keyword, _, args = logical.partition(" ")
        keyword = keyword.upper()
        args = args.strip()
        if keyword == "ARG" and not stages:
            name, _, default = args.partition("=")
            global_args[name] = default
            continue
        if keyword == "FROM":
            words = [w for w in args.split() if not w.startswith("--platform")]
            image = _VAR.sub(lambda m: global_args.get(m.group(1) or m.group(2), ""), words[0])
            name = words[2] if len(words) >= 3 and words[1].upper() == "AS" else None
            stages.append(Stage(image=image, name=name))
            continue
        if not stages:
            raise ValueError(f"Dockerfile line {line}: {keyword} before the first FROM")
        stages[-1].instructions.append(Instruction(keyword, args, line))
    if not stages:
        raise ValueError("Dockerfile has no FROM")
    return stages


def dockerfile() -> list[Stage]:
    return parse_dockerfile((REPO / "Dockerfile").read_text())


def exec_form(ins: Instruction) -> list[str]:
    """The JSON (exec) form of CMD/ENTRYPOINT; the shell form is refused on purpose, since it
    puts /bin/sh between the container's stop signal and the process."""
    try:
        argv = json.loads(ins.args)
    except json.JSONDecodeError as e:
        raise AssertionError(f"line {ins.line}: {ins.keyword} is not in exec (JSON) form") from e
    if not (isinstance(argv, list) and argv and all(isinstance(a, str) for a in argv)):
        raise AssertionError(f"line {ins.line}: {ins.keyword} must be a non-empty string list")
    return argv


def env_of(stage: Stage) -> dict[str, str]:
    """ENV key=value pairs of a stage (the legacy `ENV key value` form too)."""
    env: dict[str, str] = {}
    for ins in stage.all("ENV"):
        words = shlex.split(ins.args)
        if words and "=" not in words[0]:
            env[words[0]] = " ".join(words[1:])
            continue
        for word in words:
            key, _, value = word.partition("=")
            env[key] = value
    return env


@dataclass(frozen=True)
class Copy:
    sources: tuple[str, ...]
    dest: str
    from_stage: str | None
    line: int


def copies_of(stage: Stage) -> list[Copy]:
    out = []
    for ins in stage.all("COPY") + stage.all("ADD"):
        words = shlex.split(ins.args)
        flags = [w for w in words if w.startswith("--")]
        paths = [w for w in words if not w.startswith("--")]
        from_stage = next((f.split("=", 1)[1] for f in flags if f.startswith("--from=")), None)
        out.append(Copy(tuple(paths[:-1]), paths[-1], from_stage, ins.line))
    return out


# --------------------------------------------------------------------------- .dockerignore


def _glob_to_regex(pattern: str) -> re.Pattern[str]:
    """Docker's .dockerignore syntax: Go filepath.Match plus `**` for any number of dirs."""
    out = []
    i = 0
    while i < len(pattern):
        c = pattern[i]
        if pattern.startswith("**", i):
            i += 2
            if pattern.startswith("/", i):
                i += 1
                out.append("(?:.*/)?")
            else:
                out.append(".*")
            continue
        if c == "*":
            out.append("[^/]*")
        elif c == "?":
            out.append("[^/]")
        elif c == "[":
            end = pattern.find("]", i + 1)
            if end < 0:
                raise ValueError(f"unterminated [ in .dockerignore pattern {pattern!r}")
            body = pattern[i + 1 : end]
            if body[:1] in ("^", "!"):
                body = "^" + body[1:]
            out.append(f"[{body}]")
            i = end
        elif c == "\\" and i + 1 < len(pattern):
            i += 1
            out.append(re.escape(pattern[i]))
        else:
            out.append(re.escape(c))
        i += 1
    return re.compile("".join(out))


@dataclass(frozen=True)
class DockerIgnore:
    rules: tuple[tuple[bool, re.Pattern[str]], ...]  # (is_exception, pattern)

    @classmethod
    def parse(cls, text: str) -> DockerIgnore:
        rules = []
        for raw in text.splitlines():
            line = raw.strip()
            if not line or line.startswith("#"):
                continue
            negate = line.startswith("!")
            line = line[1:].strip() if negate else line
            line = str(Path("/" + line)).lstrip("/") or "."  # Docker cleans each pattern
            rules.append((negate, _glob_to_regex(line)))
        return cls(tuple(rules))

    def excludes(self, path: str) -> bool:
        """Whether `path` (relative to the context) is left out: the last rule that matches the
        path or one of its parent directories decides."""
        parts = Path(path).parts
        candidates = ["/".join(parts[: k + 1]) for k in range(len(parts))]
        excluded = False
        for negate, rx in self.rules:
            if any(rx.fullmatch(c) for c in candidates):
                excluded = not negate
        return excluded


def dockerignore() -> DockerIgnore:
    return DockerIgnore.parse((REPO / ".dockerignore").read_text())


def tracked_files(under: str) -> list[str]:
    """Files git tracks under a repository path (the ones a fresh clone builds from)."""
    out = subprocess.run(
        ["git", "ls-files", "-z", "--", under],
        cwd=REPO,
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    return [p for p in out.split("\0") if p]


# --------------------------------------------------------------------------- Compose


def compose() -> dict[str, Any]:
    return _YAML.load((REPO / "docker-compose.yml").read_text())


_INTERP = re.compile(r"\$(?:\$|\{(\w+)(?:(:?[-?+])((?:[^{}]|\{[^{}]*\})*))?\}|(\w+))")


def interpolate(value: str, env: Mapping[str, str] | None = None) -> str:
    """Compose variable interpolation (${VAR}, ${VAR:-default}, ${VAR-default}, $VAR, $$) as
    `docker compose` does it with `env` as the shell environment (empty by default)."""
    env = env or {}

    def sub(m: re.Match[str]) -> str:
        if m.group(0) == "$$":
            return "$"
        name = m.group(1) or m.group(4)
        op, arg = m.group(2), m.group(3) or ""
        current = env.get(name)
        if op in (":-", "-"):
            unset = current is None or (op == ":-" and current == "")
            return interpolate(arg, env) if unset else current
        if op in (":?", "?"):
            if current is None or (op == ":?" and current == ""):
                raise ValueError(f"compose variable {name} is required: {arg}")
            return current
        if op in (":+", "+"):
            return interpolate(arg, env) if current else ""
        return current or ""

    return _INTERP.sub(sub, value)


def service_env(service: Mapping[str, Any]) -> dict[str, str | None]:
    """A service's environment as a dict (None = passed through from the shell when set)."""
    env = service.get("environment") or {}
    if isinstance(env, list):
        pairs = (item.partition("=") for item in env)
        return {k: (v if sep else None) for k, sep, v in pairs}
    return {k: (None if v is None else str(v)) for k, v in env.items()}


_COMPOSE_SIZE = re.compile(r"^(\d+(?:\.\d+)?)\s*([kmgtp]?)b?$", re.IGNORECASE)
_K8S_QUANTITY = re.compile(r"^(\d+(?:\.\d+)?)(Ki|Mi|Gi|Ti|Pi|k|M|G|T|P)?$")


def compose_bytes(value: str | int) -> int:
    """A Compose byte value ("1gb", "512m", 1073741824): units are powers of 1024."""
    if isinstance(value, int):
        return value
    m = _COMPOSE_SIZE.match(value.strip())
    if not m:
        raise ValueError(f"not a Compose byte value: {value!r}")
    power = "kmgtp".find(m.group(2).lower()) + 1 if m.group(2) else 0
    return int(float(m.group(1)) * 1024**power)


def k8s_bytes(value: str | int) -> int:
    """A Kubernetes quantity in bytes ("1Gi" = 2**30, "1G" = 10**9)."""
    if isinstance(value, int):
        return value
    m = _K8S_QUANTITY.match(value.strip())
    if not m:
        raise ValueError(f"not a Kubernetes byte quantity: {value!r}")
    unit = m.group(2) or ""
    if unit.endswith("i"):
        factor = 1024 ** ("KMGTP".index(unit[0]) + 1)
    else:
        factor = 1000 ** ("kMGTP".index(unit) + 1) if unit else 1
    return int(float(m.group(1)) * factor)


# --------------------------------------------------------------------------- Kubernetes


def yaml_docs(path: Path) -> list[dict[str, Any]]:
    return [d for d in _YAML.load_all(path.read_text()) if d is not None]


def kubectl() -> str:
    exe = shutil.which("kubectl")
    if exe is None:
        raise AssertionError(
            "kubectl (with its built-in kustomize) is needed to render deploy/k8s overlays; "
            "it ships with this project's CI machine image"
        )
    return exe


def kustomize(directory: str) -> list[dict[str, Any]]:
    """`kubectl kustomize DIR`: the manifests `kubectl apply -k DIR` would send (offline)."""
    return [d for d in _YAML.load_all(_kustomize_output(directory)) if d is not None]


@functools.cache
def _kustomize_output(directory: str) -> str:
    done = subprocess.run(
        [kubectl(), "kustomize", str(REPO / directory)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    if done.returncode != 0:
        raise AssertionError(f"kubectl kustomize {directory} failed:\n{done.stderr}")
    return done.stdout


def k8s_schema_file(doc: Mapping[str, Any]) -> Path:
    """The vendored schema for a manifest's apiVersion and kind (kubernetes-json-schema naming:
    `<kind>-<group>-<version>.json`, the group without its domain, core types `<kind>-v1`)."""
    api_version, kind = doc["apiVersion"], doc["kind"]
    group_version = re.sub(r"^([^./]*)(?:\.[^/]*)?/", r"\1-", api_version)
    path = K8S_SCHEMA_DIR / f"{kind.lower()}-{group_version}.json"
    if not path.exists():
        raise AssertionError(
            f"no vendored schema for {api_version} {kind}: copy {path.name} from the same "
            f"kubernetes-json-schema release into {K8S_SCHEMA_DIR} (tests/deploy/schemas/README.md)"
        )
    return path


def k8s_validator(doc: Mapping[str, Any]) -> jsonschema.protocols.Validator:
    schema = json.loads(k8s_schema_file(doc).read_text())
    definitions = json.loads((K8S_SCHEMA_DIR / "_definitions.json").read_text())
    registry = referencing.Registry().with_resources(
        [
            (schema["$id"], referencing.Resource.from_contents(schema)),
            (definitions["$id"], referencing.Resource.from_contents(definitions)),
        ]
    )
    return jsonschema.Draft202012Validator(schema, registry=registry)


def sha256_sums(directory: Path) -> dict[str, str]:
    """SHA256SUMS in `sha256sum` format: file name -> recorded digest."""
    sums = {}
    for line in (directory / "SHA256SUMS").read_text().splitlines():
        if line.strip():
            digest, name = line.split(maxsplit=1)
            sums[name.lstrip("*")] = digest
    return sums


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def pod_spec(doc: Mapping[str, Any]) -> dict[str, Any] | None:
    if doc["kind"] in ("Deployment", "StatefulSet", "DaemonSet", "ReplicaSet", "Job"):
        return doc["spec"]["template"]["spec"]
    return None


def by_kind_name(docs: Iterable[Mapping[str, Any]]) -> dict[tuple[str, str], dict[str, Any]]:
    return {(d["kind"], d["metadata"]["name"]): dict(d) for d in docs}


def container_env(
    container: Mapping[str, Any], docs: Iterable[Mapping[str, Any]]
) -> dict[str, str | None]:
    """Environment a container gets: its ConfigMaps (envFrom) overlaid by its own env."""
    objects = by_kind_name(docs)
    env: dict[str, str | None] = {}
    for source in container.get("envFrom", []):
        ref = source.get("configMapRef")
        if ref is None:
            raise AssertionError(f"envFrom other than configMapRef in {container['name']}")
        cm = objects.get(("ConfigMap", ref["name"]))
        if cm is None:
            raise AssertionError(f"container {container['name']}: no ConfigMap {ref['name']}")
        env.update({k: str(v) for k, v in (cm.get("data") or {}).items()})
    for item in container.get("env", []):
        env[item["name"]] = item.get("value")
    return env


# --------------------------------------------------------------------------- the CLIs
# Typer builds click-style command objects (its own fork of click since 0.22, click itself
# before): only their common attributes are used, so either kind works.


def cli_command(script: str) -> Any:
    """The command object behind a console script: typer.main.get_command of the typer app
    `app` in the script's module."""
    import typer

    module_name = console_scripts()[script].split(":", 1)[0]
    module = importlib.import_module(module_name)
    app = getattr(module, "app", None)
    if not isinstance(app, typer.Typer):
        raise AssertionError(f"{module_name}.app is not a typer.Typer (console script {script})")
    return typer.main.get_command(app)


def _is_group(cmd: Any) -> bool:
    return hasattr(cmd, "commands") and hasattr(cmd, "get_command")


def _context(cmd: Any, parent: Any = None) -> Any:
    return cmd.context_class(cmd, info_name=cmd.name, parent=parent)


@dataclass(frozen=True)
class ResolvedCommand:
    script: str
    path: tuple[str, ...]  # subcommand names after the script
    chain: tuple[Any, ...]  # the command objects from the script down to the one that runs
    params: tuple[Any, ...]  # of the command and of every group above it
    auto_prefixes: tuple[str | None, ...]  # auto_envvar_prefix in force for each param

    @property
    def command(self) -> Any:
        return self.chain[-1]


def resolve_argv(argv: list[str]) -> ResolvedCommand:
    """What `argv` (a container's command line) runs: the console script and its subcommands.
    Only leading subcommand names are followed; options after them are left to the CLI."""
    script, rest = argv[0], list(argv[1:])
    if script not in console_scripts():
        raise AssertionError(f"{script!r} is not a console script of pyproject [project.scripts]")
    cmd = cli_command(script)
    prefix = (cmd.context_settings or {}).get("auto_envvar_prefix")
    chain = [cmd]
    params = list(cmd.params)
    prefixes: list[str | None] = [prefix] * len(cmd.params)
    path: list[str] = []
    while _is_group(cmd) and rest and not rest[0].startswith("-"):
        name = rest.pop(0)
        sub = cmd.get_command(_context(cmd), name)
        if sub is None:
            raise AssertionError(f"{script} has no subcommand {' '.join([*path, name])!r}")
        path.append(name)
        prefix = (sub.context_settings or {}).get("auto_envvar_prefix") or (
            f"{prefix}_{name.replace('-', '_').upper()}" if prefix else None
        )
        cmd = sub
        chain.append(sub)
        params += list(sub.params)
        prefixes += [prefix] * len(sub.params)
    if _is_group(cmd) and not cmd.invoke_without_command:
        raise AssertionError(f"{' '.join(argv)!r} names a command group, not a command")
    takes_arguments = any(p.param_type_name == "argument" for p in cmd.params)
    if rest and not rest[0].startswith("-") and not takes_arguments:
        shown = " ".join([script, *path])
        raise AssertionError(
            f"{' '.join(argv)!r}: {shown} takes no argument {rest[0]!r}"
            " (it is a single command, not a group with subcommands)"
        )
    return ResolvedCommand(script, tuple(path), tuple(chain), tuple(params), tuple(prefixes))


def envvars(resolved: ResolvedCommand) -> dict[str, Any]:
    """Environment variable name -> the parameter it sets, as the CLI resolves them."""
    out: dict[str, Any] = {}
    for param, prefix in zip(resolved.params, resolved.auto_prefixes, strict=True):
        names = param.envvar
        if names is None and prefix and param.param_type_name == "option" and param.name:
            if param.allow_from_autoenv:
                names = f"{prefix}_{param.name.upper()}"
        if isinstance(names, str):
            names = [names]
        for name in names or []:
            out[name] = param
    return out


@contextmanager
def environment(env: Mapping[str, str]) -> Iterator[None]:
    """os.environ holding exactly `env` for DFD_* names (others kept), restored afterwards."""
    saved = dict(os.environ)
    try:
        for key in [k for k in os.environ if k.startswith("DFD_")]:
            del os.environ[key]
        os.environ.update(env)
        yield
    finally:
        os.environ.clear()
        os.environ.update(saved)


def parse_env(resolved: ResolvedCommand, env: Mapping[str, str]) -> dict[str, Any]:
    """Parse the command line with `env` as the environment, as the CLI does at start-up (type
    conversion and parameter callbacks), without running the command: parameter name -> value.
    A value the CLI refuses raises its usage error."""
    params: dict[str, Any] = {}
    with environment(env):
        parent = None
        names = [resolved.script, *resolved.path]
        for k, cmd in enumerate(resolved.chain):
            args = [names[k + 1]] if k + 1 < len(names) else []
            ctx = cmd.make_context(names[k], args, parent=parent)
            params.update(ctx.params)
            parent = ctx
    return params


def image_paths() -> dict[str, str]:
    """Container directory -> repository directory for the image's `COPY <repo dir>/ <dir>/`."""
    final = dockerfile()[-1]
    out = {}
    for cp in copies_of(final):
        if cp.from_stage is None and len(cp.sources) == 1 and cp.sources[0].endswith("/"):
            out[cp.dest.rstrip("/") + "/"] = cp.sources[0]
    return out
