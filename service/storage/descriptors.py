"""Built-in descriptors: one row per (mesh, parameter key), vector (D,) float64; bulk loading of a
dataset's matrices in mesh position order.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import delete, select
from sqlalchemy.orm import Session

from service.storage._common import _F64, _bump_version_of_mesh
from service.storage.models import Descriptor, Mesh


def _params_fields(params: Any) -> dict[str, Any]:
    """Columns of a descriptor row from a ``service.descriptors.DescriptorParams`` (an option the family does not
    have is NULL: hks_c is HKS's, wks_sigma WKS's; rows written before SIHKS/ShapeDNA existed keep both)."""
    kind = str(params.kind)
    return {
        "kind": kind,
        "K": int(params.K),
        "T": int(params.T),
        "hks_c": str(params.hks_c) if kind in ("HKS", "WKS") else None,
        "wks_sigma": str(params.wks_sigma) if kind in ("HKS", "WKS") else None,
        "key": str(params.key),
    }


def save_descriptors(session: Session, mesh_id: int, descriptors: Mapping[Any, np.ndarray]) -> int:
    """Replace the descriptors of ``mesh_id`` for the given parameter sets (delete-then-insert by key).

    ``descriptors`` maps ``DescriptorParams`` -> (D,) vector (D = ``params.n_dims``: 2T, or K for ShapeDNA).
    Returns the number of rows written.
    """
    rows = []
    for params, vector in descriptors.items():
        fields = _params_fields(params)
        vec = np.ascontiguousarray(vector, dtype=_F64)
        dims = int(getattr(params, "n_dims", 2 * fields["T"]))
        if vec.shape != (dims,):
            raise ValueError(f"descriptor {fields['key']} has shape {vec.shape}, expected ({dims},)")
        rows.append(Descriptor(mesh_id=mesh_id, vector=vec.tobytes(), **fields))
    keys = [row.key for row in rows]
    if keys:
        session.execute(delete(Descriptor).where(Descriptor.mesh_id == mesh_id, Descriptor.key.in_(keys)))
    session.add_all(rows)
    session.flush()
    if rows:
        _bump_version_of_mesh(session, mesh_id)
    return len(rows)


def descriptor_keys(session: Session, mesh_id: int) -> set[str]:
    return set(session.scalars(select(Descriptor.key).where(Descriptor.mesh_id == mesh_id)))


@dataclass(frozen=True)
class DescriptorMatrices:
    """Bulk-loaded descriptors of a dataset: rows in mesh position order, shared by every key."""

    mesh_ids: list[int]
    names: list[str]
    labels: list[str | None]
    positions: list[int]
    matrices: dict[str, np.ndarray]  # key -> (N, 2T) float64


def load_descriptor_matrices(
    session: Session,
    dataset_id: int,
    keys: Sequence[str],
    *,
    statuses: Iterable[str] = ("done",),
) -> DescriptorMatrices:
    """Every requested key's (N, 2T) matrix for a dataset in ONE query (a join of meshes and descriptors).

    Only meshes in ``statuses`` that have ALL requested keys are kept, so all matrices share one row order
    (mesh position).
    """
    keys = list(dict.fromkeys(keys))
    rows = session.execute(
        select(Mesh.id, Mesh.name, Mesh.label, Mesh.position, Descriptor.key, Descriptor.vector)
        .join(Descriptor, Descriptor.mesh_id == Mesh.id)
        .where(Mesh.dataset_id == dataset_id, Mesh.status.in_(list(statuses)), Descriptor.key.in_(keys))
        .order_by(Mesh.position)
    ).all()
    per_mesh: dict[int, dict[str, bytes]] = {}
    info: dict[int, tuple[str, str | None, int]] = {}
    for mesh_id, name, label, position, key, vector in rows:
        per_mesh.setdefault(mesh_id, {})[key] = vector
        info[mesh_id] = (name, label, position)
    complete = [m for m in per_mesh if len(per_mesh[m]) == len(keys)]  # dict keeps position order
    matrices = {}
    for key in keys:
        blob = b"".join(per_mesh[m][key] for m in complete)
        matrix = np.frombuffer(blob, dtype=_F64).copy()
        matrices[key] = matrix.reshape(len(complete), -1) if complete else np.zeros((0, 0))
    return DescriptorMatrices(
        mesh_ids=complete,
        names=[info[m][0] for m in complete],
        labels=[info[m][1] for m in complete],
        positions=[info[m][2] for m in complete],
        matrices=matrices,
    )


def load_descriptor_matrix(session: Session, dataset_id: int, key: str, *, statuses: Iterable[str] = ("done",)):
    """One key's ``(mesh_ids, (N, 2T) matrix)`` in one query (see :func:`load_descriptor_matrices`)."""
    bulk = load_descriptor_matrices(session, dataset_id, [key], statuses=statuses)
    return bulk.mesh_ids, bulk.matrices[key]
