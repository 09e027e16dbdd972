"""Packaging: a wheel built from a copy of the sources (pip in subprocesses) installs one top-level name,
``scalescope``, whose import hook finds the core folders."""

from __future__ import annotations

import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

from tests.unit.test_library import REPO, _fresh


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The wheel of a copy of the sources (a build in the checkout would leave build/ behind)."""
    import shutil

    out, src = tmp_path_factory.mktemp("wheel"), tmp_path_factory.mktemp("src")
    tool = tomllib.loads((REPO / "pyproject.toml").read_text())
    for name in ("pyproject.toml", tool["project"]["readme"]):
        shutil.copy(REPO / name, src / name)
    for folder in set(tool["tool"]["setuptools"]["package-dir"].values()):
        shutil.copytree(REPO / folder, src / folder, ignore=shutil.ignore_patterns("__pycache__"))
    done = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                           str(out), "."], capture_output=True, text=True, timeout=300, cwd=src)
    assert done.returncode == 0, done.stderr[-3000:]
    (path,) = out.glob("scalescope-*.whl")
    return path



def test_the_wheel_has_one_top_level_name_and_the_hook_finds_the_core(wheel, tmp_path):
    names = zipfile.ZipFile(wheel).namelist()
    assert {n.split("/")[0] for n in names if ".dist-info/" not in n} == {"scalescope"}
    site = tmp_path / "site"
    done = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(site),
                           str(wheel)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    # -S: no site-packages (so not the checkout's scalescope-core.pth), only the installed files on the path
    env = {"PYTHONPATH": str(site), "PATH": "/usr/bin:/bin"}
    alone = _fresh("import service", "-S", env=env, cwd=str(tmp_path))
    assert alone.returncode != 0 and "No module named 'service'" in alone.stderr  # nothing generic at the top
    code = ("import scalescope, service.errors, migrations\n"
            "print(service.errors.__file__); print(migrations.__file__)")
    hooked = _fresh(code, "-S", env=env, cwd=str(tmp_path))
    assert hooked.returncode == 0, hooked.stderr
    for line in hooked.stdout.split():
        assert line.startswith(str(site / "scalescope" / "_core")), line
    # scalescope.pth opts a dedicated environment in: the names import without `import scalescope` first
    pth = _fresh(f"from scalescope._layout import write_pth; print(write_pth({str(site)!r}))", "-S", env=env,
                 cwd=str(tmp_path))
    assert pth.returncode == 0, pth.stderr
    assert (site / "scalescope-core.pth").read_text().strip() == str(site / "scalescope" / "_core")

