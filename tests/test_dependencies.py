"""Every package dfd's code imports is one pyproject.toml installs.

A module imported by the code but installed here only by accident (another project's dependency
on this machine) works in this suite and fails in a clean virtualenv: `dfd-learner sweep` once
imported `click`, which typer no longer requires. So the third-party imports of the package's
sources must resolve to distributions in the closure of what pyproject.toml declares for users
(its dependencies and every extra but `test`, with their own requirements, as installed here)."""

from __future__ import annotations

import ast
import importlib.metadata as md
import re
import sys
from pathlib import Path

from packaging.requirements import Requirement

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]


def _canon(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _package_dirs() -> list[Path]:
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())
    return [ROOT / d for d in cfg["tool"]["setuptools"]["package-dir"].values()]


TEST_EXTRA = "test"
"""The extra that installs the test tools (pytest, check-jsonschema, ...): not for the package."""


def declared_closure() -> set[str]:
    """Canonical names of the distributions pyproject.toml brings in for users: its dependencies
    and its extras but `test` (each by name, whatever its marker), then, recursively, what
    each of them requires (markers evaluated here, with the extras asked for)."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    todo = [Requirement(r) for r in project["dependencies"]]
    for extra, reqs in project.get("optional-dependencies", {}).items():
        if extra != TEST_EXTRA:
            todo += [Requirement(r) for r in reqs]
    seen: set[tuple[str, frozenset[str]]] = set()
    names: set[str] = {_canon(r.name) for r in todo}
    while todo:
        req = todo.pop()
        name = _canon(req.name)
        if name == "dfd":  # the project's own extras, listed above already
            continue
        key = (name, frozenset(req.extras))
        if key in seen:
            continue
        seen.add(key)
        names.add(name)
        try:
            requires = md.requires(req.name) or []
        except md.PackageNotFoundError:
            continue  # not installed here: a marker excluded it, or the import check reports it
        for spec in requires:
            sub = Requirement(spec)
            envs = [{"extra": e} for e in req.extras] or [{"extra": ""}]
            if sub.marker is None or any(sub.marker.evaluate(env) for env in envs):
                todo.append(sub)
    return names


def third_party_imports(source: str) -> set[str]:
    """Top-level names of the absolute imports in `source` that are neither stdlib nor dfd."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module.split(".")[0])
    return {m for m in found if m not in sys.stdlib_module_names and m != "dfd"}


def undeclared(imports: set[str], closure: set[str]) -> dict[str, list[str]]:
    """Imports no distribution of `closure` provides: name → the distributions that do here."""
    providers = md.packages_distributions()
    out = {}
    for name in sorted(imports):
        dists = providers.get(name, [])
        if not dists and _canon(name) in closure:
            continue  # declared with a marker that excludes this interpreter (tomli on 3.11+)
        if not any(_canon(d) in closure for d in dists):
            out[name] = dists
    return out


def test_every_import_of_the_package_is_installed_by_pyproject() -> None:
    closure = declared_closure()
    problems = {}
    for pkg in _package_dirs():
        for path in sorted(pkg.rglob("*.py")):
            missing = undeclared(third_party_imports(path.read_text()), closure)
            if missing:
                problems[str(path.relative_to(ROOT))] = missing
    assert not problems, f"imports pyproject.toml does not install: {problems}"


def test_the_check_finds_an_undeclared_import() -> None:
    closure = declared_closure()
    assert {"eclipse-zenoh", "numpy", "mujoco", "typer", "rliable"} <= closure
    assert "click" not in closure  # typer parses with its own copy; only test tools need click
    assert "pytest" not in closure
    source = "import click\nimport numpy as np\nfrom zenoh import Config\nimport json\n"
    assert third_party_imports(source) == {"click", "numpy", "zenoh"}
    assert undeclared(third_party_imports(source), closure) == {"click": ["click"]}
