"""Meshes: storing a file (content hash, upload position), look-ups, pages, status, delivery counts,
geometry, and which meshes still need their job.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable, Sequence
from datetime import datetime
from typing import Any, NamedTuple

from sqlalchemy import false, func, select, text, true, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from service.errors import DuplicateMeshError, NotFoundError
from service.storage._common import _bump_version_of_mesh, _id_in, _is_postgresql, _require
from service.storage.datasets import bump_dataset_version, delete_with_children
from service.storage.models import MESH_STATUSES, Dataset, Descriptor, Mesh, Spectrum, utcnow


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def find_mesh_by_sha(session: Session, dataset_id: int, sha256: str) -> Mesh | None:
    return session.scalar(select(Mesh).where(Mesh.dataset_id == dataset_id, Mesh.sha256 == sha256))


POSITION_ATTEMPTS = 5  # retries of a position lost to a concurrent upload


def add_mesh(
    session: Session,
    dataset: Dataset,
    data: bytes,
    *,
    name: str,
    fmt: str,
    label: str | None = None,
    n_vertices: int | None = None,
    n_faces: int | None = None,
    area: float | None = None,
    quality: dict | None = None,
    repair: dict | None = None,
    laplacian: str = "cotan",
) -> Mesh:
    """Store a mesh file as ``queued``; raises :class:`DuplicateMeshError` if its bytes are already there.

    ``position`` is the next upload index in the dataset (collections are ordered by it). Counts may be given
    when the caller already parsed the file; otherwise the compute task fills them in. ``quality``: the defect
    measurement of the file (``service.quality.measure_quality``); ``repair``: the requested repair policy
    (``RepairPolicy.to_dict()``, None = the paper's path); ``laplacian``: ``cotan`` or ``robust``.
    """
    item = NewMesh(data, name, fmt, label, n_vertices, n_faces, area, quality, repair, laplacian)
    _refuse_empty(item)
    digest = sha256_hex(data)
    existing = find_mesh_by_sha(session, dataset.id, digest)
    if existing is not None:
        raise _duplicate(item, digest, existing, dataset)
    # Concurrent uploads into one dataset must not take the same position: on PostgreSQL the dataset row is
    # locked until this transaction ends (SQLite serialises writers anyway); a lost race on the unique
    # (dataset, position) index is retried with the next free position.
    session.execute(select(Dataset.id).where(Dataset.id == dataset.id).with_for_update())
    for attempt in range(POSITION_ATTEMPTS):
        try:
            with session.begin_nested():
                mesh = _row(dataset, item, digest, _next_position(session, dataset.id))
                session.add(mesh)
            break
        except IntegrityError as exc:  # a concurrent upload of the same bytes (or the same position) won
            existing = find_mesh_by_sha(session, dataset.id, digest)
            if existing is not None:
                raise DuplicateMeshError(
                    f"{name!r} has the same content as mesh {existing.id} {existing.name!r}", existing.id
                ) from exc
            if attempt == POSITION_ATTEMPTS - 1:
                raise
    bump_dataset_version(session, dataset.id)
    return mesh


class NewMesh(NamedTuple):
    """One file for :func:`add_meshes` (the keyword arguments of :func:`add_mesh`)."""

    data: bytes
    name: str
    fmt: str
    label: str | None = None
    n_vertices: int | None = None
    n_faces: int | None = None
    area: float | None = None
    quality: dict | None = None
    repair: dict | None = None
    laplacian: str = "cotan"


def add_meshes(session: Session, dataset: Dataset, files: Sequence[NewMesh]) -> list[Mesh]:
    """Store several files as :func:`add_mesh` stores each, in order (consecutive positions in ``files``'
    order), with one duplicate look-up, one dataset lock, one position query and one version bump for all.

    Same refusals as :func:`add_mesh` (empty file, bytes already in the dataset: the first such file in order).
    Bytes repeated within ``files`` are the caller's to refuse. A lost race for the positions (another writer
    without the lock) falls back to :func:`add_mesh` file by file, which retries it."""
    files = list(files)
    if not files:
        return []
    for item in files:
        _refuse_empty(item)
    digests = [sha256_hex(item.data) for item in files]
    existing = {m.sha256: m for m in session.scalars(
        select(Mesh).where(Mesh.dataset_id == dataset.id, Mesh.sha256.in_(digests)))}
    for item, digest in zip(files, digests, strict=True):
        if digest in existing:
            raise _duplicate(item, digest, existing[digest], dataset)
    session.execute(select(Dataset.id).where(Dataset.id == dataset.id).with_for_update())
    try:
        with session.begin_nested():
            first = _next_position(session, dataset.id)
            meshes = [_row(dataset, item, digest, first + i)
                      for i, (item, digest) in enumerate(zip(files, digests, strict=True))]
            session.add_all(meshes)
    except IntegrityError:
        return [add_mesh(session, dataset, item.data, **{k: v for k, v in item._asdict().items() if k != "data"})
                for item in files]
    bump_dataset_version(session, dataset.id)
    return meshes


def _refuse_empty(item: NewMesh) -> None:
    if not item.data:
        from service.errors import EmptyFileError

        raise EmptyFileError(f"{item.name}: the file is empty; refusing to store it")


def _duplicate(item: NewMesh, digest: str, found: Mesh, dataset: Dataset) -> DuplicateMeshError:
    return DuplicateMeshError(f"{item.name!r} has the same content (sha256 {digest[:12]}...) as mesh {found.id} "
                              f"{found.name!r} in dataset {dataset.name!r}", found.id)


def _next_position(session: Session, dataset_id: int) -> int:
    """The dataset's next upload position (0 when it holds no mesh)."""
    return session.scalar(select(func.coalesce(func.max(Mesh.position) + 1, 0)).where(Mesh.dataset_id == dataset_id))


