"""Repository functions: the only code that reads or writes ScaleScope rows.

Every function takes a :class:`sqlalchemy.orm.Session` and leaves committing to the caller (one unit of work
per request / task), except where a savepoint is needed to turn a unique-constraint race into a clear error.
Arrays go in and out as NumPy; the byte layout is fixed here (float64 / float32, C order, little-endian).
"""

from __future__ import annotations

import hashlib
import secrets
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Any, NamedTuple, TypeVar

import numpy as np
from sqlalchemy import any_, bindparam, delete, exists, false, func, insert, or_, select, text, true, update
from sqlalchemy.dialects.postgresql import ARRAY, BIGINT
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from service.errors import DuplicateMeshError, DuplicateNameError, NotFoundError  # noqa: F401 - re-exported
from service.storage.models import (
    MESH_STATUSES,
    ROLES,
    VISIBILITIES,
    Analysis,
    AnalysisBlock,
    ApiKey,
    Dataset,
    DatasetGrant,
    Descriptor,
    DescriptorSet,
    Figure,
    Mesh,
    Spectrum,
    utcnow,
)

_Row = TypeVar("_Row")

_F64 = np.dtype("<f8")
_F32 = np.dtype("<f4")


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def ping(session: Session) -> None:
    """One round trip to the database (readiness); raises whatever the driver raises when it is not there."""
    session.execute(text("SELECT 1")).scalar_one()


# ---------------------------------------------------------------- datasets


def get_dataset(session: Session, name: str) -> Dataset | None:
    return session.scalar(select(Dataset).where(Dataset.name == name))


def require_dataset(session: Session, name: str) -> Dataset:
    dataset = get_dataset(session, name)
    if dataset is None:
        raise NotFoundError(f"no dataset named {name!r}", kind="dataset")
    return dataset


def _require(session: Session, model: type[_Row], row_id: int, kind: str) -> _Row:
    """The row of ``model`` with primary key ``row_id``; :class:`NotFoundError` ``<kind>_not_found`` if none."""
    row = session.get(model, row_id)
    if row is None:
        raise NotFoundError(f"{kind} {row_id} does not exist", kind=kind)
    return row


def require_dataset_by_id(session: Session, dataset_id: int) -> Dataset:
    return _require(session, Dataset, dataset_id, "dataset")


def create_dataset(session: Session, name: str, *, owner_key_id: int | None = None,
                   visibility: str = "team") -> Dataset:
    """A new empty dataset; :class:`DuplicateNameError` (``duplicate_dataset``) if the name is taken, also when a
    concurrent creator wins the unique index between our check and our INSERT. ``owner_key_id`` None: the
    operator's (``service.access``)."""
    message = f"a dataset named {name!r} already exists"
    if get_dataset(session, name) is not None:
        raise DuplicateNameError(message, kind="dataset")
    try:
        with session.begin_nested():
            dataset = Dataset(name=name, owner_key_id=owner_key_id, visibility=visibility)
            session.add(dataset)
    except IntegrityError as exc:
        raise DuplicateNameError(message, kind="dataset") from exc
    return dataset


def get_or_create_dataset(session: Session, name: str) -> Dataset:
    """The dataset called ``name``, created if absent (safe against a concurrent creator)."""
    if not name or not name.strip():
        raise ValueError("a dataset name must not be empty")
    dataset = get_dataset(session, name)
    if dataset is not None:
        return dataset
    try:
        with session.begin_nested():
            dataset = Dataset(name=name)
            session.add(dataset)
    except IntegrityError:  # created by someone else between our SELECT and INSERT
        dataset = get_dataset(session, name)
        assert dataset is not None
    return dataset


def list_datasets(session: Session, *, name: str | None = None, after: int | None = None,
                  limit: int | None = None, by_id: bool = False, where: Any = None) -> list[Dataset]:
    """Datasets by name (or by id with ``by_id``; ``after`` is an id, keyset order), optionally one ``name``;
    ``where``: a clause on :class:`Dataset` (``service.access.readable_clause``: the caller's readable ones)."""
    query = select(Dataset) if where is None else select(Dataset).where(where)
    if name is not None:
        query = query.where(Dataset.name == name)
    if after is not None:
        query = query.where(Dataset.id > after)
    query = query.order_by(Dataset.id if by_id or after is not None else Dataset.name)
    if limit is not None:
        query = query.limit(limit)
    return list(session.scalars(query))


def get_dataset_by_id(session: Session, dataset_id: int) -> Dataset | None:
    return session.get(Dataset, dataset_id)


def dataset_names(session: Session, where: Any = None) -> dict[int, str]:
    """``{dataset id: name}`` of every dataset (``where``: only those matching a clause on :class:`Dataset`)."""
    query = select(Dataset.id, Dataset.name)
    return dict(session.execute(query if where is None else query.where(where)).all())


def delete_dataset(session: Session, dataset_id: int) -> None:
    """Delete a dataset and everything in it (meshes, spectra, descriptors, sets, analyses, figures, grants: ON
    DELETE CASCADE). Its version is bumped first, so a cache that still holds its id sees a change."""
    dataset = require_dataset_by_id(session, dataset_id)
    bump_dataset_version(session, dataset_id)
    meshes = select(Mesh.id).where(Mesh.dataset_id == dataset_id)
    analyses = select(Analysis.id).where(Analysis.dataset_id == dataset_id)
    # explicit deletes, children first (as delete_mesh): one statement per table instead of the ORM's per row
    session.execute(delete(Descriptor).where(Descriptor.mesh_id.in_(meshes)))
    session.execute(delete(Spectrum).where(Spectrum.mesh_id.in_(meshes)))
    session.execute(delete(Figure).where(Figure.analysis_id.in_(analyses)))
    session.execute(delete(AnalysisBlock).where(AnalysisBlock.analysis_id.in_(analyses)))
    session.execute(delete(Analysis).where(Analysis.dataset_id == dataset_id))
    session.execute(delete(DescriptorSet).where(DescriptorSet.dataset_id == dataset_id))
    session.execute(delete(DatasetGrant).where(DatasetGrant.dataset_id == dataset_id))
    session.execute(delete(Mesh).where(Mesh.dataset_id == dataset_id))
    session.delete(dataset)
    session.flush()


