"""Where the core packages live, and the import hook that finds them in an installed wheel.

The repository keeps ``service/``, ``api/``, ``cli/``, ``workers/`` and ``migrations/`` at its top, and their
modules import each other by those names (``from service.mesh import Mesh``). An installed wheel must not put
five generic names at the top of ``site-packages`` (another distribution's ``service`` or ``api`` would
overwrite, or be overwritten by, ours), so the wheel carries them under ``scalescope/_core/`` and this hook
resolves the top-level names to that folder in a process that imported :mod:`scalescope`.

- In a checkout (the folders beside ``scalescope/``), nothing is installed: the names resolve as they always did
  (the checkout is on ``sys.path``, or the hook points at the checkout when it is not).
- In an installed wheel, :class:`CoreFinder` is put first on ``sys.meta_path`` and answers for the five names
  only (and, through their ``__path__``, for their submodules); every other import is untouched.
"""

from __future__ import annotations

import importlib.machinery
import sys
from pathlib import Path

CORE_PACKAGES = ("service", "api", "cli", "workers", "migrations")
_HERE = Path(__file__).resolve().parent


def core_dir() -> Path | None:
    """The folder holding ``service/`` etc.: ``scalescope/_core`` in a wheel, the checkout's root in a checkout;
    None when neither holds them."""
    for candidate in (_HERE / "_core", _HERE.parent):
        if (candidate / "service" / "__init__.py").is_file():
            return candidate
    return None


class CoreFinder(importlib.machinery.PathFinder):
    """A meta path finder for the top-level core names only, looking in one folder (see the module docstring)."""

    def __init__(self, root: Path):
        self.root = str(root)

    def find_spec(self, fullname, path=None, target=None):  # noqa: D401 - importlib protocol
        if fullname not in CORE_PACKAGES:
            return None  # submodules are found through the parent package's __path__, by the normal finders
        return importlib.machinery.PathFinder.find_spec(fullname, [self.root], target)

    def invalidate_caches(self) -> None:
        pass


def install() -> Path | None:
    """Make the core names importable (idempotent); returns the folder they come from (None: not found).

    In a checkout that is already importable (``import service`` finds the checkout), no hook is added."""
    root = core_dir()
    if root is None or any(isinstance(f, CoreFinder) for f in sys.meta_path):
        return root
    if root != _HERE / "_core":
        spec = importlib.machinery.PathFinder.find_spec("service")
        if spec is not None and spec.origin and Path(spec.origin).resolve().parent.parent == root:
            return root  # the checkout is on sys.path: nothing to add
    sys.meta_path.insert(0, CoreFinder(root))
    return root


def write_pth(site_packages: str | Path | None = None) -> Path:
    """Opt a dedicated environment (the server image) in to the top-level names at every interpreter start:
    writes ``scalescope-core.pth`` naming the core folder (appended to ``sys.path``, so any other distribution's
    package of the same name still wins). Returns the file written. ``python -m scalescope.pth`` runs it."""
    import sysconfig

    root = core_dir()
    if root is None:
        raise RuntimeError("the ScaleScope core packages are not found beside scalescope/")
    target = Path(site_packages or sysconfig.get_paths()["purelib"]) / "scalescope-core.pth"
    target.write_text(f"{root}\n", encoding="utf-8")
    return target
