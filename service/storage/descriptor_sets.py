"""Imported descriptor sets: writing one.

An imported set NAME of a dataset = one ``descriptor_sets`` row (shape and dimension-to-scale map) plus one
``descriptors`` row (kind "import", key NAME, vector (D,) float64) per shape. Rows are matched by shape name to
the dataset's meshes; unmatched names become descriptor-only shapes (``meshes`` rows without file: data,
format and sha256 NULL, status "done"). Writes stream in batches: PostgreSQL through COPY on the session's own
connection (same transaction), SQLite through executemany.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import numpy as np
from sqlalchemy import delete, func, insert, select
from sqlalchemy.orm import Session

from service.storage._common import (
    _F64,
    _PGCOPY_HEADER,
    _PGCOPY_TRAILER,
    IMPORT_KIND,
    _driver_connection,
    _is_postgresql,
)
from service.storage.datasets import bump_dataset_version
from service.storage.models import Dataset, Descriptor, DescriptorSet, Mesh, utcnow

IMPORT_BATCH_ROWS = 50_000  # rows per COPY / executemany batch: bounded memory, few round trips


def list_descriptor_sets(session: Session, dataset_id: int) -> list[DescriptorSet]:
    """The imported descriptor sets of a dataset, by name."""
    return list(session.scalars(
        select(DescriptorSet).where(DescriptorSet.dataset_id == dataset_id).order_by(DescriptorSet.name)))


def get_descriptor_set(session: Session, dataset_id: int, name: str) -> DescriptorSet | None:
    return session.scalar(
        select(DescriptorSet).where(DescriptorSet.dataset_id == dataset_id, DescriptorSet.name == name))


def descriptor_set_names(session: Session, dataset_id: int, names: Iterable[str]) -> set[str]:
    """Which of ``names`` are imported descriptor sets of the dataset."""
    return set(session.scalars(select(DescriptorSet.name).where(DescriptorSet.dataset_id == dataset_id,
                                                                DescriptorSet.name.in_(list(names)))))


def _match_names(session: Session, dataset_id: int, names: np.ndarray) -> np.ndarray:
    """(N,) mesh id of each name already stored in the dataset, -1 where there is none.

    A name carried by two stored meshes cannot be matched: :class:`DescriptorNameError`.
    """
    from service.errors import DescriptorNameError

    by_name: dict[str, int] = {}
    ambiguous: set[str] = set()
    for mesh_id, mesh_name in session.execute(select(Mesh.id, Mesh.name).where(Mesh.dataset_id == dataset_id)):
        if mesh_name in by_name:
            ambiguous.add(mesh_name)
        by_name[mesh_name] = mesh_id
    get = by_name.get
    ids = np.fromiter((get(n, -1) for n in names.tolist()), dtype=np.int64, count=len(names))
    if ambiguous:
        hit = [n for n in names.tolist() if n in ambiguous]
        if hit:
            raise DescriptorNameError(
                f"{len(hit)} name(s) of the file match more than one stored mesh of the dataset (e.g. {hit[0]!r}); "
                "rename those meshes or the rows")
    return ids


def _new_mesh_ids_postgresql(cursor, n: int) -> np.ndarray:
    cursor.execute("SELECT nextval(pg_get_serial_sequence('meshes', 'id')) FROM generate_series(1, %s)", (n,))
    return np.sort(np.fromiter((r[0] for r in cursor.fetchall()), dtype=np.int64, count=n))


def _copy_text(value: str | None) -> str:
    # names and labels are printable (checked): only the backslash needs escaping in COPY's text format
    if value is None:
        return "\\N"
    return value.replace("\\", "\\\\") if "\\" in value else value


def _copy_meshes_postgresql(cursor, dataset_id: int, ids: np.ndarray, names: list, labels: list,
                            positions: np.ndarray, tick: Callable[[int], None]) -> None:
    """Text COPY of the descriptor-only shapes, one joined string per batch (no per-row driver call)."""
    now = utcnow().isoformat()
    sql = ("COPY meshes (id, dataset_id, name, label, status, position, attempts, created_at, updated_at) "
           "FROM STDIN")
    tail = f"\tdone\t{{}}\t0\t{now}\t{now}\n"
    with cursor.copy(sql) as copy:
        for start in range(0, len(ids), IMPORT_BATCH_ROWS):
            stop = min(start + IMPORT_BATCH_ROWS, len(ids))
            lines = [f"{i}\t{dataset_id}\t{_copy_text(n)}\t{_copy_text(lab)}" + tail.format(p)
                     for i, n, lab, p in zip(ids[start:stop].tolist(), names[start:stop], labels[start:stop],
                                             positions[start:stop].tolist(), strict=False)]
            copy.write("".join(lines).encode("utf-8"))
            tick(stop - start)


def _copy_descriptors_postgresql(cursor, mesh_ids: np.ndarray, key: str, X: np.ndarray,
                                 tick: Callable[[int], None]) -> None:
    """Binary COPY of (mesh_id, kind, key, vector): every record has the same length, so a batch is one
    NumPy structured array written as bytes (no per-row Python work)."""
    D = X.shape[1]
    kind_b, key_b = IMPORT_KIND.encode(), key.encode("utf-8")
    record = np.dtype([
        ("nfields", ">i2"), ("l_id", ">i4"), ("mesh_id", ">i4"), ("l_kind", ">i4"), ("kind", f"S{len(kind_b)}"),
        ("l_key", ">i4"), ("key", f"S{len(key_b)}"), ("l_vec", ">i4"), ("vec", "<f8", (D,)),
    ])
    with cursor.copy("COPY descriptors (mesh_id, kind, key, vector) FROM STDIN (FORMAT BINARY)") as copy:
        copy.write(_PGCOPY_HEADER)
        for start in range(0, len(mesh_ids), IMPORT_BATCH_ROWS):
            stop = min(start + IMPORT_BATCH_ROWS, len(mesh_ids))
            batch = np.empty(stop - start, dtype=record)
            batch["nfields"] = 4
            batch["l_id"] = 4
            batch["mesh_id"] = mesh_ids[start:stop]
            batch["l_kind"] = len(kind_b)
            batch["kind"] = kind_b
            batch["l_key"] = len(key_b)
            batch["key"] = key_b
            batch["l_vec"] = 8 * D
            batch["vec"] = X[start:stop]
            copy.write(batch.tobytes())
            tick(stop - start)
        copy.write(_PGCOPY_TRAILER)


def _insert_meshes_generic(session: Session, dataset_id: int, names: list, labels: list, positions: np.ndarray,
                           tick: Callable[[int], None]) -> np.ndarray:
    now = utcnow()
    table = Mesh.__table__
    for start in range(0, len(names), IMPORT_BATCH_ROWS):
        stop = min(start + IMPORT_BATCH_ROWS, len(names))
        session.execute(insert(table), [
            {"dataset_id": dataset_id, "name": names[i], "label": labels[i], "status": "done",
             "position": int(positions[i]), "attempts": 0, "created_at": now, "updated_at": now}
            for i in range(start, stop)])
        tick(stop - start)
    if not len(names):
        return np.zeros(0, dtype=np.int64)
    rows = session.execute(
        select(Mesh.id).where(Mesh.dataset_id == dataset_id, Mesh.position >= int(positions[0]))
        .order_by(Mesh.position)).all()
    return np.asarray([r[0] for r in rows], dtype=np.int64)


def _insert_descriptors_generic(session: Session, mesh_ids: np.ndarray, key: str, X: np.ndarray,
                                tick: Callable[[int], None]) -> None:
    table = Descriptor.__table__
    for start in range(0, len(mesh_ids), IMPORT_BATCH_ROWS):
        stop = min(start + IMPORT_BATCH_ROWS, len(mesh_ids))
        session.execute(insert(table), [
            {"mesh_id": int(mesh_ids[i]), "kind": IMPORT_KIND, "key": key, "vector": X[i].astype(_F64).tobytes()}
            for i in range(start, stop)])
        tick(stop - start)


def import_descriptor_set(session: Session, dataset: Dataset, name: str, names: Any, labels: Any, X: Any,
                          scales: Any = None, *, progress: Callable[[int, int], None] | None = None,
                          n_scales: int | None = None, stats: dict | None = None) -> DescriptorSet:
    """Store an imported descriptor matrix as set ``name`` of ``dataset`` (replacing an earlier ``name``).

    ``names`` (N,) str, ``labels`` (N,) str ('' = unlabelled), ``X`` (N, D) float32/float64, ``scales`` (D,) int
    or None (pooled layout d mod D/2), all checked by :func:`service.descriptor_files.validate_descriptor_arrays`
    (a :class:`service.errors.DescriptorImportError` before anything is written). Names already stored in the
    dataset get the descriptor attached (their stored label is kept); the others become descriptor-only shapes
    at the next positions, in file order. A previous set ``name`` is deleted first, in the same transaction,
    and descriptor-only shapes left without any descriptor are removed with it: the caller's commit makes the
    replacement visible at once, a rollback leaves the previous set intact. ``progress(done, total)`` is called
    after every batch (total = shapes created + descriptor rows). ``stats``, when given, receives ``matched``
    (rows attached to stored meshes), ``created`` (new descriptor-only shapes), ``removed`` (descriptor-only
    shapes of the replaced set that the new file no longer names) and ``replaced`` (bool).
    """
    from service.descriptor_files import check_set_name, validate_descriptor_arrays

    check_set_name(name)
    checked = validate_descriptor_arrays(names, labels, X, scales, n_scales=n_scales)
    N = checked.n_shapes
    # Concurrent imports or uploads into the dataset wait for this one (positions, name matching).
    session.execute(select(Dataset.id).where(Dataset.id == dataset.id).with_for_update())

    matched = _match_names(session, dataset.id, checked.names)
    new_rows = np.flatnonzero(matched < 0)
    total = int(new_rows.size) + N
    done = 0

    def tick(n: int) -> None:
        nonlocal done
        done += n
        if progress is not None:
            progress(done, total)

    replaced = get_descriptor_set(session, dataset.id, name)
    gone = np.zeros(0, dtype=np.int64)
    if replaced is not None:
        in_dataset = select(Mesh.id).where(Mesh.dataset_id == dataset.id).scalar_subquery()
        session.execute(delete(Descriptor).where(Descriptor.key == name, Descriptor.mesh_id.in_(in_dataset)),
                        execution_options={"synchronize_session": False})
        session.delete(replaced)
        session.flush()
        # Descriptor-only shapes of the old set that neither the new file nor another set describes would be
        # left with nothing: removed. Those the new file names keep their id and position.
        orphans = np.asarray(session.scalars(
            select(Mesh.id).where(Mesh.dataset_id == dataset.id, Mesh.sha256.is_(None))
            .where(~select(Descriptor.id).where(Descriptor.mesh_id == Mesh.id).exists())).all(), dtype=np.int64)
        gone = np.setdiff1d(orphans, matched[matched >= 0])
        for start in range(0, gone.size, IMPORT_BATCH_ROWS):
            session.execute(delete(Mesh).where(Mesh.id.in_(gone[start:start + IMPORT_BATCH_ROWS].tolist())),
                            execution_options={"synchronize_session": False})

    start_position = session.scalar(
        select(func.coalesce(func.max(Mesh.position) + 1, 0)).where(Mesh.dataset_id == dataset.id))
    positions = start_position + np.arange(new_rows.size, dtype=np.int64)
    new_names = checked.names[new_rows].tolist()
    new_labels = [label or None for label in checked.labels[new_rows].tolist()]

    if _is_postgresql(session):
        cursor = _driver_connection(session).cursor()
        try:
            if new_rows.size:
                new_ids = _new_mesh_ids_postgresql(cursor, int(new_rows.size))
                _copy_meshes_postgresql(cursor, dataset.id, new_ids, new_names, new_labels, positions, tick)
                matched[new_rows] = new_ids
            _copy_descriptors_postgresql(cursor, matched, name, checked.X, tick)
        finally:
            cursor.close()
    else:
        if new_rows.size:
            matched[new_rows] = _insert_meshes_generic(session, dataset.id, new_names, new_labels, positions, tick)
        _insert_descriptors_generic(session, matched, name, checked.X, tick)

    row = DescriptorSet(dataset_id=dataset.id, name=name, source=IMPORT_KIND, n_shapes=N, n_dims=checked.n_dims,
                        n_scales=checked.n_scales, scales=[int(s) for s in checked.scales])
    session.add(row)
    session.flush()
    bump_dataset_version(session, dataset.id)
    session.expire_all()  # rows written behind the ORM's back (COPY, bulk deletes)
    if stats is not None:
        stats.update(matched=N - int(new_rows.size), created=int(new_rows.size), removed=int(gone.size),
                     replaced=replaced is not None)
    return row