def _row(dataset: Dataset, item: NewMesh, digest: str, position: int) -> Mesh:
    """The ``queued`` row of one file at ``position``."""
    return Mesh(dataset_id=dataset.id, name=item.name, label=item.label, sha256=digest,
                format=item.fmt.lower().lstrip("."), n_vertices=item.n_vertices, n_faces=item.n_faces,
                area=item.area, data=item.data, status="queued", position=position, quality=item.quality,
                repair=item.repair, laplacian=item.laplacian)


def get_mesh(session: Session, mesh_id: int) -> Mesh | None:
    return session.get(Mesh, mesh_id)


def require_mesh(session: Session, mesh_id: int) -> Mesh:
    return _require(session, Mesh, mesh_id, "mesh")


class MeshHeader(NamedTuple):
    id: int
    name: str
    status: str
    sha256: str | None
    format: str | None


class MeshFile(NamedTuple):
    data: bytes | None  # None for a descriptor-only shape
    format: str | None
    name: str
    sha256: str | None


def _mesh_columns(session: Session, mesh_id: int, *columns) -> Any:
    """The given columns of one mesh's row; ``mesh_not_found`` (as :func:`require_mesh`) if there is none."""
    row = session.execute(select(*columns).where(Mesh.id == mesh_id)).one_or_none()
    if row is None:
        raise NotFoundError(f"mesh {mesh_id} does not exist", kind="mesh")
    return row


def mesh_header(session: Session, mesh_id: int) -> MeshHeader:
    """Identity, status and content hash of a mesh without its file; ``mesh_not_found`` if there is none."""
    return MeshHeader(*_mesh_columns(session, mesh_id, Mesh.id, Mesh.name, Mesh.status, Mesh.sha256, Mesh.format))


def mesh_file(session: Session, mesh_id: int) -> MeshFile:
    """The stored file of a mesh (``data`` None for a descriptor-only shape); ``mesh_not_found`` if there is none."""
    return MeshFile(*_mesh_columns(session, mesh_id, Mesh.data, Mesh.format, Mesh.name, Mesh.sha256))


def mesh_statuses(session: Session, mesh_ids: Sequence[int]) -> dict[int, str]:
    """``{mesh id: status}`` of the given meshes that exist."""
    return dict(session.execute(select(Mesh.id, Mesh.status).where(Mesh.id.in_(list(mesh_ids)))).all())


def class_labels(session: Session, dataset_id: int) -> list[str]:
    """The distinct class labels of a dataset's meshes, sorted."""
    return list(session.scalars(select(Mesh.label).where(Mesh.dataset_id == dataset_id, Mesh.label.is_not(None))
                                .group_by(Mesh.label).order_by(Mesh.label)))


def _mesh_filters(dataset_id: int | None, status: str | None, label: str | None, name: str | None,
                  sha256: str | None) -> list[Any]:
    if status is not None and status not in MESH_STATUSES:
        raise ValueError(f"unknown mesh status {status!r}; expected one of {MESH_STATUSES}")
    conditions = []
    for column, value in ((Mesh.dataset_id, dataset_id), (Mesh.status, status), (Mesh.label, label),
                          (Mesh.name, name), (Mesh.sha256, sha256)):
        if value is not None:
            conditions.append(column == value)
    return conditions


