"""Meshes, spectra and descriptors as plain arrays: a thin face over ``service.mesh``, ``service.spectrum`` and
``service.descriptors`` (the code the workers run; nothing is computed twice or differently here).

Conventions: vertices ``V`` (n, 3) float64, faces ``F`` (m, 3) int64, eigenvalues ``evals`` (K,) ascending and
positive (1 / area units), eigenvectors ``evecs`` (n, K) M-orthonormal (``evecs.T @ diag(mass) @ evecs = I``),
``mass`` (n,) lumped vertex areas; per-vertex descriptors (n, T); global descriptors (2T,) unit L2 norm =
[vertex means over the T scales, vertex maxes over the T scales] (ShapeDNA: (K,)).
"""

from __future__ import annotations

import os
from typing import Any, NamedTuple

import numpy as np


class Spectrum(NamedTuple):
    """The K smallest positive eigenpairs of a mesh's cotangent Laplacian: ``evals`` (K,), ``evecs`` (n, K),
    ``mass`` (n,). Unpacks as ``evals, evecs, mass = spectrum(V, F)``."""

    evals: np.ndarray
    evecs: np.ndarray
    mass: np.ndarray

    # the core's attribute names, so that a Spectrum goes wherever service.spectrum.Spectrum goes
    @property
    def eigenvalues(self) -> np.ndarray:
        return self.evals

    @property
    def eigenvectors(self) -> np.ndarray:
        return self.evecs

    @property
    def area(self) -> float:
        """Total surface area (area units): the sum of ``mass``."""
        return float(np.sum(self.mass))


def load_mesh(path: str | os.PathLike, *, repair: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """``(V (n, 3) float64, F (m, 3) int64)`` of a mesh file (.off .obj .ply .stl .glb), validated like an upload
    (``service.errors.MeshError`` with a stable ``code`` for a bad file). ``repair=True``: merge duplicate
    vertices and drop degenerate faces first."""
    from service.mesh import load_mesh as _load

    mesh = _load(path, repair=repair)
    return mesh.vertices, mesh.faces


def spectrum(V: Any, F: Any, k: int = 100, *, solver: str = "auto") -> Spectrum:
    """The ``k`` smallest positive eigenpairs of the cotangent Laplacian of ``(V (n, 3), F (m, 3))`` against its
    lumped mass (one zero mode dropped per connected component). ``solver``: ``auto`` | ``dense`` | ``cholmod``
    | ``superlu`` | ``scipy-default``. Needs n >= k + components vertices."""
    from service.mesh import Mesh
    from service.spectrum import compute_spectrum

    core = compute_spectrum(Mesh(np.asarray(V, dtype=np.float64), np.asarray(F, dtype=np.int64)), k, solver=solver)
    return Spectrum(core.eigenvalues, core.eigenvectors, core.mass)


def hks(evals: Any, evecs: Any, T: int = 32, c: str = "4pi2") -> np.ndarray:
    """Heat kernel signature (n, T) at T log-spaced times t_i in [c / lambda_K, c / lambda_1]; ``c``: ``4pi2``
    (the paper) or ``4ln10`` (Sun et al.). ``evals`` (K,), ``evecs`` (n, K)."""
    from service.descriptors import hks as _hks

    return _hks(evals, evecs, T, c)


def wks(evals: Any, evecs: Any, T: int = 32, sigma: str = "paper") -> np.ndarray:
    """Wave kernel signature (n, T) at T energies spaced in [log lambda_1, log lambda_K]; ``sigma``: ``paper``
    or ``pyfm`` (the band width rule). ``evals`` (K,), ``evecs`` (n, K)."""
    from service.descriptors import wks as _wks

    return _wks(evals, evecs, T, sigma)


def sihks(evals: Any, evecs: Any, T: int = 16, *, mass: Any = None, zero_mode: Any = None) -> np.ndarray:
    """Scale-invariant HKS (n, T): DFT magnitudes of the log-HKS derivative along log-time, the T lowest
    frequencies (the grid and options of ``service.descriptors.sihks``). The heat kernel's constant-mode term
    phi_0(x)^2 is ``zero_mode`` ((n,) or a scalar), by default 1 / area with the area the sum of ``mass`` (n,)
    (exact for a connected mesh)."""
    from service.descriptors import sihks as _sihks

    if zero_mode is None:
        if mass is None:
            raise ValueError("sihks needs the constant mode's term: pass mass (n,) or zero_mode=")
        zero_mode = 1.0 / float(np.sum(mass))
    return _sihks(evals, evecs, T, zero_mode=zero_mode)


def shapedna(evals: Any, mass: Any = None, *, area: float | None = None) -> np.ndarray:
    """ShapeDNA (K,): lambda_k * area / k, k = 1..K. The area is ``area`` or the sum of ``mass`` (n,)."""
    from service.descriptors import shapedna as _shapedna

    if area is None:
        if mass is None:
            raise ValueError("shapedna needs the surface area: pass mass (n,) or area=")
        area = float(np.sum(mass))
    return _shapedna(evals, float(area))


def pool(per_vertex: Any) -> np.ndarray:
    """Global descriptor (2T,) of a per-vertex one (n, T): [vertex mean, vertex max], unit L2 norm."""
    from service.descriptors import pool as _pool

    return _pool(per_vertex)


def global_descriptor(spec: Any, kind: str = "WKS", *, K: int | None = None, T: int | None = None,
                      hks_c: str = "4pi2", wks_sigma: str = "paper") -> np.ndarray:
    """The global descriptor of one shape from its spectrum (a :class:`Spectrum` or the core's): (2T,) unit norm
    for ``HKS`` / ``WKS`` / ``SIHKS``, (K,) for ``ShapeDNA``. ``K`` defaults to every eigenpair held (at most
    100); ``T`` to 32 (HKS, WKS), 16 (SIHKS), 20 (ShapeDNA), as the server stores them."""
    from service.descriptors import global_descriptor as _global
    from service.descriptors import resolve

    K = int(K or min(100, len(spec.eigenvalues)))
    return _global(spec, resolve(kind, K, int(T) if T else None, hks_c=hks_c, wks_sigma=wks_sigma).params)