def set_dataset_access(session: Session, dataset: Dataset, *, visibility: str | None = None,
                       owner_key_id: Any = ...) -> Dataset:
    """Change a dataset's visibility (``team`` | ``private``) and/or owner (a key id, None = the operator)."""
    if visibility is not None:
        if visibility not in VISIBILITIES:
            raise ValueError(f"visibility must be one of {', '.join(VISIBILITIES)}, not {visibility!r}")
        dataset.visibility = visibility
    if owner_key_id is not ...:
        dataset.owner_key_id = owner_key_id
    session.flush()
    return dataset


def grant_dataset(session: Session, dataset_id: int, key_id: int) -> bool:
    """Share the dataset with a key; False when it already was (idempotent)."""
    if session.get(DatasetGrant, (dataset_id, key_id)) is not None:
        return False
    try:
        with session.begin_nested():
            session.add(DatasetGrant(dataset_id=dataset_id, key_id=key_id))
    except IntegrityError:  # a concurrent grant of the same pair
        return False
    return True


def revoke_grant(session: Session, dataset_id: int, key_id: int) -> bool:
    """Unshare; False when there was no such grant."""
    result = session.execute(delete(DatasetGrant).where(DatasetGrant.dataset_id == dataset_id,
                                                        DatasetGrant.key_id == key_id))
    return bool(result.rowcount)


def dataset_grants(session: Session, dataset_id: int) -> list[tuple[str, str, datetime]]:
    """``(key name, role, granted at)`` of every key the dataset is shared with, by name."""
    rows = session.execute(select(ApiKey.name, ApiKey.role, DatasetGrant.created_at)
                           .join(DatasetGrant, DatasetGrant.key_id == ApiKey.id)
                           .where(DatasetGrant.dataset_id == dataset_id).order_by(ApiKey.name))
    return [tuple(r) for r in rows]


def key_names(session: Session, key_ids: Iterable[int | None]) -> dict[int, str]:
    """``{key id: name}`` of the given keys (owners of datasets)."""
    ids = sorted({i for i in key_ids if i is not None})
    if not ids:
        return {}
    return dict(session.execute(select(ApiKey.id, ApiKey.name).where(ApiKey.id.in_(ids))).all())


def dataset_standing(session: Session, dataset_id: int, key_id: int | None) -> tuple[int | None, str, bool] | None:
    """``(owner key id, visibility, whether key_id holds a grant)`` of a dataset in one query (None: no such
    dataset); what ``service.access`` decides from."""
    granted = (exists().where(DatasetGrant.dataset_id == Dataset.id, DatasetGrant.key_id == key_id)
               if key_id is not None else false())
    row = session.execute(select(Dataset.owner_key_id, Dataset.visibility, granted)
                          .where(Dataset.id == dataset_id)).one_or_none()
    return None if row is None else (row[0], row[1], bool(row[2]))


def readable_datasets_clause(key_id: int | None, *, every: bool = False) -> Any:
    """A WHERE clause on :class:`Dataset`: team datasets, and those ``key_id`` owns or holds a grant on (``every``:
    all of them, an admin's view)."""
    if every:
        return true()
    clause = Dataset.visibility == "team"
    if key_id is not None:
        granted = exists().where(DatasetGrant.dataset_id == Dataset.id, DatasetGrant.key_id == key_id)
        clause = or_(clause, Dataset.owner_key_id == key_id, granted)
    return clause


def dataset_ids_where(session: Session, where: Any) -> set[int]:
    """Ids of the datasets matching a clause on :class:`Dataset`."""
    return set(session.scalars(select(Dataset.id).where(where)))


def dataset_status_counts(session: Session, dataset_id: int) -> dict[str, int]:
    """``{status: count}`` for every mesh status (zeros included)."""
    rows = session.execute(
        select(Mesh.status, func.count()).where(Mesh.dataset_id == dataset_id).group_by(Mesh.status)
    ).all()
    counts = {status: 0 for status in MESH_STATUSES}
    counts.update({status: n for status, n in rows})
    return counts


# ---------------------------------------------------------------- meshes


def bump_dataset_version(session: Session, dataset_id: int) -> None:
    """Mark the dataset's shapes or descriptors as changed (caches compare ``datasets.version``).

    Every repository function that adds, deletes or changes the status of a shape, or writes descriptors,
    calls this inside the same transaction, so a reader that sees the new version sees the change too.
    """
    session.execute(update(Dataset).where(Dataset.id == dataset_id).values(version=Dataset.version + 1))


def _bump_version_of_mesh(session: Session, mesh_id: int) -> None:
    dataset_id = select(Mesh.dataset_id).where(Mesh.id == mesh_id).scalar_subquery()
    session.execute(update(Dataset).where(Dataset.id == dataset_id).values(version=Dataset.version + 1))