def list_meshes(
    session: Session,
    *,
    dataset_id: int | None = None,
    status: str | None = None,
    label: str | None = None,
    name: str | None = None,
    sha256: str | None = None,
    offset: int = 0,
    limit: int | None = 100,
    flag: str | None = None,
) -> tuple[list[Mesh], int]:
    """Meshes ordered by (dataset, position) with optional filters; returns ``(page, total matching)``.
    ``flag``: only meshes whose quality carries that defect flag."""
    if offset < 0 or (limit is not None and limit < 0):
        raise ValueError("offset and limit must be non-negative")
    conditions = _mesh_filters(dataset_id, status, label, name, sha256)
    if flag is not None:
        conditions.append(_has_flag(session, flag))
    total = session.scalar(select(func.count()).select_from(Mesh).where(*conditions)) or 0
    query = select(Mesh).where(*conditions).order_by(Mesh.dataset_id, Mesh.position).offset(offset)
    if limit is not None:
        query = query.limit(limit)
    return list(session.scalars(query)), total


def _has_flag(session: Session, flag: str):
    """``flag`` is in ``meshes.quality -> flags`` (JSONB ``?`` on PostgreSQL, ``json_each`` on SQLite)."""
    if _is_postgresql(session):
        return Mesh.quality.op("->")("flags").op("?")(flag)
    return text("EXISTS (SELECT 1 FROM json_each(meshes.quality, '$.flags') WHERE json_each.value = :flag)"
                ).bindparams(flag=flag)


def list_meshes_after(
    session: Session,
    dataset_id: int,
    *,
    after: int | None = None,
    limit: int = 100,
    status: str | None = None,
    label: str | None = None,
    name: str | None = None,
    sha256: str | None = None,
    flag: str | None = None,
) -> list[Mesh]:
    """Keyset page: up to ``limit`` meshes of the dataset with position > ``after``, in position order.

    No COUNT and no OFFSET: the cost of a page does not grow with how deep it is (the (dataset, position)
    unique index serves the range scan). The next page starts after the last returned position.
    """
    if limit < 1:
        raise ValueError("limit must be positive")
    conditions = _mesh_filters(dataset_id, status, label, name, sha256)
    if flag is not None:
        conditions.append(_has_flag(session, flag))
    if after is not None:
        conditions.append(Mesh.position > after)
    return list(session.scalars(select(Mesh).where(*conditions).order_by(Mesh.position).limit(limit)))


def mesh_ids(session: Session, dataset_id: int, *, statuses: Iterable[str] | None = None) -> list[int]:
    query = select(Mesh.id).where(Mesh.dataset_id == dataset_id).order_by(Mesh.position)
    if statuses is not None:
        query = query.where(Mesh.status.in_(list(statuses)))
    return list(session.scalars(query))


def delete_mesh(session: Session, mesh_id: int) -> None:
    """Delete a mesh and everything derived from it (spectra, descriptors: ON DELETE CASCADE)."""
    mesh = require_mesh(session, mesh_id)
    delete_with_children(session, mesh, mesh.dataset_id, (Descriptor.mesh_id, Spectrum.mesh_id))


def set_mesh_label(session: Session, mesh_id: int, label: str | None) -> Mesh:
    """Change a mesh's class label (None: unlabelled); bumps its dataset's version (neighbour answers and
    pages carry labels)."""
    mesh = require_mesh(session, mesh_id)
    mesh.label = label
    mesh.updated_at = utcnow()
    bump_dataset_version(session, mesh.dataset_id)
    session.flush()
    return mesh


def set_mesh_status(session: Session, mesh_id: int, status: str, *, error: str | None = None,
                    error_code: str | None = None) -> None:
    session.execute(update(Mesh).where(Mesh.id == mesh_id).values(**_status_values(status, error, error_code)))
    _bump_version_of_mesh(session, mesh_id)


def _status_values(status: str, error: str | None = None, error_code: str | None = None) -> dict[str, Any]:
    """The columns a change of a mesh's status sets."""
    if status not in MESH_STATUSES:
        raise ValueError(f"unknown mesh status {status!r}")
    # a lease (service/storage/leases.py) exists only while the mesh computes: any other status drops it
    lease = {} if status == "computing" else {"worker": None, "lease_expires_at": None}
    return {"status": status, "error": error, "error_code": error_code, "updated_at": utcnow(), **lease}


