"""Datasets: creation, look-up, listing, deletion, defaults, the change counter caches compare, and who may
read them (owner, visibility, grants).
"""

from __future__ import annotations

from collections.abc import Iterable
from datetime import datetime
from typing import Any

from sqlalchemy import delete, exists, false, func, or_, select, true, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from service.errors import DuplicateNameError, NotFoundError
from service.storage._common import _require
from service.storage.models import (
    MESH_STATUSES,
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
)


def get_dataset(session: Session, name: str) -> Dataset | None:
    return session.scalar(select(Dataset).where(Dataset.name == name))


def require_dataset(session: Session, name: str) -> Dataset:
    dataset = get_dataset(session, name)
    if dataset is None:
        raise NotFoundError(f"no dataset named {name!r}", kind="dataset")
    return dataset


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


def set_dataset_defaults(session: Session, dataset: Dataset, *, repair: Any = ...,
                         laplacian: str | None = None) -> Dataset:
    """The repair policy (dict, None = the paper's path; ``...`` unchanged) and Laplacian new uploads take."""
    if repair is not ...:
        dataset.repair = repair
    if laplacian is not None:
        dataset.laplacian = laplacian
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


def bump_dataset_version(session: Session, dataset_id: int) -> None:
    """Mark the dataset's shapes or descriptors as changed (caches compare ``datasets.version``).

    Every repository function that adds, deletes or changes the status of a shape, or writes descriptors,
    calls this inside the same transaction, so a reader that sees the new version sees the change too.
    """
    session.execute(update(Dataset).where(Dataset.id == dataset_id).values(version=Dataset.version + 1))


def delete_with_children(session: Session, row: Any, dataset_id: int, children: Iterable[Any]) -> None:
    """Delete ``row`` after the rows that point to it (``children``: each a foreign-key column, e.g.
    ``Figure.analysis_id``), bumping its dataset's version in the same transaction (pages refresh)."""
    bump_dataset_version(session, dataset_id)
    for column in children:
        session.execute(delete(column.class_).where(column == row.id))
    session.delete(row)
    session.flush()


def dataset_version(session: Session, dataset_id: int) -> int | None:
    """The dataset's change counter (None when there is no such dataset)."""
    return session.scalar(select(Dataset.version).where(Dataset.id == dataset_id))