def dataset_version(session: Session, dataset_id: int) -> int | None:
    """The dataset's change counter (None when there is no such dataset)."""
    return session.scalar(select(Dataset.version).where(Dataset.id == dataset_id))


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
    if not data:
        from service.errors import EmptyFileError

        raise EmptyFileError(f"{name}: the file is empty; refusing to store it")
    digest = sha256_hex(data)
    existing = find_mesh_by_sha(session, dataset.id, digest)
    if existing is not None:
        raise DuplicateMeshError(
            f"{name!r} has the same content (sha256 {digest[:12]}...) as mesh {existing.id} "
            f"{existing.name!r} in dataset {dataset.name!r}",
            existing.id,
        )
    # Concurrent uploads into one dataset must not take the same position: on PostgreSQL the dataset row is
    # locked until this transaction ends (SQLite serialises writers anyway); a lost race on the unique
    # (dataset, position) index is retried with the next free position.
    session.execute(select(Dataset.id).where(Dataset.id == dataset.id).with_for_update())
    for attempt in range(POSITION_ATTEMPTS):
        try:
            with session.begin_nested():
                position = session.scalar(
                    select(func.coalesce(func.max(Mesh.position) + 1, 0)).where(Mesh.dataset_id == dataset.id)
                )
                mesh = Mesh(
                    dataset_id=dataset.id,
                    name=name,
                    label=label,
                    sha256=digest,
                    format=fmt.lower().lstrip("."),
                    n_vertices=n_vertices,
                    n_faces=n_faces,
                    area=area,
                    data=data,
                    status="queued",
                    position=position,
                    quality=quality,
                    repair=repair,
                    laplacian=laplacian,
                )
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
    bump_dataset_version(session, mesh.dataset_id)
    session.execute(delete(Descriptor).where(Descriptor.mesh_id == mesh_id))
    session.execute(delete(Spectrum).where(Spectrum.mesh_id == mesh_id))
    session.delete(mesh)
    session.flush()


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
    if status not in MESH_STATUSES:
        raise ValueError(f"unknown mesh status {status!r}")
    # a lease (service/storage/leases.py) exists only while the mesh computes: any other status drops it
    lease = {} if status == "computing" else {"worker": None, "lease_expires_at": None}
    session.execute(
        update(Mesh)
        .where(Mesh.id == mesh_id)
        .values(status=status, error=error, error_code=error_code, updated_at=utcnow(), **lease)
    )
    _bump_version_of_mesh(session, mesh_id)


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


# ---------------------------------------------------------------- mesh quality, repair and Laplacian (issue 24)


def set_mesh_quality(session: Session, mesh_id: int, quality: dict | None) -> None:
    """Store the defect measurement of a mesh's file (``service.quality.measure_quality``)."""
    session.execute(update(Mesh).where(Mesh.id == mesh_id).values(quality=quality))


def set_mesh_repair_log(session: Session, mesh_id: int, repair_log: dict | None) -> None:
    """What repair changed on the geometry the spectrum was computed on (None: not repaired)."""
    session.execute(update(Mesh).where(Mesh.id == mesh_id).values(repair_log=repair_log))


def set_compute_options(session: Session, mesh_ids: Sequence[int], *, repair: Any = ...,
                        laplacian: str | None = None) -> list[int]:
    """Ask for another repair policy (``repair``: a policy dict or None = the paper's path; ``...`` = unchanged)
    and/or Laplacian for these meshes; returns the ids whose options changed (they are ``queued`` again).

    A changed policy changes the geometry: the mesh's spectra and computed descriptors are deleted (imported sets
    stay). A changed Laplacian alone keeps them: both Laplacians' descriptors live side by side (different keys)."""
    ids = list(mesh_ids)
    if not ids or (repair is ... and laplacian is None):
        return []
    rows = session.execute(select(Mesh.id, Mesh.repair, Mesh.laplacian, Mesh.dataset_id)
                           .where(Mesh.id.in_(ids), Mesh.sha256.is_not(None))).all()
    changed, regeometry = [], []
    for mesh_id, stored_repair, stored_laplacian, _ in rows:
        new_repair = stored_repair if repair is ... else repair
        if new_repair != stored_repair:
            regeometry.append(mesh_id)
        if new_repair != stored_repair or (laplacian is not None and laplacian != stored_laplacian):
            changed.append(mesh_id)
    if not changed:
        return []
    if regeometry:
        session.execute(delete(Descriptor).where(Descriptor.mesh_id.in_(regeometry), Descriptor.kind != IMPORT_KIND))
        session.execute(delete(Spectrum).where(Spectrum.mesh_id.in_(regeometry)))
    values: dict[str, Any] = {"status": "queued", "error": None, "error_code": None, "attempts": 0,
                              "updated_at": utcnow()}
    if repair is not ...:
        values.update(repair=repair, repair_log=None)
    if laplacian is not None:
        values["laplacian"] = laplacian
    session.execute(update(Mesh).where(Mesh.id.in_(changed)).values(**values))
    for dataset_id in {row[3] for row in rows if row[0] in set(changed)}:
        bump_dataset_version(session, dataset_id)
    return changed


def set_dataset_defaults(session: Session, dataset: Dataset, *, repair: Any = ...,
                         laplacian: str | None = None) -> Dataset:
    """The repair policy (dict, None = the paper's path; ``...`` unchanged) and Laplacian new uploads take."""
    if repair is not ...:
        dataset.repair = repair
    if laplacian is not None:
        dataset.laplacian = laplacian
    session.flush()
    return dataset


def mesh_quality_rows(session: Session, mesh_ids: Sequence[int]) -> dict[int, tuple[dict | None, dict | None, str]]:
    """``{mesh id: (quality, repair_log, laplacian)}`` of the given meshes (one query)."""
    ids = list(mesh_ids)
    if not ids:
        return {}
    rows = session.execute(select(Mesh.id, Mesh.quality, Mesh.repair_log, Mesh.laplacian)
                           .where(_id_in(session, Mesh.id, ids)))
    return {int(i): (q, r, lap) for i, q, r, lap in rows}


