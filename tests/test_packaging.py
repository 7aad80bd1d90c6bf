"""Packaging and layering: the dfd namespace, and protocol/ as the only shared code."""

from __future__ import annotations

import ast
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _imports(folder: Path) -> set[str]:
    names: set[str] = set()
    for path in folder.glob("*.py"):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module:
                names.add(node.module)
    return names


@pytest.mark.parametrize(("pkg", "other"), [("learner", "worker"), ("worker", "learner")])
def test_learner_and_worker_never_import_each_other(pkg: str, other: str) -> None:
    imported = _imports(ROOT / pkg)
    bad = sorted(n for n in imported if n == f"dfd.{other}" or n.startswith(f"dfd.{other}."))
    assert not bad, f"{pkg}/ imports {bad}"


def test_protocol_imports_neither_side() -> None:
    imported = _imports(ROOT / "protocol")
    assert not [n for n in imported if n.startswith(("dfd.learner", "dfd.worker"))]


PURE = ["estimators", "batcher", "optim", "state"]


@pytest.mark.parametrize("module", PURE)
def test_learner_math_is_pure(module: str) -> None:
    imported = _imports_of_file(ROOT / "learner" / f"{module}.py")
    forbidden = {"zenoh", "msgpack", "time", "logging", "datetime"}
    assert not {n.split(".")[0] for n in imported} & forbidden


def _imports_of_file(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
    return out


def test_installed_namespace_from_any_directory(tmp_path: Path) -> None:
    code = (
        "import importlib.util as u, dfd.protocol, dfd.learner, dfd.worker;"
        "assert u.find_spec('learner') is None or 'dfd' in (u.find_spec('learner').origin or '');"
        "print(dfd.protocol.__name__)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "dfd.protocol"
    bare = subprocess.run(
        [sys.executable, "-c", "import learner"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bare.returncode != 0 and "No module named 'learner'" in bare.stderr


def test_console_scripts_installed() -> None:
    for name in ("dfd-learner", "dfd-worker"):
        assert shutil.which(name), f"{name} is not on PATH"


def test_ruff_clean() -> None:
    ruff = shutil.which("ruff")
    if ruff is None:
        pytest.skip("ruff is not installed (it is in the test extras)")
    out = subprocess.run(
        [ruff, "check", "--no-cache", str(ROOT)], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stdout + out.stderr
