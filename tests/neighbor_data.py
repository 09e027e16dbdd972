"""Descriptor-only shapes written straight into the test database (what an import stores), for index tests."""

from __future__ import annotations

import numpy as np
from sqlalchemy import delete, func, insert, select

from service.storage import repository as repo
from service.storage.db import session_scope
from service.storage.models import Descriptor, Mesh


def add_shapes(settings, dataset_id: int, X: np.ndarray, *, key: str = "NNTEST", labels=None,
               prefix: str = "s") -> list[int]:
    """Append rows of X (n, D) as done descriptor-only shapes with descriptor ``key``; returns their mesh ids."""
    X = np.asarray(X, dtype=np.float64)
    with session_scope(settings) as session:
        start = session.scalar(select(func.coalesce(func.max(Mesh.position), -1)).where(
            Mesh.dataset_id == dataset_id)) + 1
        ids = session.scalars(insert(Mesh).returning(Mesh.id), [
            {"dataset_id": dataset_id, "name": f"{prefix}{start + i}", "label": None if labels is None else labels[i],
             "status": "done", "position": start + i} for i in range(X.shape[0])]).all()
        session.execute(insert(Descriptor), [
            {"mesh_id": m, "kind": "import", "key": key, "vector": x.tobytes()} for m, x in zip(ids, X, strict=False)])
        repo.bump_dataset_version(session, dataset_id)
    return list(ids)


def replace_vector(settings, mesh_id: int, x: np.ndarray, *, key: str = "NNTEST") -> None:
    """Delete-then-insert one shape's descriptor (a recomputed mesh): a new descriptor id."""
    with session_scope(settings) as session:
        session.execute(delete(Descriptor).where(Descriptor.mesh_id == mesh_id, Descriptor.key == key))
        session.execute(insert(Descriptor), [{"mesh_id": mesh_id, "kind": "import", "key": key,
                                              "vector": np.asarray(x, dtype=np.float64).tobytes()}])
        repo._bump_version_of_mesh(session, mesh_id)


def delete_shapes(settings, mesh_ids) -> None:
    with session_scope(settings) as session:
        for m in mesh_ids:
            repo.delete_mesh(session, m)
