"""Imports flow one way: the core (``service``) imports no shell; shells do not import each other's internals.

Layers, inner to outer: ``service`` (the domain core: numerics, analysis, reports, storage, use cases) <-
``workers`` (Celery tasks, the embedded pool) <- ``api`` (Flask), ``cli`` (click) and ``scalescope`` (the library
face: numpy in, numpy out, and the REST client the CLI's remote commands use) <- ``bench`` and ``tests``.
A module may import its own layer and inner ones only. The rule is read from the source with :mod:`ast`
(every ``import`` and ``from ... import``, at any depth, including imports inside functions).
"""

from __future__ import annotations

import ast
import functools
import json
import os
import re
import shutil
import subprocess
import sys
import tomllib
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
    for node in ast.walk(parsed(path)):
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
    for node in ast.walk(parsed(path)):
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


# ---- Structure limits (issue 26). The numbers live here, once; docs/ARCHITECTURE.md points to this file. ----
# Each check has an allowlist holding exactly the violations the code still has: the test fails on a violation that
# is not listed AND on a listed entry that no longer violates (so the lists only shrink; delete an entry when its
# module is split or its function cut down).
MAX_MODULE_LINES = 600
MAX_FUNCTION_LINES = 100
# The complexity limit (C901, mccabe) is ruff's own setting, stated once in pyproject.toml ([tool.ruff.lint.mccabe]
# max-complexity); `ruff check .` enforces it and test_complexity_allowlist_is_exact keeps its noqa list exact.
GRAPH_PACKAGES = ("service", "workers", "api", "cli", "scalescope", "bench")
# Folders whose modules the size rules skip (tests and migrations are exempt; the rest are not project code).
NOT_PROJECT = {"tests", "migrations", ".venv", "build", "dist", "demo", "node_modules", "__pycache__"}

KNOWN_CYCLES: set[tuple[str, ...]] = set()
KNOWN_LONG_MODULES: set[str] = set()
KNOWN_LONG_FUNCTIONS: set[str] = set()
# A function here carries `# noqa: C901  (reason)` on its def line so that `ruff check .` passes: compiled kernels
# only (a numba kernel cannot call helpers freely), each with its reason.
KNOWN_COMPLEX_FUNCTIONS: set[str] = set()


@functools.cache
def parsed(path: Path) -> ast.Module:
    return ast.parse(path.read_text(), filename=str(path))


def assert_exact(found: set, known: set, what: str, fix: str) -> None:
    new, gone = sorted(found - known), sorted(known - found)
    message = []
    if new:
        message.append(f"new {what} ({fix}):\n  " + "\n  ".join(map(str, new)))
    if gone:
        message.append(f"allowlisted {what} no longer there (delete them from the allowlist in {__name__}):\n  "
                       + "\n  ".join(map(str, gone)))
    assert not message, "\n".join(message)


def project_files(root: Path = REPO) -> list[Path]:
    """Every Python file of the project outside tests and migrations."""
    out = []
    for folder, subfolders, names in os.walk(root):
        subfolders[:] = [d for d in subfolders
                         if d not in NOT_PROJECT and not d.startswith(".") and not d.endswith(".egg-info")]
        out += [Path(folder) / name for name in names if name.endswith(".py")]
    return sorted(out)