def queue_meshes(session: Session, mesh_ids: Sequence[int]) -> list[int]:
    """Set these meshes ``queued`` (as :func:`set_mesh_status`; ``computing`` ones are left alone) in one
    statement, bumping each dataset's version once; the ids set, in the given order. ``mesh_not_found`` if one
    does not exist."""
    ids = list(mesh_ids)
    if not ids:
        return []
    found = {row.id: row.dataset_id for row in session.execute(
        select(Mesh.id, Mesh.dataset_id).where(_id_in(session, Mesh.id, ids)))}
    for mesh_id in ids:
        if mesh_id not in found:
            raise NotFoundError(f"mesh {mesh_id} does not exist", kind="mesh")
    queued = set(session.scalars(
        update(Mesh)
        .where(_id_in(session, Mesh.id, ids), Mesh.status != "computing")
        .values(**_status_values("queued"))
        .returning(Mesh.id)
        .execution_options(synchronize_session=False)))
    for dataset_id in sorted({found[mesh_id] for mesh_id in queued}):
        bump_dataset_version(session, dataset_id)
    return [mesh_id for mesh_id in ids if mesh_id in queued]


def count_attempt(session: Session, mesh_id: int) -> int:
    """Count one more delivery of the mesh job (``meshes.attempts`` + 1, atomically in SQL); the new count."""
    session.execute(update(Mesh).where(Mesh.id == mesh_id).values(attempts=Mesh.attempts + 1))
    return int(session.scalar(select(Mesh.attempts).where(Mesh.id == mesh_id)))


def reset_attempts(session: Session, mesh_ids: Iterable[int]) -> None:
    """Forget the delivery counts of these meshes (a job that finished, or a mesh sent again on purpose)."""
    ids = list(mesh_ids)
    if ids:
        session.execute(update(Mesh).where(Mesh.id.in_(ids), Mesh.attempts != 0).values(attempts=0))


def set_mesh_geometry(session: Session, mesh_id: int, *, n_vertices: int, n_faces: int, area: float) -> None:
    session.execute(
        update(Mesh).where(Mesh.id == mesh_id).values(n_vertices=n_vertices, n_faces=n_faces, area=float(area))
    )


def mesh_bytes(session: Session, mesh_id: int) -> tuple[bytes, str, str]:
    """``(data, format, name)`` of a stored mesh."""
    row = session.execute(select(Mesh.data, Mesh.format, Mesh.name).where(Mesh.id == mesh_id)).one_or_none()
    if row is None:
        raise NotFoundError(f"no mesh with id {mesh_id}")
    return row.data, row.format, row.name


def meshes_to_compute(session: Session, dataset_id: int, keys: Sequence[str], *,
                      statuses: Iterable[str] = ("queued", "computing"),
                      stale_computing_before: datetime | None = None,
                      laplacian: str | None = None) -> list[int]:
    """Ids (position order) of meshes in ``statuses`` plus ``done`` meshes lacking any of ``keys`` (one query);
    never descriptor-only shapes (no file to compute from). ``laplacian``: only meshes set to that Laplacian
    (``keys`` are then that Laplacian's).

    ``stale_computing_before`` also selects ``computing`` meshes last touched before that time: their task can
    no longer be running (it would have hit its time limit), so its message was lost with the broker.
    """
    keys = list(dict.fromkeys(keys))
    have = (
        select(Descriptor.mesh_id, func.count().label("n"))
        .where(Descriptor.key.in_(keys))
        .group_by(Descriptor.mesh_id)
        .subquery()
    )
    n_have = func.coalesce(have.c.n, 0)
    query = (
        select(Mesh.id)
        .outerjoin(have, have.c.mesh_id == Mesh.id)
        .where(Mesh.dataset_id == dataset_id, Mesh.sha256.is_not(None))  # descriptor-only shapes: no file
        .where(Mesh.laplacian == laplacian if laplacian is not None else true())
        .where(Mesh.status.in_(list(statuses)) | ((Mesh.status == "done") & (n_have < len(keys)))
               | ((Mesh.status == "computing") & (Mesh.updated_at < stale_computing_before)
                  if stale_computing_before is not None else false()))
        .order_by(Mesh.position)
    )
    return list(session.scalars(query))
