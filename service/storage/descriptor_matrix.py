"""One descriptor's (N, D) matrix over a dataset with its scale map, whether the NAME is an imported set
or a built-in descriptor.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from service.errors import NotFoundError
from service.storage._common import _F64, _driver_connection, _is_postgresql
from service.storage.descriptor_sets import get_descriptor_set
from service.storage.models import Descriptor, Mesh


class DescriptorSetMatrix(NamedTuple):
    """One descriptor's matrix over a dataset, rows in position order.

    ``mesh_ids`` (N,) int64, ``positions`` (N,) int64, ``names`` list[str] (N), ``labels`` list[str | None] (N,
    None = unlabelled), ``X`` (N, D) float64, ``scales`` (D,) int64 (scale of each dimension).
    """

    mesh_ids: np.ndarray
    positions: np.ndarray
    names: list
    labels: list
    X: np.ndarray
    scales: np.ndarray


LOAD_GROUP_ROWS = 65_536  # positions per aggregated row of the PostgreSQL loader (~32 MB of vectors at D = 64)
_SEP = "\x1f"  # unit separator: never in a stored name or label (control characters are refused)


def _read_matrix_postgresql(session: Session, dataset_id: int, key: str, statuses, D: int):
    """(ids, positions, X, names, labels) in ONE statement (one snapshot) and without any server-side sort.

    A LATERAL subquery per range of ``LOAD_GROUP_ROWS`` positions walks the (dataset, position) index and the
    (mesh, key) index and aggregates its rows into one bytea of ids, one of positions, one of vectors and one
    separated string of names and of labels; the client parses them with ``np.frombuffer`` and orders the rows
    by position itself (aggregates without ORDER BY: no sort, no spill to disk).
    """
    status_sql = "AND m.status = ANY(%(statuses)s)" if statuses is not None else ""
    query = (
        "SELECT c.lo, a.n, a.ids, a.positions, a.vectors, a.names, a.labels "
        "FROM generate_series(0, (SELECT coalesce(max(position), -1) FROM meshes WHERE dataset_id = %(dataset)s), "
        "                     %(group)s) AS c(lo) "
        "CROSS JOIN LATERAL (SELECT count(*) AS n, string_agg(int4send(m.id), ''::bytea) AS ids, "
        "    string_agg(int4send(m.position), ''::bytea) AS positions, string_agg(d.vector, ''::bytea) AS vectors, "
        "    string_agg(m.name, %(sep)s) AS names, string_agg(coalesce(m.label, ''), %(sep)s) AS labels "
        "  FROM meshes m JOIN descriptors d ON d.mesh_id = m.id AND d.key = %(key)s "
        f"  WHERE m.dataset_id = %(dataset)s AND m.position >= c.lo AND m.position < c.lo + %(group)s {status_sql}) a "
        "WHERE a.n > 0 ORDER BY c.lo")
    params = {"group": LOAD_GROUP_ROWS, "sep": _SEP, "dataset": dataset_id, "key": key,
              **({"statuses": list(statuses)} if statuses is not None else {})}
    # binary results: the vectors arrive as raw bytes (the text protocol would hex-encode twice their size)
    with _driver_connection(session).cursor(binary=True) as cursor:
        cursor.execute(query, params)
        rows = cursor.fetchall()
    if not rows:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, D)), [], []
    ids, positions, blocks, names, labels = [], [], [], [], []
    for _lo, n, id_bytes, pos_bytes, vec_bytes, name_text, label_text in rows:
        if len(vec_bytes) != n * D * 8:
            raise ValueError(f"descriptor {key!r}: stored vectors are not all ({D},) float64")
        ids.append(np.frombuffer(id_bytes, dtype=">i4"))
        positions.append(np.frombuffer(pos_bytes, dtype=">i4"))
        blocks.append(np.frombuffer(vec_bytes, dtype=_F64).reshape(n, D))
        group_names, group_labels = name_text.split(_SEP), label_text.split(_SEP)
        if len(group_names) != n or len(group_labels) != n:  # a separator inside a name: read them row by row
            return None
        names += group_names
        labels += group_labels
    ids_arr = np.concatenate(ids).astype(np.int64)
    pos_arr = np.concatenate(positions).astype(np.int64)
    X = np.concatenate(blocks)
    if pos_arr.size > 1 and not np.all(pos_arr[1:] > pos_arr[:-1]):  # aggregation order is not guaranteed
        order = np.argsort(pos_arr, kind="stable")
        ids_arr, pos_arr, X = ids_arr[order], pos_arr[order], X[order]
        names = [names[i] for i in order.tolist()]
        labels = [labels[i] for i in order.tolist()]
    return ids_arr, pos_arr, X, names, [label or None for label in labels]


def _read_matrix_generic(session: Session, dataset_id: int, key: str, statuses, D: int):
    conditions = [Mesh.dataset_id == dataset_id, Descriptor.key == key]
    if statuses is not None:
        conditions.append(Mesh.status.in_(list(statuses)))
    rows = session.execute(
        select(Mesh.id, Mesh.position, Mesh.name, Mesh.label, Descriptor.vector)
        .join(Descriptor, Descriptor.mesh_id == Mesh.id).where(*conditions).order_by(Mesh.position)).all()
    blob = b"".join(r[4] for r in rows)
    if len(blob) != len(rows) * D * 8:
        raise ValueError(f"descriptor {key!r}: stored vectors are not all ({D},) float64")
    X = np.frombuffer(blob, dtype=_F64).reshape(len(rows), D).copy()
    return (np.asarray([r[0] for r in rows], dtype=np.int64), np.asarray([r[1] for r in rows], dtype=np.int64),
            X, [r[2] for r in rows], [r[3] for r in rows])


def load_descriptor_set_matrix(session: Session, dataset_id: int, name: str, *, K: int | None = None,
                               T: int | None = None, hks_c: str | None = None, wks_sigma: str | None = None,
                               default_T: int | None = None) -> DescriptorSetMatrix:
    """The (N, D) matrix of descriptor ``name`` over a dataset with its scale map, rows in position order.

    ``name`` is an imported set's NAME (every shape carrying it, whatever the mesh status) or a built-in key
    (``HKS/K100/T32/c=4pi2``, ``SIHKS/...``, ``ShapeDNA/...``) or bare family name (``HKS``, ``WKS``, ``SIHKS``,
    ``ShapeDNA``: ``K``/``T``/``hks_c``/``wks_sigma``/``default_T`` as :func:`service.descriptors.resolve` reads
    them), then only ``done`` meshes.
    Scales: the imported set's map, or the family's (:func:`service.descriptors.resolve`).
    Raises :class:`NotFoundError` for a NAME that is neither imported nor built in.
    On PostgreSQL one statement aggregates the rows server-side into groups of consecutive positions (bytea of
    ids, positions and vectors, separated names and labels) parsed with ``np.frombuffer``: no per-row objects.
    """
    imported = get_descriptor_set(session, dataset_id, name)
    if imported is not None:
        key, statuses, scales = name, None, np.asarray(imported.scales, dtype=np.int64)
    else:
        from service.descriptors import resolve

        try:
            found = resolve(name, K, T, hks_c=hks_c, wks_sigma=wks_sigma, default_T=default_T)
        except ValueError as exc:
            raise NotFoundError(f"dataset {dataset_id} has no descriptor {name!r} (neither an imported set nor a "
                                f"built-in descriptor: {exc})") from exc
        key, statuses, scales = found.key, ("done",), found.scales

    D = int(scales.size)
    loaded = _read_matrix_postgresql(session, dataset_id, key, statuses, D) if _is_postgresql(session) else None
    if loaded is None:
        loaded = _read_matrix_generic(session, dataset_id, key, statuses, D)
    ids, positions, X, names, labels = loaded
    return DescriptorSetMatrix(mesh_ids=ids, positions=positions, names=names, labels=labels, X=X, scales=scales)
