"""Imports flow one way: the core (``service``) imports no shell; shells do not import each other's internals.

Layers, inner to outer: ``service`` (the domain core: numerics, analysis, reports, storage, use cases) <-
``workers`` (Celery tasks, the embedded pool) <- ``api`` (Flask) and ``cli`` (click) <- ``bench`` and ``tests``.
A module may import its own layer and inner ones only. The rule is read from the source with :mod:`ast`
(every ``import`` and ``from ... import``, at any depth, including imports inside functions).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("service", "workers", "api", "cli", "bench", "tests", "migrations")
FORBIDDEN = {
    "service": {"workers", "api", "cli", "bench", "tests"},
    "workers": {"api", "cli", "bench", "tests"},
    "api": {"cli", "bench", "tests"},
    "cli": {"bench", "tests"},
    "migrations": {"workers", "api", "cli", "bench", "tests"},
    "bench": {"tests"},
}


def imported_packages(path: Path) -> set[tuple[str, int]]:
    """(top-level package, line) of every absolute import of a project package in ``path``."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        for name in names:
            top = name.split(".")[0]
            if top in PACKAGES:
                found.add((top, node.lineno))
    return found


def violations(package: str) -> list[str]:
    out = []
    for path in sorted((REPO / package).rglob("*.py")):
        for top, line in sorted(imported_packages(path)):
            if top in FORBIDDEN[package]:
                out.append(f"{path.relative_to(REPO)}:{line} imports {top}")
    return out


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_imports_flow_one_way(package):
    assert not violations(package), "\n".join(violations(package))


def test_the_rule_sees_a_forbidden_import(tmp_path):
    bad = tmp_path / "x.py"
    bad.write_text("def f():\n    from workers.dispatch import submit_meshes\n    import api.state\n")
    assert {top for top, _ in imported_packages(bad)} == {"workers", "api"}
