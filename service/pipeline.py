"""The ONE code path from mesh bytes to a spectrum and its descriptor sets (CLI, workers and API all call it).

bytes --load_mesh--> Mesh --compute_spectrum(k_max)--> Spectrum --descriptor_sets(grid)--> {params: (2T,)}
                                                                  --family_sets(K of grid)--> SIHKS (2T,), ShapeDNA (K,)
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from service.config import Settings, get_settings


@dataclass(frozen=True)
class MeshComputation:
    """What one mesh yields: the parsed mesh, its K_max spectrum and every descriptor of the grid."""

    mesh: object  # service.mesh.Mesh
    spectrum: object  # service.spectrum.Spectrum, eigenvalues (k_max,), eigenvectors (n, k_max) float64
    descriptors: dict  # service.descriptors.DescriptorParams -> (2T,) float64, unit norm


def descriptor_grid(K: int | None = None, T: int | None = None,
                    base: Iterable[tuple[int, int]] | None = None) -> list[tuple[int, int]]:
    """The (K, T) pairs to compute: the paper's sensitivity grid plus the run's own (K, T) if it is not in it."""
    from service.descriptors import SENSITIVITY_GRID

    grid = list(SENSITIVITY_GRID if base is None else base)
    if K is not None and T is not None and (K, T) not in grid:
        grid.append((int(K), int(T)))
    return grid


def descriptor_keys(grid: Sequence[tuple[int, int]], hks_c: str, wks_sigma: str = "paper", *,
                    families: bool = True) -> list[str]:
    """The storage keys (``DescriptorParams.key``) that :func:`descriptors_from_spectrum` produces for ``grid``:
    HKS and WKS for every (K, T), then (``families=True``) SIHKS (T = ``SIHKS_T``) and ShapeDNA
    (T = ``SHAPEDNA_T``) for every K. ``families=False``: the paper's HKS and WKS keys only."""
    from service.descriptors import KINDS, DescriptorParams, stored_T

    keys = [DescriptorParams(kind, K, T, hks_c=hks_c, wks_sigma=wks_sigma).key
            for K, T in grid for kind in KINDS]
    if not families:
        return keys
    for K in sorted({int(K) for K, _ in grid}):
        keys += [DescriptorParams(kind, K, stored_T(kind, K)).key for kind in ("SIHKS", "ShapeDNA")]
    return keys


def required_k_max(grid: Sequence[tuple[int, int]], settings: Settings | None = None) -> int:
    """Solve once at max(settings.k_max, largest K of the grid): every K of the grid is then a truncation."""
    settings = settings or get_settings()
    return max([settings.k_max] + [int(K) for K, _ in grid])


def descriptors_from_spectrum(spectrum, *, hks_c: str, grid: Sequence[tuple[int, int]] | None = None,
                              families: bool = True) -> dict:
    """Every descriptor of ``grid`` from an existing spectrum (used when the spectrum is already stored):
    HKS and WKS per (K, T) and (``families``) SIHKS and ShapeDNA per K (:func:`descriptor_keys` lists their
    keys, with the same ``families``)."""
    from service.descriptors import descriptor_sets, family_sets

    grid = descriptor_grid() if grid is None else list(grid)
    out = descriptor_sets(spectrum, hks_c=hks_c, grid=grid)
    if families:
        out.update(family_sets(spectrum, [K for K, _ in grid]))
    return out


def compute_mesh(
    data: bytes,
    fmt: str,
    *,
    k_max: int,
    hks_c: str,
    repair: bool = False,
    settings: Settings | None = None,
    grid: Sequence[tuple[int, int]] | None = None,
    name: str | None = None,
    families: bool = True,
) -> MeshComputation:
    """Parse ``data`` (a file in format ``fmt``), solve for ``k_max`` eigenpairs and build the descriptor sets.

    Raises ``service.errors.MeshError`` subclasses for unusable input (including fewer than k_max + 1 vertices)
    and ``SolverError`` when the eigensolver fails. ``grid`` defaults to the sensitivity grid; every K in it
    must be <= ``k_max``. ``families``: SIHKS and ShapeDNA too (see :func:`descriptors_from_spectrum`).
    """
    from service.mesh import load_mesh
    from service.spectrum import compute_spectrum

    settings = settings or get_settings()
    grid = descriptor_grid() if grid is None else list(grid)
    too_big = [K for K, _ in grid if K > k_max]
    if too_big:
        raise ValueError(f"grid asks for K={max(too_big)} but the spectrum has only k_max={k_max} eigenpairs")
    mesh = load_mesh(
        data,
        fmt=fmt,
        name=name,
        repair=repair,
        max_bytes=settings.max_upload_bytes,
        max_vertices=settings.max_vertices,
        min_vertices=k_max + 1,  # K positive eigenpairs plus the constant mode
    )
    spectrum = compute_spectrum(mesh, k_max)
    descriptors = descriptors_from_spectrum(spectrum, hks_c=hks_c, grid=grid, families=families)
    for params, vector in descriptors.items():
        if not np.all(np.isfinite(vector)):  # never store a NaN descriptor silently
            from service.errors import SolverError

            raise SolverError(f"descriptor {params.key} of {name or 'mesh'} is not finite")
    return MeshComputation(mesh=mesh, spectrum=spectrum, descriptors=descriptors)