def failures_by_code(session: Session, dataset_ids: Sequence[int]) -> dict[str, tuple[int, str]]:
    """``{error code: (failed meshes, the message of the first one)}`` over the given datasets."""
    out: dict[str, tuple[int, str]] = {}
    rows = session.execute(select(Mesh.error_code, Mesh.name, Mesh.error)
                           .where(Mesh.dataset_id.in_(list(dataset_ids)), Mesh.status == "failed")
                           .order_by(Mesh.dataset_id, Mesh.position))
    for code, name, error in rows:
        code = code or "mesh_invalid"
        n, example = out.get(code, (0, error if name in (error or "") else f"{name}: {error}"))
        out[code] = (n + 1, example)
    return out


def quality_summary(session: Session, dataset_id: int) -> dict[str, Any]:
    """A dataset's defects at a glance: ``n_meshes`` (with a file), ``n_measured``, ``n_flagged``, ``counts``
    {flag: meshes}, ``repair_requested``, ``repaired`` (meshes whose repair changed something), ``laplacian``
    {cotan, robust} and ``failed`` {error code: meshes}."""
    rows = session.execute(select(Mesh.quality, Mesh.repair, Mesh.repair_log, Mesh.laplacian, Mesh.status,
                                  Mesh.error_code)
                           .where(Mesh.dataset_id == dataset_id, Mesh.sha256.is_not(None)))
    out: dict[str, Any] = {"n_meshes": 0, "n_measured": 0, "n_flagged": 0, "counts": {}, "repair_requested": 0,
                           "repaired": 0, "laplacian": {"cotan": 0, "robust": 0}, "failed": {}}
    for quality, repair, repair_log, laplacian, status, error_code in rows:
        out["n_meshes"] += 1
        out["laplacian"][laplacian] = out["laplacian"].get(laplacian, 0) + 1
        out["repair_requested"] += repair is not None
        out["repaired"] += bool(repair_log and any(step.get("changed") for step in repair_log.get("steps", [])))
        if status == "failed":
            out["failed"][error_code or "mesh_invalid"] = out["failed"].get(error_code or "mesh_invalid", 0) + 1
        if quality is None:
            continue
        out["n_measured"] += 1
        flags = quality.get("flags") or []
        out["n_flagged"] += bool(flags)
        for flag in flags:
            out["counts"][flag] = out["counts"].get(flag, 0) + 1
    out["counts"] = dict(sorted(out["counts"].items()))
    out["failed"] = dict(sorted(out["failed"].items()))
    return out


# ---------------------------------------------------------------- spectra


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


# ---------------------------------------------------------------- descriptors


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


# ---------------------------------------------------------------- analyses


def create_analysis(session: Session, dataset: Dataset, parameters: Mapping[str, Any], *,
                    owner_key_id: int | None = None) -> Analysis:
    """A queued analysis; ``owner_key_id`` the key that started it (None: the operator)."""
    analysis = Analysis(dataset_id=dataset.id, parameters=dict(parameters), status="queued", progress=0.0,
                        owner_key_id=owner_key_id)
    session.add(analysis)
    session.flush()
    return analysis


def get_analysis(session: Session, analysis_id: int) -> Analysis | None:
    return session.get(Analysis, analysis_id)


def require_analysis(session: Session, analysis_id: int) -> Analysis:
    return _require(session, Analysis, analysis_id, "analysis")


def _analysis_filters(query, dataset_id: int | None, status: str | None):
    if dataset_id is not None:
        query = query.where(Analysis.dataset_id == dataset_id)
    if status is not None:
        query = query.where(Analysis.status == status)
    return query


def list_analyses(session: Session, dataset_id: int | None = None, status: str | None = None) -> list[Analysis]:
    return list(session.scalars(_analysis_filters(select(Analysis).order_by(Analysis.id), dataset_id, status)))


ANALYSIS_SUMMARY_COLUMNS = (Analysis.id, Analysis.dataset_id, Analysis.status, Analysis.stage, Analysis.progress,
                            Analysis.parameters, Analysis.error, Analysis.created_at, Analysis.finished_at)


def analysis_summaries(session: Session, dataset_id: int | None = None, status: str | None = None,
                       where: Any = None) -> list[Any]:
    """Rows of :data:`ANALYSIS_SUMMARY_COLUMNS` (no results document, no report), newest first (``where``: only
    analyses of the datasets matching a clause on :class:`Dataset`)."""
    query = select(*ANALYSIS_SUMMARY_COLUMNS).order_by(Analysis.id.desc())
    if where is not None:
        query = query.where(Analysis.dataset_id.in_(select(Dataset.id).where(where)))
    return list(session.execute(_analysis_filters(query, dataset_id, status)))


def analyses_by_id(session: Session, analysis_ids: Sequence[int]) -> dict[int, Analysis]:
    """``{id: analysis}`` of the given analyses that exist."""
    return {a.id: a for a in session.scalars(select(Analysis).where(Analysis.id.in_(list(analysis_ids))))}


def latest_analysis(session: Session, dataset_id: int, parameters: Mapping[str, Any] | None = None,
                    status: str | None = "done") -> Analysis | None:
    """The newest analysis of a dataset (optionally with exactly these parameters and this status)."""
    for analysis in reversed(list_analyses(session, dataset_id, status)):
        if parameters is None or analysis.parameters == dict(parameters):
            return analysis
    return None


def delete_analysis(session: Session, analysis_id: int) -> None:
    """Delete an analysis with its figures and block rows (its dataset's version is bumped: pages refresh)."""
    analysis = require_analysis(session, analysis_id)
    bump_dataset_version(session, analysis.dataset_id)
    session.execute(delete(Figure).where(Figure.analysis_id == analysis_id))
    session.execute(delete(AnalysisBlock).where(AnalysisBlock.analysis_id == analysis_id))
    session.delete(analysis)
    session.flush()