def module_names(root: Path = REPO, packages=GRAPH_PACKAGES) -> dict[str, Path]:
    """Dotted name -> file of every module of ``packages`` (a package is its ``__init__.py``)."""
    out = {}
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def module_imports(path: Path, name: str, modules: dict[str, Path]) -> set[str]:
    """The project modules ``path`` (module ``name``) imports, at any depth: inside functions and under
    ``if TYPE_CHECKING:`` too. ``from a import b`` is an import of the module ``a.b`` when there is one, else of ``a``;
    relative imports are resolved."""
    found = set()
    for node in ast.walk(parsed(path)):
        if isinstance(node, ast.Import):
            targets = [[alias.name] for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            module = node.module
            if node.level:
                base = name.split(".")[: None if path.name == "__init__.py" else -1]
                base = base[: len(base) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            targets = [[f"{module}.{alias.name}", module] for alias in node.names]
        else:
            continue
        for candidates in targets:
            for target in candidates:
                parts = target.split(".")
                while parts and ".".join(parts) not in modules:
                    parts.pop()
                if parts:
                    if ".".join(parts) != name:
                        found.add(".".join(parts))
                    break
    return found


def import_cycles(root: Path = REPO, packages=GRAPH_PACKAGES) -> set[tuple[str, ...]]:
    """The strongly connected components (more than one module) of the import graph, each as its sorted names."""
    modules = module_names(root, packages)
    graph = {name: sorted(module_imports(path, name, modules)) for name, path in modules.items()}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    components = set()
    for start in graph:  # Tarjan's algorithm, iterative (no recursion limit)
        if start in index:
            continue
        work = [(start, 0)]
        while work:
            node, i = work.pop()
            if i == 0:
                index[node] = low[node] = len(index)
                stack.append(node)
            if i < len(graph[node]):
                work.append((node, i + 1))
                nxt = graph[node][i]
                if nxt not in index:
                    work.append((nxt, 0))
                elif nxt in stack:
                    low[node] = min(low[node], index[nxt])
                continue
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    components.add(tuple(sorted(component)))
            if work:
                parent = work[-1][0]
                low[parent] = min(low[parent], low[node])
    return components


def long_modules(root: Path = REPO) -> set[str]:
    return {p.relative_to(root).as_posix() for p in project_files(root)
            if len(p.read_text().splitlines()) > MAX_MODULE_LINES}


def functions(path: Path) -> list[tuple[str, ast.FunctionDef | ast.AsyncFunctionDef]]:
    """(qualified name, node) of every function in ``path``: ``Class.method``, ``outer.inner``."""
    out = []

    def visit(node, prefix):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                name = f"{prefix}{child.name}"
                if not isinstance(child, ast.ClassDef):
                    out.append((name, child))
                visit(child, name + ".")
            else:
                visit(child, prefix)

    visit(parsed(path), "")
    return out


def long_functions(root: Path = REPO) -> set[str]:
    """Functions longer than MAX_FUNCTION_LINES, from the ``def`` line to the last line of the body."""
    return {f"{p.relative_to(root).as_posix()}::{name}" for p in project_files(root) for name, node in functions(p)
            if node.end_lineno - node.lineno + 1 > MAX_FUNCTION_LINES}


def ruff() -> str:
    found = Path(sys.executable).with_name("ruff")
    found = str(found) if found.exists() else shutil.which("ruff")
    assert found, "ruff (the dev extra) is needed for the complexity check"
    return found


def complex_functions(root: Path = REPO) -> set[str]:
    """Functions ruff's C901 (pyproject.toml's max-complexity) reports, their ``noqa`` ignored."""
    run = subprocess.run([ruff(), "check", "--select", "C901", "--ignore-noqa", "--output-format", "json",
                          "--no-cache", "--exit-zero", "."], cwd=root, capture_output=True, text=True, check=True)
    out = set()
    for diagnostic in json.loads(run.stdout):
        path = Path(diagnostic["filename"])
        row = diagnostic["location"]["row"]
        names = [name for name, node in functions(path) if node.lineno == row]
        out.add(f"{path.relative_to(root).as_posix()}::{names[0] if names else row}")
    return out


def test_no_import_cycle():
    assert_exact(import_cycles(), KNOWN_CYCLES, "import cycles (module sets)",
                 "break them: move the shared names to a module both import")


def test_no_long_module():
    assert_exact(long_modules(), KNOWN_LONG_MODULES, f"modules over {MAX_MODULE_LINES} lines",
                 "split them along their purposes")


def test_no_long_function():
    assert_exact(long_functions(), KNOWN_LONG_FUNCTIONS, f"functions over {MAX_FUNCTION_LINES} lines",
                 "split them along their phases")


def test_complexity_allowlist_is_exact():
    config = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["ruff"]["lint"]
    assert "C90" in config["select"] and "max-complexity" in config["mccabe"]
    assert_exact(complex_functions(), KNOWN_COMPLEX_FUNCTIONS,
                 f"functions over ruff's max-complexity {config['mccabe']['max-complexity']}",
                 "simplify them; a noqa is for compiled kernels only, with its reason")
    for entry in sorted(KNOWN_COMPLEX_FUNCTIONS):
        path, name = entry.split("::")
        node = dict(functions(REPO / path))[name]
        line = (REPO / path).read_text().splitlines()[node.lineno - 1]
        assert re.search(r"# noqa: C901\s+\S", line), f"{entry}: its `# noqa: C901` needs its reason after it"


def test_the_cycle_check_sees_type_checking_and_local_imports(tmp_path):
    (tmp_path / "p").mkdir()
    (tmp_path / "p" / "__init__.py").write_text("")
    (tmp_path / "p" / "a.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from p.b import B\n")
    (tmp_path / "p" / "b.py").write_text("def f():\n    from . import c\n")
    (tmp_path / "p" / "c.py").write_text("import p.a\n")
    (tmp_path / "p" / "d.py").write_text("from p import a\n")
    assert import_cycles(tmp_path, ("p",)) == {("p.a", "p.b", "p.c")}


def test_the_size_checks_see_nested_functions_and_long_modules(tmp_path):
    (tmp_path / "m.py").write_text("class C:\n    def f(self):\n        def g():\n" + "            x = 1\n" * 101
                                   + "        return g\n" + "y = 2\n" * 500)
    (tmp_path / "tests").mkdir()
    (tmp_path / "tests" / "t.py").write_text("x = 1\n" * 700)
    assert long_functions(tmp_path) == {"m.py::C.f", "m.py::C.f.g"}
    assert long_modules(tmp_path) == {"m.py"}


def test_an_allowlist_fails_on_a_new_violation_and_on_a_stale_entry():
    assert_exact({"a"}, {"a"}, "things", "fix them")
    with pytest.raises(AssertionError, match="new things"):
        assert_exact({"a", "b"}, {"a"}, "things", "fix them")
    with pytest.raises(AssertionError, match="no longer there"):
        assert_exact({"a"}, {"a", "b"}, "things", "fix them")
