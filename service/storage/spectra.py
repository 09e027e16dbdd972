"""Spectra: one row per (mesh, k_max, Laplacian); eigenvalues and mass float64, eigenvectors float32.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from sqlalchemy import delete, func, select
from sqlalchemy.orm import Session

from service.errors import NotFoundError
from service.storage._common import _F32, _F64
from service.storage.models import Mesh, Spectrum


def save_spectrum(session: Session, mesh_id: int, spectrum: Any, *, k_max: int,
                  laplacian: str | None = None) -> Spectrum:
    """Replace the (mesh, k_max, laplacian) spectrum: delete-then-insert, so a rerun leaves one row.

    ``laplacian`` (``cotan`` | ``robust``) defaults to the spectrum's own ``laplacian`` attribute (else cotan).

    ``spectrum`` is a ``service.spectrum.Spectrum`` (eigenvalues (k,), eigenvectors (n, k), mass (n,)).
    Eigenvectors are stored as float32 (half the bytes; descriptors are computed from the float64 originals).
    """
    evals = np.ascontiguousarray(spectrum.eigenvalues, dtype=_F64)
    evecs = np.ascontiguousarray(spectrum.eigenvectors, dtype=_F32)
    mass = np.ascontiguousarray(spectrum.mass, dtype=_F64)
    if evecs.ndim != 2 or evecs.shape[1] != evals.shape[0] or mass.shape != (evecs.shape[0],):
        raise ValueError(
            f"inconsistent spectrum shapes: eigenvalues {evals.shape}, eigenvectors {evecs.shape}, mass {mass.shape}"
        )
    laplacian = laplacian or str(getattr(spectrum, "laplacian", None) or "cotan")
    session.execute(delete(Spectrum).where(Spectrum.mesh_id == mesh_id, Spectrum.k_max == k_max,
                                           Spectrum.laplacian == laplacian))
    row = Spectrum(
        mesh_id=mesh_id,
        k_max=k_max,
        laplacian=laplacian,
        n_vertices=evecs.shape[0],
        k=evecs.shape[1],
        eigenvalues=evals.tobytes(),
        eigenvectors=evecs.tobytes(),
        mass=mass.tobytes(),
        solver=str(spectrum.solver),
        seconds=float(spectrum.seconds),
        n_components=int(getattr(spectrum, "n_components", 1)),
        residual=_optional_float(getattr(spectrum, "residual", None)),
        orthonormality=_optional_float(getattr(spectrum, "orthonormality", None)),
    )
    session.add(row)
    session.flush()
    return row


def _optional_float(value: Any) -> float | None:
    return None if value is None else float(value)


def has_spectrum(session: Session, mesh_id: int, k_max: int, laplacian: str = "cotan") -> bool:
    return session.scalar(
        select(func.count()).select_from(Spectrum).where(Spectrum.mesh_id == mesh_id, Spectrum.k_max == k_max,
                                                         Spectrum.laplacian == laplacian)
    ) > 0


def spectrum_count(session: Session, mesh_id: int) -> int:
    """How many spectra (any k_max) a mesh has stored."""
    return session.scalar(select(func.count()).select_from(Spectrum).where(Spectrum.mesh_id == mesh_id)) or 0


def load_spectrum(session: Session, mesh_id: int, k_max: int | None = None, laplacian: str | None = None):
    """The stored spectrum as a ``service.spectrum.Spectrum`` (eigenvectors back to float64).

    With ``k_max=None`` the largest stored one; ``laplacian=None``: of any Laplacian (cotan first). Raises
    :class:`NotFoundError` when there is none.
    """
    from service.spectrum import Spectrum as SpectrumValue

    query = select(Spectrum).where(Spectrum.mesh_id == mesh_id)
    if laplacian is not None:
        query = query.where(Spectrum.laplacian == laplacian)
    else:  # the paper's spectrum when there are both
        query = query.order_by((Spectrum.laplacian == "cotan").desc())
    query = query.where(Spectrum.k_max == k_max) if k_max is not None else query.order_by(Spectrum.k_max.desc())
    row = session.scalars(query.limit(1)).first()
    if row is None:
        raise NotFoundError(f"mesh {mesh_id} has no stored spectrum" + (f" at k_max={k_max}" if k_max else ""))
    evals = np.frombuffer(row.eigenvalues, dtype=_F64).copy()
    evecs = np.frombuffer(row.eigenvectors, dtype=_F32).reshape(row.n_vertices, row.k).astype(np.float64)
    mass = np.frombuffer(row.mass, dtype=_F64).copy()
    return SpectrumValue(evals, evecs, mass, row.solver, row.seconds, n_components=row.n_components,
                         residual=row.residual, orthonormality=row.orthonormality, laplacian=row.laplacian)


def eigenvalue_samples(session: Session, dataset_id: int, K: int, limit: int = 200) -> list[np.ndarray]:
    """The stored eigenvalues (k,) of up to ``limit`` spectra of a dataset with at least K eigenpairs."""
    query = (select(Spectrum.eigenvalues).join(Mesh, Mesh.id == Spectrum.mesh_id)
             .where(Mesh.dataset_id == dataset_id, Spectrum.k >= K).limit(limit))
    return [np.frombuffer(blob, dtype=_F64) for (blob,) in session.execute(query)]


def solvers_used(session: Session, mesh_ids: Sequence[int]) -> dict[str, int]:
    """``{solver name: number of spectra}`` over the given meshes (one query)."""
    if not mesh_ids:
        return {}
    rows = session.execute(
        select(Spectrum.solver, func.count()).where(Spectrum.mesh_id.in_(list(mesh_ids))).group_by(Spectrum.solver)
    ).all()
    return {solver: n for solver, n in sorted(rows)}