def set_analysis_progress(session: Session, analysis_id: int, *, stage: str | None = None,
                          progress: float | None = None, status: str | None = None) -> None:
    values: dict[str, Any] = {}
    if stage is not None:
        values["stage"] = stage
    if progress is not None:
        values["progress"] = min(1.0, max(0.0, float(progress)))
    if status is not None:
        values["status"] = status
    if values:
        session.execute(update(Analysis).where(Analysis.id == analysis_id).values(**values))


def replace_figures(session: Session, analysis_id: int, figures: Mapping[str, bytes]) -> None:
    """Delete-then-insert the figures of an analysis (a rerun leaves one set)."""
    session.execute(delete(Figure).where(Figure.analysis_id == analysis_id))
    session.add_all(Figure(analysis_id=analysis_id, name=name, png=png) for name, png in figures.items())
    session.flush()


def figure_png(session: Session, analysis_id: int, name: str) -> bytes | None:
    return session.scalar(select(Figure.png).where(Figure.analysis_id == analysis_id, Figure.name == name))


def figure_names(session: Session, analysis_id: int) -> list[str]:
    return list(session.scalars(select(Figure.name).where(Figure.analysis_id == analysis_id).order_by(Figure.name)))


def analysis_parts(session: Session, parts: Sequence[str], ids: Sequence[int] | None = None,
                   dataset_ids: Iterable[int] | None = None) -> list[dict[str, Any]]:
    """One dict per analysis, newest first: its columns (no results document) and the named top-level parts of
    its results (e.g. ``retrieval``, ``claims``; None when absent), selected in SQL so the document's curves and
    per-query numbers are never loaded. ``ids`` / ``dataset_ids``: only those analyses / datasets."""
    columns = [Analysis.id, Analysis.dataset_id, Analysis.status, Analysis.stage, Analysis.progress,
               Analysis.parameters, Analysis.created_at, Analysis.finished_at, Analysis.timings]
    query = select(*columns, *[Analysis.results[p].label(p) for p in parts]).order_by(Analysis.id.desc())
    if ids is not None:
        query = query.where(Analysis.id.in_(list(ids)))
    if dataset_ids is not None:
        query = query.where(Analysis.dataset_id.in_(sorted(dataset_ids)))
    return [dict(row._mapping) for row in session.execute(query)]


def eigenvalue_samples(session: Session, dataset_id: int, K: int, limit: int = 200) -> list[np.ndarray]:
    """The stored eigenvalues (k,) of up to ``limit`` spectra of a dataset with at least K eigenpairs."""
    query = (select(Spectrum.eigenvalues).join(Mesh, Mesh.id == Spectrum.mesh_id)
             .where(Mesh.dataset_id == dataset_id, Spectrum.k >= K).limit(limit))
    return [np.frombuffer(blob, dtype=_F64) for (blob,) in session.execute(query)]


def figure_sizes(session: Session, analysis_id: int) -> list[tuple[str, int]]:
    """``(name, bytes)`` of every stored report file of an analysis, by name (sizes from the database: no bytes
    are loaded)."""
    query = select(Figure.name, func.length(Figure.png)).where(Figure.analysis_id == analysis_id)
    return [(name, int(size or 0)) for name, size in session.execute(query.order_by(Figure.name))]


# ---------------------------------------------------------------- API keys


def hash_api_key(plaintext: str) -> str:
    return hashlib.sha256(plaintext.encode("utf-8")).hexdigest()


def create_api_key(session: Session, name: str, role: str = "writer") -> tuple[ApiKey, str]:
    """Create a key called ``name`` with ``role`` (reader | writer | admin); returns ``(row, plaintext)`` — the
    plaintext is never stored."""
    if role not in ROLES:
        raise ValueError(f"role must be one of {', '.join(ROLES)}, not {role!r}")
    if get_api_key_by_name(session, name) is not None:
        raise DuplicateNameError(f"an API key named {name!r} already exists", kind="api_key")
    plaintext = "ss_" + secrets.token_urlsafe(32)
    row = ApiKey(name=name, key_hash=hash_api_key(plaintext), prefix=plaintext[:8], role=role)
    session.add(row)
    session.flush()
    return row, plaintext


def get_api_key_by_name(session: Session, name: str) -> ApiKey | None:
    return session.scalar(select(ApiKey).where(ApiKey.name == name))


def get_api_key_by_hash(session: Session, key_hash: str) -> ApiKey | None:
    """The key (revoked or not) whose sha256 hex is ``key_hash``, else None."""
    return session.scalar(select(ApiKey).where(ApiKey.key_hash == key_hash))


def find_active_api_key(session: Session, plaintext: str) -> ApiKey | None:
    """The non-revoked key whose hash matches ``plaintext``, else None."""
    return session.scalar(
        select(ApiKey).where(ApiKey.key_hash == hash_api_key(plaintext), ApiKey.revoked_at.is_(None))
    )


def list_api_keys(session: Session) -> list[ApiKey]:
    return list(session.scalars(select(ApiKey).order_by(ApiKey.id)))


def require_api_key(session: Session, name: str) -> ApiKey:
    row = get_api_key_by_name(session, name)
    if row is None:
        raise NotFoundError(f"no API key named {name!r}", kind="api_key")
    return row


def set_api_key_role(session: Session, name: str, role: str) -> ApiKey:
    """Change a key's role (its datasets stay its own; a reader owner can no longer write or share them)."""
    if role not in ROLES:
        raise ValueError(f"role must be one of {', '.join(ROLES)}, not {role!r}")
    row = require_api_key(session, name)
    row.role = role
    session.flush()
    return row


