"""Imports flow one way: the core (``service``) imports no shell; shells do not import each other's internals.

Layers, inner to outer: ``service`` (the domain core: numerics, analysis, reports, storage, use cases) <-
``workers`` (Celery tasks, the embedded pool) <- ``api`` (Flask), ``cli`` (click) and ``scalescope`` (the library
face: numpy in, numpy out, and the REST client the CLI's remote commands use) <- ``bench`` and ``tests``.
A module may import its own layer and inner ones only. The rule is read from the source with :mod:`ast`
(every ``import`` and ``from ... import``, at any depth, including imports inside functions).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PACKAGES = ("service", "workers", "api", "cli", "bench", "tests", "migrations", "scalescope")
FORBIDDEN = {
    "service": {"workers", "api", "cli", "bench", "tests", "scalescope"},
    "workers": {"api", "cli", "bench", "tests", "scalescope"},
    "api": {"cli", "bench", "tests", "scalescope"},
    "cli": {"bench", "tests"},  # the remote commands are built on scalescope.Client
    "migrations": {"workers", "api", "cli", "bench", "tests", "scalescope"},
    "scalescope": {"workers", "api", "cli", "bench", "tests"},
    "bench": {"tests"},
}
# The installed wheel's entry points: they start a shell after scalescope made the core names importable.
ENTRY_POINTS = {"scalescope/__main__.py": {"cli"}, "scalescope/wsgi.py": {"api"}}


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
        allowed = ENTRY_POINTS.get(path.relative_to(REPO).as_posix(), set())
        for top, line in sorted(imported_packages(path)):
            if top in FORBIDDEN[package] - allowed:
                out.append(f"{path.relative_to(REPO)}:{line} imports {top}")
    return out


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_imports_flow_one_way(package):
    assert not violations(package), "\n".join(violations(package))


def test_the_rule_sees_a_forbidden_import(tmp_path):
    bad = tmp_path / "x.py"
    bad.write_text("def f():\n    from workers.dispatch import submit_meshes\n    import api.state\n")
    assert {top for top, _ in imported_packages(bad)} == {"workers", "api"}


# The repository (service/storage/repository.py) is the only database code: the shells hold sessions (the unit of
# work of a request or a command) but build no statements and query through no session method of their own.
SHELLS = ("api", "cli", "workers", "scalescope")
ALLOWED_SQLALCHEMY = {"sqlalchemy.orm": {"Session", "sessionmaker"}, "sqlalchemy.exc": None}  # None: any name
SESSION_QUERIES = {"execute", "scalar", "scalars", "get", "add", "add_all", "delete", "merge", "query"}
# Files allowed to keep queries of their own while they move into the repository (none now; the test below fails
# when a listed file is clean, so the list cannot go stale).
DATABASE_EXEMPT: set[str] = set()


def database_code(path: Path) -> list[str]:
    """``line: what`` for every SQLAlchemy statement import and every query through a ``session`` in ``path``."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out += [f"{node.lineno}: import {a.name}" for a in node.names if a.name.split(".")[0] == "sqlalchemy"]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").split(".")[0] == "sqlalchemy":
            allowed = ALLOWED_SQLALCHEMY.get(node.module, set())
            out += [f"{node.lineno}: from {node.module} import {a.name}" for a in node.names
                    if allowed is not None and a.name not in allowed]
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr in SESSION_QUERIES
              and isinstance(node.func.value, ast.Name) and node.func.value.id == "session"):
            out.append(f"{node.lineno}: session.{node.func.attr}(...)")
    return out


def shell_files() -> list[Path]:
    return [p for shell in SHELLS for p in sorted((REPO / shell).rglob("*.py"))]


def test_the_repository_is_the_only_database_code():
    found = [f"{p.relative_to(REPO)}:{what}" for p in shell_files()
             if p.relative_to(REPO).as_posix() not in DATABASE_EXEMPT for what in database_code(p)]
    assert not found, "move these queries into service/storage/repository.py:\n" + "\n".join(found)


def test_database_exemptions_are_still_needed():
    assert all(database_code(REPO / name) for name in DATABASE_EXEMPT), "an exempt file is clean: drop it"


def test_the_database_rule_sees_queries(tmp_path):
    bad = tmp_path / "x.py"
    bad.write_text("from sqlalchemy import select, func\nfrom sqlalchemy.orm import Session, aliased\n"
                   "from sqlalchemy.exc import IntegrityError\nimport sqlalchemy.sql\n"
                   "def f(session):\n    session.flush()\n    return session.scalar(select(func.count()))\n")
    assert [line.split(": ", 1)[1] for line in database_code(bad)] == [
        "from sqlalchemy import select", "from sqlalchemy import func", "from sqlalchemy.orm import aliased",
        "import sqlalchemy.sql", "session.scalar(...)"]
