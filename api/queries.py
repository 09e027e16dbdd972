"""Read queries the API needs that the storage repository does not offer (each one SQL statement)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from service.storage.models import MESH_STATUSES, Descriptor, Mesh, Spectrum


def status_counts(session: Session, dataset_ids: list[int]) -> dict[int, dict[str, int]]:
    """``{dataset_id: {queued, computing, done, failed, total}}`` in one grouped query."""
    counts = {d: {s: 0 for s in MESH_STATUSES} | {"total": 0} for d in dataset_ids}
    if not dataset_ids:
        return counts
    rows = session.execute(
        select(Mesh.dataset_id, Mesh.status, func.count())
        .where(Mesh.dataset_id.in_(dataset_ids))
        .group_by(Mesh.dataset_id, Mesh.status)
    )
    for dataset_id, status, n in rows:
        counts[dataset_id][status] = n
        counts[dataset_id]["total"] += n
    return counts


def collection_version(session: Session, dataset_id: int) -> tuple:
    """A cheap fingerprint of a dataset's meshes: it changes when one is added, deleted or updated.

    (count, max id, max updated_at): an insert raises the max id, a delete lowers the count, a status change
    (the workers mark a mesh done after storing its descriptors) bumps updated_at.
    """
    row = session.execute(
        select(func.count(Mesh.id), func.max(Mesh.id), func.max(Mesh.updated_at)).where(
            Mesh.dataset_id == dataset_id
        )
    ).one()
    return tuple(row)


@dataclass(frozen=True)
class DescriptorMatrix:
    """The done meshes of one dataset that have descriptor ``key``, in upload order.

    ids (N,) int64, names/labels lists of N, X (N, 2T) float64 (read-only: shared between requests).
    """

    ids: np.ndarray
    names: list[str]
    labels: list[str | None]
    X: np.ndarray


def descriptor_matrix(session: Session, dataset_id: int, key: str, dim: int) -> DescriptorMatrix:
    """Load the collection in one query; vectors are (dim,) little-endian float64 blobs."""
    rows = session.execute(
        select(Mesh.id, Mesh.name, Mesh.label, Descriptor.vector)
        .join(Descriptor, Descriptor.mesh_id == Mesh.id)
        .where(Mesh.dataset_id == dataset_id, Mesh.status == "done", Descriptor.key == key)
        .order_by(Mesh.position, Mesh.id)
    ).all()
    ids = np.fromiter((r[0] for r in rows), dtype=np.int64, count=len(rows))
    blob = b"".join(r[3] for r in rows)
    X = np.frombuffer(blob, dtype="<f8").astype(np.float64).reshape(len(rows), dim)
    X.setflags(write=False)
    return DescriptorMatrix(ids=ids, names=[r[1] for r in rows], labels=[r[2] for r in rows], X=X)


def descriptor_keys(session: Session, mesh_ids: list[int]) -> dict[int, list[str]]:
    """Stored descriptor parameter keys per mesh."""
    keys: dict[int, list[str]] = {m: [] for m in mesh_ids}
    if mesh_ids:
        for mesh_id, key in session.execute(
            select(Descriptor.mesh_id, Descriptor.key).where(Descriptor.mesh_id.in_(mesh_ids)).order_by(Descriptor.key)
        ):
            keys[mesh_id].append(key)
    return keys


def eigen_summaries(session: Session, mesh_ids: list[int]) -> dict[int, dict]:
    """For each mesh with a spectrum: K_max, count, min, max, the 10 smallest eigenvalues, solver, seconds and the
    solve's certificate (residual, orthonormality; None for spectra stored before it existed)."""
    out: dict[int, dict] = {}
    if not mesh_ids:
        return out
    rows = session.execute(
        select(Spectrum.mesh_id, Spectrum.k_max, Spectrum.eigenvalues, Spectrum.solver, Spectrum.seconds,
               Spectrum.residual, Spectrum.orthonormality)
        .where(Spectrum.mesh_id.in_(mesh_ids))
        .order_by(Spectrum.mesh_id, Spectrum.k_max.desc())
    )
    for mesh_id, k_max, blob, solver, seconds, residual, orthonormality in rows:
        if mesh_id in out:  # several K_max: show the largest
            continue
        evals = np.frombuffer(blob, dtype="<f8")
        if evals.size == 0:
            continue
        out[mesh_id] = {
            "k_max": k_max,
            "count": int(evals.size),
            "min": float(evals.min()),
            "max": float(evals.max()),
            "first": [float(x) for x in evals[:10]],
            "solver": solver,
            "seconds": float(seconds),
            "residual": residual,
            "orthonormality": orthonormality,
        }
    return out