def revoke_api_key(session: Session, name: str) -> ApiKey:
    row = get_api_key_by_name(session, name)
    if row is None:
        raise NotFoundError(f"no API key named {name!r}")
    if row.revoked_at is None:
        row.revoked_at = utcnow()
        session.flush()
    return row


def solvers_used(session: Session, mesh_ids: Sequence[int]) -> dict[str, int]:
    """``{solver name: number of spectra}`` over the given meshes (one query)."""
    if not mesh_ids:
        return {}
    rows = session.execute(
        select(Spectrum.solver, func.count()).where(Spectrum.mesh_id.in_(list(mesh_ids))).group_by(Spectrum.solver)
    ).all()
    return {solver: n for solver, n in sorted(rows)}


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


# ================================================================ imported descriptor sets
#
# An imported set NAME of a dataset = one ``descriptor_sets`` row (shape and dimension-to-scale map) plus one
# ``descriptors`` row (kind "import", key NAME, vector (D,) float64) per shape. Rows are matched by shape name to
# the dataset's meshes; unmatched names become descriptor-only shapes (``meshes`` rows without file: data,
# format and sha256 NULL, status "done"). Writes stream in batches: PostgreSQL through COPY on the session's own
# connection (same transaction), SQLite through executemany.

IMPORT_BATCH_ROWS = 50_000  # rows per COPY / executemany batch: bounded memory, few round trips
IMPORT_KIND = "import"
_PGCOPY_HEADER = b"PGCOPY\n\xff\r\n\x00" + (0).to_bytes(4, "big") + (0).to_bytes(4, "big")
_PGCOPY_TRAILER = (-1).to_bytes(2, "big", signed=True)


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


def _is_postgresql(session: Session) -> bool:
    return session.get_bind().dialect.name == "postgresql"


def _id_in(session: Session, column, ids: list[int]):
    """``column IN ids`` for a long sorted id list: one array parameter on PostgreSQL (``= ANY``; an expanded
    IN of 1,100 parameters costs ~25 ms to bind and parse), the expanded IN elsewhere."""
    if _is_postgresql(session):
        return column == any_(bindparam(None, ids, type_=ARRAY(BIGINT)))
    return column.in_(ids)


def _driver_connection(session: Session):
    """The DBAPI (psycopg) connection under the session, inside the session's current transaction."""
    session.flush()
    return session.connection().connection.driver_connection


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


def _builtin_params(name: str, *, K: int | None, T: int | None, hks_c: str | None, wks_sigma: str | None):
    """``DescriptorParams`` for a built-in key (``HKS/K100/T32/c=4pi2``) or bare family name (``HKS``)."""
    from service.descriptors import DescriptorParams

    if "/" in name:
        return DescriptorParams.from_key(name)
    from service.descriptors import stored_T

    if T is None:  # SIHKS and ShapeDNA: the stored families' own number of scales
        T = stored_T(name, K or DescriptorParams("ShapeDNA").K)
    options = {k: v for k, v in (("K", K), ("T", T), ("hks_c", hks_c), ("wks_sigma", wks_sigma)) if v is not None}
    return DescriptorParams(name, **options)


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
                               T: int | None = None, hks_c: str | None = None,
                               wks_sigma: str | None = None) -> DescriptorSetMatrix:
    """The (N, D) matrix of descriptor ``name`` over a dataset with its scale map, rows in position order.

    ``name`` is an imported set's NAME (every shape carrying it, whatever the mesh status) or a built-in key
    (``HKS/K100/T32/c=4pi2``, ``SIHKS/...``, ``ShapeDNA/...``) or bare family name (``HKS``, ``WKS``, ``SIHKS``,
    ``ShapeDNA``: ``K``/``T``/``hks_c``/``wks_sigma`` or the family's defaults), then only ``done`` meshes.
    Scales: the imported set's map, or :func:`service.descriptors.scale_map` of the family.
    Raises :class:`NotFoundError` for a NAME that is neither imported nor built in.
    On PostgreSQL one statement aggregates the rows server-side into groups of consecutive positions (bytea of
    ids, positions and vectors, separated names and labels) parsed with ``np.frombuffer``: no per-row objects.
    """
    imported = get_descriptor_set(session, dataset_id, name)
    if imported is not None:
        key, statuses, scales = name, None, np.asarray(imported.scales, dtype=np.int64)
    else:
        from service.descriptors import scale_map

        try:
            params = _builtin_params(name, K=K, T=T, hks_c=hks_c, wks_sigma=wks_sigma)
        except ValueError as exc:
            raise NotFoundError(f"dataset {dataset_id} has no descriptor {name!r} (neither an imported set nor a "
                                f"built-in descriptor: {exc})") from exc
        key, statuses, scales = params.key, ("done",), scale_map(params)

    D = int(scales.size)
    loaded = _read_matrix_postgresql(session, dataset_id, key, statuses, D) if _is_postgresql(session) else None
    if loaded is None:
        loaded = _read_matrix_generic(session, dataset_id, key, statuses, D)
    ids, positions, X, names, labels = loaded
    return DescriptorSetMatrix(mesh_ids=ids, positions=positions, names=names, labels=labels, X=X, scales=scales)

# ---------------------------------------------------------------------------------------------------------------
# Neighbour index: the row streams and look-ups of service/neighbors.py.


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
    from service.storage.models import DescriptorSet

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
    created = int(round(row.created_at.timestamp() * 1e6)) if row.created_at is not None else 0
    return {"dataset_id": row.dataset_id, "name": row.name, "label": row.label, "status": row.status,
            "vector": row.vector, "state": (int(row.version or 0), created),
            "set": None if row.n_dims is None else (int(row.n_dims), int(row.n_scales), list(row.scales))}


# ================================================================ read models of the API (one statement each)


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


