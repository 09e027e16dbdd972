"""Repository functions: the only code that reads or writes ScaleScope rows.

Every function takes a :class:`sqlalchemy.orm.Session` and leaves committing to the caller (one unit of work
per request / task), except where a savepoint is needed to turn a unique-constraint race into a clear error.
Arrays go in and out as NumPy; the byte layout is fixed here (float64 / float32, C order, little-endian).
"""

from __future__ import annotations

import hashlib
from datetime import datetime
import secrets
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import delete, false, func, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from service.errors import DuplicateMeshError, DuplicateNameError, NotFoundError  # noqa: F401 - re-exported
from service.storage.models import (
    MESH_STATUSES,
    Analysis,
    ApiKey,
    Dataset,
    Descriptor,
    Figure,
    Mesh,
    Spectrum,
    utcnow,
)


_F64 = np.dtype("<f8")
_F32 = np.dtype("<f4")


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


# ---------------------------------------------------------------- datasets


def get_dataset(session: Session, name: str) -> Dataset | None:
    return session.scalar(select(Dataset).where(Dataset.name == name))


def require_dataset(session: Session, name: str) -> Dataset:
    dataset = get_dataset(session, name)
    if dataset is None:
        raise NotFoundError(f"no dataset named {name!r}", kind="dataset")
    return dataset


def require_dataset_by_id(session: Session, dataset_id: int) -> Dataset:
    dataset = session.get(Dataset, dataset_id)
    if dataset is None:
        raise NotFoundError(f"dataset {dataset_id} does not exist", kind="dataset")
    return dataset


def create_dataset(session: Session, name: str) -> Dataset:
    """A new empty dataset; :class:`DuplicateNameError` (``duplicate_dataset``) if the name is taken, also when a
    concurrent creator wins the unique index between our check and our INSERT."""
    message = f"a dataset named {name!r} already exists"
    if get_dataset(session, name) is not None:
        raise DuplicateNameError(message, kind="dataset")
    try:
        with session.begin_nested():
            dataset = Dataset(name=name)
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
                  limit: int | None = None, by_id: bool = False) -> list[Dataset]:
    """Datasets by name (or by id with ``by_id``; ``after`` is an id, keyset order), optionally one ``name``."""
    query = select(Dataset)
    if name is not None:
        query = query.where(Dataset.name == name)
    if after is not None:
        query = query.where(Dataset.id > after)
    query = query.order_by(Dataset.id if by_id or after is not None else Dataset.name)
    if limit is not None:
        query = query.limit(limit)
    return list(session.scalars(query))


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
) -> Mesh:
    """Store a mesh file as ``queued``; raises :class:`DuplicateMeshError` if its bytes are already there.

    ``position`` is the next upload index in the dataset (collections are ordered by it). Counts may be given
    when the caller already parsed the file; otherwise the compute task fills them in.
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
    mesh = session.get(Mesh, mesh_id)
    if mesh is None:
        raise NotFoundError(f"mesh {mesh_id} does not exist", kind="mesh")
    return mesh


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
) -> tuple[list[Mesh], int]:
    """Meshes ordered by (dataset, position) with optional filters; returns ``(page, total matching)``."""
    if offset < 0 or (limit is not None and limit < 0):
        raise ValueError("offset and limit must be non-negative")
    conditions = _mesh_filters(dataset_id, status, label, name, sha256)
    total = session.scalar(select(func.count()).select_from(Mesh).where(*conditions)) or 0
    query = select(Mesh).where(*conditions).order_by(Mesh.dataset_id, Mesh.position).offset(offset)
    if limit is not None:
        query = query.limit(limit)
    return list(session.scalars(query)), total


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
) -> list[Mesh]:
    """Keyset page: up to ``limit`` meshes of the dataset with position > ``after``, in position order.

    No COUNT and no OFFSET: the cost of a page does not grow with how deep it is (the (dataset, position)
    unique index serves the range scan). The next page starts after the last returned position.
    """
    if limit < 1:
        raise ValueError("limit must be positive")
    conditions = _mesh_filters(dataset_id, status, label, name, sha256)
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


def set_mesh_status(session: Session, mesh_id: int, status: str, *, error: str | None = None,
                    error_code: str | None = None) -> None:
    if status not in MESH_STATUSES:
        raise ValueError(f"unknown mesh status {status!r}")
    session.execute(
        update(Mesh)
        .where(Mesh.id == mesh_id)
        .values(status=status, error=error, error_code=error_code, updated_at=utcnow())
    )
    _bump_version_of_mesh(session, mesh_id)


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


# ---------------------------------------------------------------- spectra


def save_spectrum(session: Session, mesh_id: int, spectrum: Any, *, k_max: int) -> Spectrum:
    """Replace the (mesh, k_max) spectrum: delete-then-insert, so a rerun leaves one row.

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
    session.execute(delete(Spectrum).where(Spectrum.mesh_id == mesh_id, Spectrum.k_max == k_max))
    row = Spectrum(
        mesh_id=mesh_id,
        k_max=k_max,
        n_vertices=evecs.shape[0],
        k=evecs.shape[1],
        eigenvalues=evals.tobytes(),
        eigenvectors=evecs.tobytes(),
        mass=mass.tobytes(),
        solver=str(spectrum.solver),
        seconds=float(spectrum.seconds),
        n_components=int(getattr(spectrum, "n_components", 1)),
    )
    session.add(row)
    session.flush()
    return row


def has_spectrum(session: Session, mesh_id: int, k_max: int) -> bool:
    return session.scalar(
        select(func.count()).select_from(Spectrum).where(Spectrum.mesh_id == mesh_id, Spectrum.k_max == k_max)
    ) > 0


