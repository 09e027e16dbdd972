"""Read models of the API: one statement each, over many datasets or meshes at once.
"""

from __future__ import annotations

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


def descriptor_keys_of(session: Session, mesh_ids: list[int]) -> dict[int, list[str]]:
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