# ---------------------------------------------------------------- analysis blocks (workers/blocks.py's scratch rows)
def insert_block(session: Session, values: dict[str, Any]) -> bool:
    """Insert one ``analysis_blocks`` row unless (run, round, block) exists; True when this call stored it (a
    redelivered block is counted once)."""
    if session.get_bind().dialect.name == "postgresql":
        from sqlalchemy.dialects.postgresql import insert as dialect_insert
    else:
        from sqlalchemy.dialects.sqlite import insert as dialect_insert
    stmt = dialect_insert(AnalysisBlock).values(**values).on_conflict_do_nothing(
        index_elements=["run", "round", "block"])
    return bool(session.execute(stmt).rowcount)


def add_block(session: Session, **values: Any) -> None:
    session.add(AnalysisBlock(**values))


def block_errors(session: Session, run: str, round_: int) -> list[tuple[int, str | None]]:
    """(block, error or None) of every stored block of one round."""
    return [(b, e) for b, e in session.execute(
        select(AnalysisBlock.block, AnalysisBlock.error)
        .where(AnalysisBlock.run == run, AnalysisBlock.round == round_))]


def block_payloads(session: Session, run: str, round_: int) -> dict[int, bytes]:
    return dict(session.execute(select(AnalysisBlock.block, AnalysisBlock.payload)
                                .where(AnalysisBlock.run == run, AnalysisBlock.round == round_)).all())


def block_payload(session: Session, run: str, round_: int, block: int) -> bytes | None:
    return session.scalar(select(AnalysisBlock.payload).where(
        AnalysisBlock.run == run, AnalysisBlock.round == round_, AnalysisBlock.block == block))


def last_block_heartbeat(session: Session, analysis_id: int, round_: int) -> datetime | None:
    """The newest heartbeat of an analysis' rows of ``round_`` (timezone-aware UTC; SQLite returns naive UTC)."""
    from datetime import UTC

    last = session.scalar(select(func.max(AnalysisBlock.heartbeat)).where(
        AnalysisBlock.analysis_id == analysis_id, AnalysisBlock.round == round_))
    return last.replace(tzinfo=UTC) if last is not None and last.tzinfo is None else last


def beat_blocks(session: Session, run: str, round_: int) -> None:
    session.execute(update(AnalysisBlock).where(AnalysisBlock.run == run, AnalysisBlock.round == round_)
                    .values(heartbeat=utcnow()))


def delete_block_run(session: Session, run: str) -> None:
    session.execute(delete(AnalysisBlock).where(AnalysisBlock.run == run))


def delete_analysis_blocks(session: Session, analysis_id: int) -> None:
    session.execute(delete(AnalysisBlock).where(AnalysisBlock.analysis_id == analysis_id))


def lock_analysis(session: Session, analysis_id: int) -> None:
    """Hold the analysis row's lock until the transaction ends (concurrent deliveries serialise on it)."""
    session.execute(select(Analysis.id).where(Analysis.id == analysis_id).with_for_update())


def blocks_per_worker(session: Session, run: str, above_round: int) -> dict[str, int]:
    """{worker: blocks it stored} over the rounds after ``above_round`` of one run."""
    return dict(session.execute(select(AnalysisBlock.worker, func.count())
                                .where(AnalysisBlock.run == run, AnalysisBlock.round > above_round)
                                .group_by(AnalysisBlock.worker)).all())


# ---------------------------------------------------------------- reuse of a computation stored for the same bytes


def reusable_source(session: Session, mesh: Mesh, k_max: int, laplacian: str) -> int | None:
    """A finished mesh of ANY dataset with the same bytes (sha256), the same Laplacian and repair policy, holding
    the (k_max, laplacian) spectrum: its id (the oldest), or None. Its spectrum and descriptors are those this
    mesh's job would compute (the pipeline is deterministic in the bytes and these parameters)."""
    if mesh.sha256 is None:
        return None
    rows = session.execute(
        select(Mesh.id, Mesh.repair).join(Spectrum, Spectrum.mesh_id == Mesh.id)
        .where(Mesh.sha256 == mesh.sha256, Mesh.id != mesh.id, Mesh.status == "done", Mesh.laplacian == laplacian,
               Spectrum.k_max == k_max, Spectrum.laplacian == laplacian)
        .order_by(Mesh.id))
    return next((source for source, repair in rows if (repair or None) == (mesh.repair or None)), None)


def copy_computation(session: Session, source_id: int, target_id: int, *, k_max: int, laplacian: str) -> set[str]:
    """Copy the (k_max, laplacian) spectrum and every built-in descriptor of mesh ``source_id`` to ``target_id``
    (database-side INSERT ... SELECT: no bytes through Python; the copy keeps the solve's solver, seconds and
    certificate), with the geometry and, where the target has none, the quality and repair log. Rows the target
    already has for those keys are replaced. Returns the descriptor keys the target holds now."""
    from sqlalchemy import Integer, literal

    session.execute(delete(Spectrum).where(Spectrum.mesh_id == target_id, Spectrum.k_max == k_max,
                                           Spectrum.laplacian == laplacian))
    columns = ["k_max", "laplacian", "n_vertices", "k", "eigenvalues", "eigenvectors", "mass", "solver", "seconds",
               "n_components", "residual", "orthonormality"]
    target_column = literal(int(target_id), Integer)  # typed: PostgreSQL cannot infer a bare parameter's type
    source_spectrum = select(target_column, *(getattr(Spectrum, c) for c in columns)).where(
        Spectrum.mesh_id == source_id, Spectrum.k_max == k_max, Spectrum.laplacian == laplacian)
    session.execute(insert(Spectrum).from_select(["mesh_id", *columns], source_spectrum))
    builtin = Descriptor.kind != "import"
    keys = select(Descriptor.key).where(Descriptor.mesh_id == source_id, builtin)
    session.execute(delete(Descriptor).where(Descriptor.mesh_id == target_id, Descriptor.key.in_(keys)))
    dcols = ["kind", "K", "T", "hks_c", "wks_sigma", "key", "vector"]
    source_descriptors = select(target_column, *(getattr(Descriptor, c) for c in dcols)).where(
        Descriptor.mesh_id == source_id, builtin)
    session.execute(insert(Descriptor).from_select(["mesh_id", *dcols], source_descriptors))
    source = session.get(Mesh, source_id)
    target = session.get(Mesh, target_id)
    target.n_vertices, target.n_faces, target.area = source.n_vertices, source.n_faces, source.area
    if target.quality is None:
        target.quality = source.quality
    if target.repair_log is None:
        target.repair_log = source.repair_log
    session.flush()
    return descriptor_keys(session, target_id)