def load_spectrum(session: Session, mesh_id: int, k_max: int | None = None):
    """The stored spectrum as a ``service.spectrum.Spectrum`` (eigenvectors back to float64).

    With ``k_max=None`` the largest stored one. Raises :class:`NotFoundError` when there is none.
    """
    from service.spectrum import Spectrum as SpectrumValue

    query = select(Spectrum).where(Spectrum.mesh_id == mesh_id)
    query = query.where(Spectrum.k_max == k_max) if k_max is not None else query.order_by(Spectrum.k_max.desc())
    row = session.scalars(query.limit(1)).first()
    if row is None:
        raise NotFoundError(f"mesh {mesh_id} has no stored spectrum" + (f" at k_max={k_max}" if k_max else ""))
    evals = np.frombuffer(row.eigenvalues, dtype=_F64).copy()
    evecs = np.frombuffer(row.eigenvectors, dtype=_F32).reshape(row.n_vertices, row.k).astype(np.float64)
    mass = np.frombuffer(row.mass, dtype=_F64).copy()
    return SpectrumValue(evals, evecs, mass, row.solver, row.seconds, n_components=row.n_components)


# ---------------------------------------------------------------- descriptors


def _params_fields(params: Any) -> dict[str, Any]:
    """Columns of a descriptor row from a ``service.descriptors.DescriptorParams``."""
    return {
        "kind": str(params.kind),
        "K": int(params.K),
        "T": int(params.T),
        "hks_c": str(params.hks_c),
        "wks_sigma": str(params.wks_sigma),
        "key": str(params.key),
    }


def save_descriptors(session: Session, mesh_id: int, descriptors: Mapping[Any, np.ndarray]) -> int:
    """Replace the descriptors of ``mesh_id`` for the given parameter sets (delete-then-insert by key).

    ``descriptors`` maps ``DescriptorParams`` -> (2T,) vector. Returns the number of rows written.
    """
    rows = []
    for params, vector in descriptors.items():
        fields = _params_fields(params)
        vec = np.ascontiguousarray(vector, dtype=_F64)
        if vec.shape != (2 * fields["T"],):
            raise ValueError(f"descriptor {fields['key']} has shape {vec.shape}, expected ({2 * fields['T']},)")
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


def create_analysis(session: Session, dataset: Dataset, parameters: Mapping[str, Any]) -> Analysis:
    analysis = Analysis(dataset_id=dataset.id, parameters=dict(parameters), status="queued", progress=0.0)
    session.add(analysis)
    session.flush()
    return analysis


def get_analysis(session: Session, analysis_id: int) -> Analysis | None:
    return session.get(Analysis, analysis_id)


def require_analysis(session: Session, analysis_id: int) -> Analysis:
    analysis = session.get(Analysis, analysis_id)
    if analysis is None:
        raise NotFoundError(f"analysis {analysis_id} does not exist", kind="analysis")
    return analysis


def list_analyses(session: Session, dataset_id: int | None = None, status: str | None = None) -> list[Analysis]:
    query = select(Analysis).order_by(Analysis.id)
    if dataset_id is not None:
        query = query.where(Analysis.dataset_id == dataset_id)
    if status is not None:
        query = query.where(Analysis.status == status)
    return list(session.scalars(query))


def latest_analysis(session: Session, dataset_id: int, parameters: Mapping[str, Any] | None = None,
                    status: str | None = "done") -> Analysis | None:
    """The newest analysis of a dataset (optionally with exactly these parameters and this status)."""
    for analysis in reversed(list_analyses(session, dataset_id, status)):
        if parameters is None or analysis.parameters == dict(parameters):
            return analysis
    return None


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


# ---------------------------------------------------------------- API keys


def hash_api_key(plaintext: str) -> str:
    return hashlib.sha256(plaintext.encode("utf-8")).hexdigest()


def create_api_key(session: Session, name: str) -> tuple[ApiKey, str]:
    """Create a key called ``name``; returns ``(row, plaintext)`` — the plaintext is never stored."""
    if get_api_key_by_name(session, name) is not None:
        raise DuplicateNameError(f"an API key named {name!r} already exists", kind="api_key")
    plaintext = "ss_" + secrets.token_urlsafe(32)
    row = ApiKey(name=name, key_hash=hash_api_key(plaintext), prefix=plaintext[:8])
    session.add(row)
    session.flush()
    return row, plaintext


def get_api_key_by_name(session: Session, name: str) -> ApiKey | None:
    return session.scalar(select(ApiKey).where(ApiKey.name == name))


def find_active_api_key(session: Session, plaintext: str) -> ApiKey | None:
    """The non-revoked key whose hash matches ``plaintext``, else None."""
    return session.scalar(
        select(ApiKey).where(ApiKey.key_hash == hash_api_key(plaintext), ApiKey.revoked_at.is_(None))
    )


def list_api_keys(session: Session) -> list[ApiKey]:
    return list(session.scalars(select(ApiKey).order_by(ApiKey.id)))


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
                      stale_computing_before: datetime | None = None) -> list[int]:
    """Ids (position order) of meshes in ``statuses`` plus ``done`` meshes lacking any of ``keys`` (one query).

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
        .where(Mesh.dataset_id == dataset_id)
        .where(Mesh.status.in_(list(statuses)) | ((Mesh.status == "done") & (n_have < len(keys)))
               | ((Mesh.status == "computing") & (Mesh.updated_at < stale_computing_before)
                  if stale_computing_before is not None else false()))
        .order_by(Mesh.position)
    )
    return list(session.scalars(query))
