"""Reproducible builds: every imported third-party package is declared, and the lock files pin all of them.

The lock files (requirements/*.lock, written by ``make lock``) are what ``make install``, ``make dev`` and the
Dockerfile install from. A dependency added to pyproject.toml without re-running ``make lock`` fails here.
"""

from __future__ import annotations

import ast
import re
import sys
import tomllib
from importlib.metadata import packages_distributions
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
OWN = {"scalescope", "service", "workers", "api", "cli", "migrations", "tests", "bench"}
# imported only when their optional extra is installed (the code checks for them): module -> distribution
OPTIONAL_MODULES = {"sksparse": "scikit-sparse"}
LOCKS = {"base": [], "dev": ["dev"], "dev-fast": ["dev", "fast"], "image": ["fast"]}  # lock file -> extras it covers


def _name(requirement: str) -> str:
    """Normalised distribution name of a requirement string (PEP 503)."""
    return re.sub(r"[-_.]+", "-", re.match(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)", requirement).group(1)).lower()


def _project() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text())["project"]


def _imports(folders: list[str]) -> dict[str, set[str]]:
    """Top-level imported module -> files importing it, over the given source folders (absolute imports only)."""
    found: dict[str, set[str]] = {}
    for folder in folders:
        for path in (REPO / folder).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                         else [node.module] if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module
                         else [])
                for name in names:
                    found.setdefault(name.split(".")[0], set()).add(str(path.relative_to(REPO)))
    return {m: f for m, f in found.items() if m not in OWN and m not in sys.stdlib_module_names}


def _distributions(modules: dict[str, set[str]]) -> dict[str, set[str]]:
    owners = packages_distributions()
    out: dict[str, set[str]] = {}
    for module, files in modules.items():
        if module not in owners and module in OPTIONAL_MODULES:  # the extra is not installed here
            out.setdefault(_name(OPTIONAL_MODULES[module]), set()).update(files)
            continue
        if module not in owners:
            pytest.fail(f"{module} (imported by {sorted(files)}) is not installed: declare it in pyproject.toml")
        for dist in owners[module]:
            out.setdefault(_name(dist), set()).update(files)
    return out


def test_every_imported_package_is_declared():
    project = _project()
    runtime = {_name(r) for r in project["dependencies"]}
    extras = {k: {_name(r) for r in v} for k, v in project["optional-dependencies"].items()}
    core = _distributions(_imports(["scalescope", "service", "workers", "api", "cli", "migrations"]))
    missing = {d: sorted(f) for d, f in core.items() if d not in runtime | extras["fast"]}
    assert not missing, f"imported by the service but not in [project] dependencies: {missing}"
    # tests may use the dev extra too; bench's optional baselines (pyFM) are documented in bench/README.md
    testing = _distributions({m: f for m, f in _imports(["tests"]).items()})
    missing = {d: sorted(f) for d, f in testing.items() if d not in runtime | extras["fast"] | extras["dev"]}
    assert not missing, f"imported by the tests but not declared (dev extra): {missing}"


@pytest.mark.parametrize("lock", sorted(LOCKS))
def test_lock_files_pin_every_declared_dependency(lock):
    path = REPO / "requirements" / f"{lock}.lock"
    assert path.is_file(), f"{path} is missing: run `make lock`"
    text = path.read_text()
    pinned = dict(re.findall(r"^([A-Za-z0-9][A-Za-z0-9._-]*)(?:\[[^\]]*\])?==(\S+)", text, re.M))
    pinned = {_name(k): v for k, v in pinned.items()}
    assert pinned, f"{path} pins nothing"
    # every line that names a package pins it exactly, with its hashes
    for line in text.splitlines():
        if line and not line[0].isspace() and not line.startswith("#"):
            assert "==" in line, f"{path}: unpinned line {line!r}"
    assert text.count("--hash=sha256:") >= len(pinned)
    project = _project()
    declared = [*project["dependencies"],
                *(r for extra in LOCKS[lock] for r in project["optional-dependencies"][extra])]
    stale = sorted({_name(r) for r in declared} - set(pinned) - {"scalescope"})
    assert not stale, f"{path} lacks {stale}: pyproject.toml changed, run `make lock`"
