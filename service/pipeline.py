"""The ONE code path from mesh bytes to a spectrum and its descriptor sets (CLI, workers and API all call it).

bytes --read_mesh_file--> arrays as stored --measure_quality--> quality (stored even when the mesh is refused)
      --prepare_mesh(repair, laplacian)--> Mesh (+ repair log) --compute_spectrum(k_max, laplacian)--> Spectrum
      --descriptor_sets(grid)--> {params: (2T,)}  --family_sets(K of grid)--> SIHKS (2T,), ShapeDNA (K,)

The paper's path is the default: no repair, the cotangent Laplacian.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from service.config import Settings, get_settings

if TYPE_CHECKING:
    from service.repair import RepairPolicy


@dataclass(frozen=True)
class MeshComputation:
    """What one mesh yields: the mesh computed on (repaired when asked), its K_max spectrum, every descriptor of
    the grid, the quality of the file as stored (before any repair) and the repair log (None: not repaired)."""

    mesh: object  # service.mesh.Mesh
    spectrum: object  # service.spectrum.Spectrum, eigenvalues (k_max,), eigenvectors (n, k_max) float64
    descriptors: dict  # service.descriptors.DescriptorParams -> (2T,) float64, unit norm
    quality: dict = field(default_factory=dict)  # service.quality.measure_quality of the stored arrays
    repair_log: dict | None = None  # service.repair.repair_mesh_arrays' log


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
                              families: bool = True, components: np.ndarray | None = None) -> dict:
    """Every descriptor of ``grid`` from an existing spectrum (used when the spectrum is already stored):
    HKS and WKS per (K, T) and (``families``) SIHKS and ShapeDNA per K (:func:`descriptor_keys` lists their
    keys, with the same ``families``), all of the spectrum's Laplacian (``spectrum.laplacian``, "cotan" when
    absent). ``components``: (n,) connected-component label of every vertex (``Mesh.component_labels``), needed
    by SI-HKS for a spectrum of several components (:func:`service.descriptors.family_sets`)."""
    from service.descriptors import descriptor_sets, family_sets

    grid = descriptor_grid() if grid is None else list(grid)
    laplacian = getattr(spectrum, "laplacian", "cotan")
    out = descriptor_sets(spectrum, hks_c=hks_c, grid=grid, laplacian=laplacian)
    if families:
        out.update(family_sets(spectrum, [K for K, _ in grid], components=components, laplacian=laplacian))
    return out


def measure_file_quality(data: bytes, fmt: str, *, max_bytes: int | None = None) -> dict:
    """:func:`service.quality.measure_quality` of a file's arrays as stored (no repair, no validation), so that
    a refused mesh has its quality too. Raises the parse errors of :func:`service.mesh.load_mesh`."""
    from service.mesh import read_mesh_file
    from service.quality import measure_quality

    vertices, faces, _ = read_mesh_file(data, fmt=fmt, max_bytes=max_bytes)
    return measure_quality(vertices, faces)


def compute_mesh(
    data: bytes,
    fmt: str,
    *,
    k_max: int,
    hks_c: str,
    repair: RepairPolicy | bool | None = None,
    laplacian: str = "cotan",
    settings: Settings | None = None,
    grid: Sequence[tuple[int, int]] | None = None,
    name: str | None = None,
    families: bool = True,
    quality: bool = True,
) -> MeshComputation:
    """Parse ``data`` (a file in format ``fmt``), solve for ``k_max`` eigenpairs and build the descriptor sets.

    Raises ``service.errors.MeshError`` subclasses for unusable input (including fewer than k_max + 1 vertices)
    and ``SolverError`` when the eigensolver fails. ``grid`` defaults to the sensitivity grid; every K in it
    must be <= ``k_max``. ``families``: SIHKS and ShapeDNA too (see :func:`descriptors_from_spectrum`).
    ``repair``: a :class:`service.repair.RepairPolicy`, ``True`` (:data:`service.repair.DEFAULT_REPAIR`) or
    None / False (the paper's path: the file as stored). ``laplacian``: "cotan" (the paper's) or "robust"
    (:mod:`service.laplacian`; point clouds need it). ``quality``: measure the stored arrays before repair
    (``MeshComputation.quality``; False leaves it empty, for callers that have it already or never show it).
    """
    from service.laplacian import check_laplacian
    from service.mesh import prepare_mesh, read_mesh_file
    from service.quality import measure_quality
    from service.spectrum import compute_spectrum

    settings = settings or get_settings()
    grid = descriptor_grid() if grid is None else list(grid)
    too_big = [K for K, _ in grid if K > k_max]
    if too_big:
        raise ValueError(f"grid asks for K={max(too_big)} but the spectrum has only k_max={k_max} eigenpairs")
    check_laplacian(laplacian)
    vertices, faces, label = read_mesh_file(data, fmt=fmt, name=name, max_bytes=settings.max_upload_bytes)
    measured = measure_quality(vertices, faces) if quality else {}
    mesh, repair_log = prepare_mesh(
        vertices, faces, name=label, repair=repair, laplacian=laplacian, max_vertices=settings.max_vertices,
        min_vertices=k_max + 1,  # K positive eigenpairs plus the constant mode
    )
    spectrum = compute_spectrum(mesh, k_max, laplacian=laplacian)
    descriptors = descriptors_from_spectrum(spectrum, hks_c=hks_c, grid=grid, families=families,
                                            components=mesh.component_labels if mesh.n_faces else None)
    for params, vector in descriptors.items():
        if not np.all(np.isfinite(vector)):  # never store a NaN descriptor silently
            from service.errors import SolverError

            raise SolverError(f"descriptor {params.key} of {name or 'mesh'} is not finite")
    return MeshComputation(mesh=mesh, spectrum=spectrum, descriptors=descriptors, quality=measured,
                           repair_log=repair_log)