def reuse_computations(session: Session, mesh_ids: Sequence[int], *, k_max: int,
                       keys_by_laplacian: Mapping[str, set[str]]) -> list[int]:
    """:func:`copy_computation` for many meshes in a few statements (the batch path's pre-pass, before any job):
    every mesh of ``mesh_ids`` that has a :func:`reusable_source` holding all of ``keys_by_laplacian[its
    Laplacian]`` gets that source's (k_max, Laplacian) spectrum, those descriptors and its geometry, and status
    ``done``. Returns the ids completed (the others still need their job)."""
    from sqlalchemy import and_
    from sqlalchemy.orm import aliased

    if not mesh_ids:
        return []
    target, source = aliased(Mesh), aliased(Mesh)
    rows = session.execute(
        select(target.id, target.laplacian, target.repair, source.id, source.repair)
        .join(source, and_(source.sha256 == target.sha256, source.id != target.id, source.status == "done",
                           source.laplacian == target.laplacian))
        .join(Spectrum, and_(Spectrum.mesh_id == source.id, Spectrum.k_max == k_max,
                             Spectrum.laplacian == target.laplacian))
        .where(target.id.in_(list(mesh_ids)), target.sha256.is_not(None))
        .order_by(target.id, source.id))
    pairs: dict[int, tuple[int, str]] = {}
    for tid, lap, t_repair, sid, s_repair in rows:
        if tid not in pairs and (t_repair or None) == (s_repair or None):
            pairs[tid] = (sid, lap)
    have: dict[int, set[str]] = {}
    for mesh_id, key in session.execute(select(Descriptor.mesh_id, Descriptor.key).where(
            Descriptor.mesh_id.in_({s for s, _ in pairs.values()}))):
        have.setdefault(mesh_id, set()).add(key)
    pairs = {t: (s, lap) for t, (s, lap) in pairs.items() if set(keys_by_laplacian.get(lap, ())) <= have.get(s, set())}
    for lap in {lap for _, lap in pairs.values()}:
        keys = sorted(keys_by_laplacian[lap])
        todo = sorted((t, s) for t, (s, la) in pairs.items() if la == lap)
        while todo:  # rounds in which each source maps to one target (CASE source -> target), 500 at a time
            used: set[int] = set()
            chunk = []
            for t, s in todo:
                if s not in used and len(chunk) < 500:
                    used.add(s)
                    chunk.append((t, s))
            todo = [p for p in todo if p not in chunk]
            _copy_chunk(session, chunk, k_max=k_max, laplacian=lap, keys=keys)
    session.flush()
    return sorted(pairs)


def _copy_chunk(session: Session, chunk: list[tuple[int, int]], *, k_max: int, laplacian: str,
                keys: list[str]) -> None:
    """INSERT ... SELECT the spectra and descriptors of (target, source) pairs (each source once), then the
    targets' geometry and status."""
    from sqlalchemy import case

    targets = [t for t, _ in chunk]
    by_source = {s: t for t, s in chunk}
    session.execute(delete(Spectrum).where(Spectrum.mesh_id.in_(targets), Spectrum.k_max == k_max,
                                           Spectrum.laplacian == laplacian))
    session.execute(delete(Descriptor).where(Descriptor.mesh_id.in_(targets), Descriptor.key.in_(keys)))
    columns = ["k_max", "laplacian", "n_vertices", "k", "eigenvalues", "eigenvectors", "mass", "solver", "seconds",
               "n_components", "residual", "orthonormality"]
    session.execute(insert(Spectrum).from_select(["mesh_id", *columns], select(
        case(by_source, value=Spectrum.mesh_id), *(getattr(Spectrum, c) for c in columns)).where(
        Spectrum.mesh_id.in_(list(by_source)), Spectrum.k_max == k_max, Spectrum.laplacian == laplacian)))
    dcols = ["kind", "K", "T", "hks_c", "wks_sigma", "key", "vector"]
    session.execute(insert(Descriptor).from_select(["mesh_id", *dcols], select(
        case(by_source, value=Descriptor.mesh_id), *(getattr(Descriptor, c) for c in dcols)).where(
        Descriptor.mesh_id.in_(list(by_source)), Descriptor.key.in_(keys))))
    geometry = {m.id: m for m in session.scalars(select(Mesh).where(Mesh.id.in_(list(by_source))))}
    for target in session.scalars(select(Mesh).where(Mesh.id.in_(targets))):
        src = geometry[next(s for t, s in chunk if t == target.id)]
        target.n_vertices, target.n_faces, target.area = src.n_vertices, src.n_faces, src.area
        target.quality = target.quality if target.quality is not None else src.quality
        target.repair_log = target.repair_log if target.repair_log is not None else src.repair_log
        target.status, target.error, target.error_code = "done", None, None
