"""Neighbour index: the row streams and look-ups of service/neighbors/.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from sqlalchemy import func, select, text
from sqlalchemy.orm import Session

from service.storage._common import _F64, _PGCOPY_HEADER, _PGCOPY_TRAILER, _driver_connection, _id_in, _is_postgresql
from service.storage.models import Analysis, Dataset, Descriptor, DescriptorSet, Mesh


def neighbor_rows_after(session: Session, dataset_id: int, key: str, after_descriptor_id: int, *,
                        chunk: int = 20_000):
    """Stream the ``done`` shapes' descriptor rows of ``key`` with ``descriptors.id > after_descriptor_id``.

    Yields ``(descriptor_ids (n,) int64, mesh_ids (n,) int64, positions (n,) int64, vectors)`` with vectors a
    list of n little-endian float64 blobs or an (n, D) float64 array
    chunks: for an append (``after_descriptor_id > 0``) in descriptor id order, at a cost proportional to the
    rows written since (an append after one upload reads one row); for a build (0) in no particular order.
    """
    if after_descriptor_id > 0:
        # An append, in two statements the planner cannot turn into a scan of the dataset (with the statistics
        # of a fresh import it started from the dataset's meshes, or ANDed in the key index, reading every row):
        # the descriptors' primary-key range alone (a materialised CTE), then those rows' meshes by id. Cost:
        # the descriptor rows written since the watermark, of any key.
        # Pages in primary-key order with a LIMIT: without it, a table whose statistics are missing (right after
        # a big import) gets the default estimate of a third of the rows for "id > x" and a sequential scan
        # (0.8 s at 1.6M rows); with it the planner walks the primary key (0.3 ms).
        new = []
        last = int(after_descriptor_id)
        while True:
            recent = (select(Descriptor.id, Descriptor.mesh_id, Descriptor.key, Descriptor.vector)
                      .where(Descriptor.id > last).order_by(Descriptor.id).limit(chunk)
                      .cte("recent").prefix_with("MATERIALIZED"))
            page = session.execute(select(recent.c.id, recent.c.mesh_id, recent.c.key, recent.c.vector)
                                   .order_by(recent.c.id)).all()
            new += [(r[0], r[1], r[3]) for r in page if r[2] == key]
            if len(page) < chunk:
                break
            last = page[-1][0]
        if not new:
            return
        # by primary key only, dataset and status checked here: with the statistics of a fresh import the
        # planner would rather walk the (dataset, status) index over every shape of the dataset
        positions = {m: pos for m, ds, status, pos in session.execute(
            select(Mesh.id, Mesh.dataset_id, Mesh.status, Mesh.position)
            .where(Mesh.id.in_(sorted({r[1] for r in new})))) if ds == dataset_id and status == "done"}
        new = [r for r in new if r[1] in positions]
        for s in range(0, len(new), chunk):
            part = new[s:s + chunk]
            n = len(part)
            yield (np.fromiter((r[0] for r in part), dtype=np.int64, count=n),
                   np.fromiter((r[1] for r in part), dtype=np.int64, count=n),
                   np.fromiter((positions[r[1]] for r in part), dtype=np.int64, count=n),
                   [r[2] for r in part])
        return
    # The whole set (a build): a hash join, not the nested loop that stale statistics right after an import
    # choose (1M index probes plus an external sort at 1M rows); no ORDER BY, the caller takes the maximum id.
    # On PostgreSQL the rows come as a binary COPY parsed by NumPy (every record has the same length), not as
    # 1M driver rows. The planner settings are restored before anything else runs in the transaction.
    pg = session.get_bind().dialect.name == "postgresql"
    if pg:
        session.execute(text("SET LOCAL enable_nestloop = off"))
        try:
            yield from _neighbor_rows_copy(session, dataset_id, key, chunk)
        finally:
            session.execute(text("RESET enable_nestloop"))
        return
    query = (
        select(Descriptor.id, Descriptor.mesh_id, Mesh.position, Descriptor.vector)
        .join(Mesh, Mesh.id == Descriptor.mesh_id)
        .where(Descriptor.key == key, Mesh.dataset_id == dataset_id, Mesh.status == "done")
        .execution_options(yield_per=chunk)
    )
    for part in session.execute(query).partitions(chunk):
        n = len(part)
        yield (np.fromiter((r[0] for r in part), dtype=np.int64, count=n),
               np.fromiter((r[1] for r in part), dtype=np.int64, count=n),
               np.fromiter((r[2] for r in part), dtype=np.int64, count=n),
               [r[3] for r in part])


def _neighbor_rows_copy(session: Session, dataset_id: int, key: str, chunk: int):
    """The build's rows through ``COPY (SELECT ...) TO STDOUT (FORMAT BINARY)``: fixed-length records
    (int16 field count, then int32 length + value for id int8, mesh id int8, position int8, vector bytea)."""
    connection = session.connection().connection.driver_connection
    first = session.execute(
        select(func.length(Descriptor.vector)).join(Mesh, Mesh.id == Descriptor.mesh_id)
        .where(Descriptor.key == key, Mesh.dataset_id == dataset_id, Mesh.status == "done").limit(1)
    ).scalar()
    if first is None:
        return
    width = int(first)
    record = np.dtype([("nf", ">i2"), ("l0", ">i4"), ("id", ">i8"), ("l1", ">i4"), ("mesh", ">i8"),
                       ("l2", ">i4"), ("pos", ">i8"), ("l3", ">i4"), ("vec", f"V{width}")])
    sql = ("COPY (SELECT d.id::int8, d.mesh_id::int8, m.position::int8, d.vector FROM descriptors d "
           "JOIN meshes m ON m.id = d.mesh_id WHERE d.key = %s AND m.dataset_id = %s AND m.status = 'done') "
           "TO STDOUT (FORMAT BINARY)")
    header = len(_PGCOPY_HEADER)
    buf = bytearray()
    started = False
    with connection.cursor().copy(sql, (key, dataset_id)) as copy:
        for block in copy:
            buf += block
            if not started:
                if len(buf) < header:
                    continue
                del buf[:header]
                started = True
            n = len(buf) // record.itemsize
            if n >= chunk:
                yield _records(bytes(buf[:n * record.itemsize]), record, width)
                del buf[:n * record.itemsize]
    if started and len(buf) >= record.itemsize:
        n = len(buf) // record.itemsize
        yield _records(bytes(buf[:n * record.itemsize]), record, width)
        del buf[:n * record.itemsize]
    if bytes(buf) not in (b"", _PGCOPY_TRAILER):
        raise ValueError(f"unexpected COPY tail of {len(buf)} bytes (descriptor vectors of different lengths?)")


def _records(raw: bytes, record: np.dtype, width: int):
    rows = np.frombuffer(raw, dtype=record)
    if not (np.all(rows["nf"] == 4) and np.all(rows["l3"] == width)):
        raise ValueError("descriptor vectors of different lengths in one set")
    X = np.frombuffer(rows["vec"].tobytes(), dtype=_F64).reshape(rows.shape[0], width // 8)
    return rows["id"].astype(np.int64), rows["mesh"].astype(np.int64), rows["pos"].astype(np.int64), X


def neighbor_row_count(session: Session, dataset_id: int) -> int:
    """An upper bound of any key's row count in a dataset: its ``done`` shapes (one index range; sizes a new
    index file once)."""
    return int(session.scalar(
        select(func.count()).select_from(Mesh).where(Mesh.dataset_id == dataset_id, Mesh.status == "done")))


def neighbor_dataset_state(session: Session, dataset_id: int) -> tuple[int, int] | None:
    """``(version, created_at in microseconds since the epoch)`` of a dataset, None when it does not exist: an
    index file of another dataset row with the same id (a recreated or restored database) has another pair."""
    row = session.execute(select(Dataset.version, Dataset.created_at).where(Dataset.id == dataset_id)).one_or_none()
    if row is None:
        return None
    return int(row[0] or 0), int(round(row[1].timestamp() * 1e6)) if row[1] is not None else 0


def neighbor_fingerprint(session: Session, dataset_id: int, key: str) -> tuple[int, int]:
    """``(count, sum of descriptor ids)`` of the ``done`` rows of ``key``: an index holding exactly those rows
    has the same pair (the reconciliation check of the neighbour index, one aggregate in the database)."""
    row = session.execute(
        select(func.count(), func.coalesce(func.sum(Descriptor.id), 0)).select_from(Descriptor)
        .join(Mesh, Mesh.id == Descriptor.mesh_id)
        .where(Descriptor.key == key, Mesh.dataset_id == dataset_id, Mesh.status == "done")
    ).one()
    return int(row[0]), int(row[1])


def neighbor_live_rows(session: Session, descriptor_ids: Sequence[int]) -> dict[int, tuple[int, str, str | None]]:
    """``{descriptor id: (mesh id, name, label)}`` for those of ``descriptor_ids`` whose row still exists and
    whose shape is ``done`` (the others were deleted or replaced since the index saw them)."""
    ids = sorted({int(i) for i in descriptor_ids})
    if not ids:
        return {}
    if _is_postgresql(session):
        return _live_rows_pg(session, ids)
    # Two primary-key look-ups, status checked here: joined (or filtered on status) in SQL, the statistics of a
    # fresh import (meshes estimated at a few hundred rows) made the planner hash all 1M meshes (0.9 s).
    mesh_of = dict(session.execute(
        select(Descriptor.id, Descriptor.mesh_id).where(_id_in(session, Descriptor.id, ids))).all())
    if not mesh_of:
        return {}
    rows = session.execute(select(Mesh.id, Mesh.name, Mesh.label, Mesh.status)
                           .where(_id_in(session, Mesh.id, sorted(set(mesh_of.values())))))
    meshes = {m: (name, label) for m, name, label, status in rows if status == "done"}
    return {int(d): (int(m), *meshes[m]) for d, m in mesh_of.items() if m in meshes}


# Every neighbours request runs these; on PostgreSQL they go through the driver as fixed SQL (psycopg prepares
# them after a few uses): building, cache-keying and compiling the SQLAlchemy statements cost more CPU than the
# look-ups themselves (~1.5 ms of a request's ~4 ms beside the search). Same statements, same plans.
_LIVE_DESCRIPTORS_SQL = "SELECT id, mesh_id FROM descriptors WHERE id = ANY(%s)"
_LIVE_MESHES_SQL = "SELECT id, name, label, status FROM meshes WHERE id = ANY(%s)"
_REQUEST_SQL = (
    "SELECT m.dataset_id, m.name, m.label, m.status, d.vector, ds.version, ds.created_at, s.n_dims, s.n_scales, "
    "s.scales FROM meshes m JOIN datasets ds ON ds.id = m.dataset_id "
    "LEFT OUTER JOIN descriptors d ON d.mesh_id = m.id AND d.key = %(key)s "
    "LEFT OUTER JOIN descriptor_sets s ON s.dataset_id = m.dataset_id AND s.name = %(set)s "
    "WHERE m.id = %(mesh)s")


def _live_rows_pg(session: Session, ids: list[int]) -> dict[int, tuple[int, str, str | None]]:
    """:func:`neighbor_live_rows` on PostgreSQL: the same two primary-key look-ups through the driver."""
    with _driver_connection(session).cursor() as cursor:
        mesh_of = dict(cursor.execute(_LIVE_DESCRIPTORS_SQL, (ids,)).fetchall())
        if not mesh_of:
            return {}
        rows = cursor.execute(_LIVE_MESHES_SQL, (sorted(set(mesh_of.values())),)).fetchall()
    meshes = {m: (name, label) for m, name, label, status in rows if status == "done"}
    return {int(d): (int(m), *meshes[m]) for d, m in mesh_of.items() if m in meshes}


def neighbor_query_vectors(session: Session, dataset_id: int, key: str, mesh_ids: Sequence[int]
                           ) -> dict[int, tuple[bytes | None, str, str | None, str]]:
    """``{mesh id: (vector bytes or None, name, label, status)}`` for the meshes of ``mesh_ids`` that belong to
    the dataset (missing ids are absent; ``None`` when the mesh has no ``key`` descriptor)."""
    ids = sorted({int(i) for i in mesh_ids})
    if not ids:
        return {}
    # by primary key, the dataset checked here (ANDed in SQL, a fresh import's statistics scan the dataset index)
    rows = session.execute(
        select(Mesh.id, Mesh.dataset_id, Mesh.name, Mesh.label, Mesh.status, Descriptor.vector)
        .outerjoin(Descriptor, (Descriptor.mesh_id == Mesh.id) & (Descriptor.key == key))
        .where(_id_in(session, Mesh.id, ids))
    )
    return {int(m): (vec, name, label, status) for m, ds, name, label, status, vec in rows if ds == dataset_id}


def neighbor_descriptor_ids(session: Session, dataset_id: int, key: str) -> np.ndarray:
    """Sorted descriptor ids (int64) of the ``done`` rows of ``key`` (the reconciliation diff; O(N))."""
    ids = session.scalars(
        select(Descriptor.id).join(Mesh, Mesh.id == Descriptor.mesh_id)
        .where(Descriptor.key == key, Mesh.dataset_id == dataset_id, Mesh.status == "done").order_by(Descriptor.id)
    ).all()
    return np.asarray(ids, dtype=np.int64)


def neighbor_request(session: Session, mesh_id: int, key: str, set_name: str | None) -> dict | None:
    """Everything a neighbours request about one stored mesh needs, in ONE query: the mesh (dataset, name,
    label, status), its ``key`` descriptor vector (or None), its dataset's ``(version, created_us)`` and, when
    ``set_name`` is given, that imported set's ``(n_dims, n_scales, scales)`` (None when there is no such set)."""

    if _is_postgresql(session):
        with _driver_connection(session).cursor() as cursor:
            row = cursor.execute(_REQUEST_SQL, {"key": key, "set": set_name, "mesh": int(mesh_id)}).fetchone()
    else:
        query = (
            select(Mesh.dataset_id, Mesh.name, Mesh.label, Mesh.status, Descriptor.vector, Dataset.version,
                   Dataset.created_at, DescriptorSet.n_dims, DescriptorSet.n_scales, DescriptorSet.scales)
            .join(Dataset, Dataset.id == Mesh.dataset_id)
            .outerjoin(Descriptor, (Descriptor.mesh_id == Mesh.id) & (Descriptor.key == key))
            .outerjoin(DescriptorSet, (DescriptorSet.dataset_id == Mesh.dataset_id)
                       & (DescriptorSet.name == (set_name if set_name is not None else None)))
            .where(Mesh.id == mesh_id)
        )
        row = session.execute(query).first()
    if row is None:
        return None
    dataset_id, name, label, status, vector, version, created_at, n_dims, n_scales, scales = row
    created = int(round(created_at.timestamp() * 1e6)) if created_at is not None else 0
    return {"dataset_id": dataset_id, "name": name, "label": label, "status": status,
            "vector": None if vector is None else bytes(vector), "state": (int(version or 0), created),
            "set": None if n_dims is None else (int(n_dims), int(n_scales), list(scales))}


_SALIENCY_SQL = (
    "SELECT dataset_id, status, coalesce(results <> 'null'::jsonb AND results <> '{}'::jsonb, false), "
    "results -> 'saliency' -> %(kind)s FROM analyses WHERE id = %(id)s")


def neighbor_saliency(session: Session, analysis_id: int, kind: str
                      ) -> tuple[int, str, bool, list | None] | None:
    """``(dataset id, status, whether it has results, its saliency of ``kind`` or None)`` of an analysis, without
    reading the rest of its results document (a ``saliency:<id>`` request needs one vector of it); None: no such
    analysis."""
    if _is_postgresql(session):
        with _driver_connection(session).cursor() as cursor:
            return cursor.execute(_SALIENCY_SQL, {"kind": kind, "id": int(analysis_id)}).fetchone()
    analysis = session.get(Analysis, analysis_id)
    if analysis is None:
        return None
    results = analysis.results or {}
    return analysis.dataset_id, analysis.status, bool(results), (results.get("saliency") or {}).get(kind)
