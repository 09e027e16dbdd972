"""Who may do what to a dataset and everything in it: roles, ownership, visibility, grants.

The rules (README "Security model"):

- A key has a role. ``reader``: reads. ``writer``: reads, creates datasets (it becomes their owner) and writes
  into the datasets it owns or that are shared with it. ``admin``: everything.
- Every dataset has an owner (``datasets.owner_key_id``; null = the operator, i.e. work done through the CLI
  with direct database access) and a visibility: ``team`` (every key may read it, and anyone when reads are open)
  or ``private`` (its owner, the keys it is shared with and admins only).
- Writing into a dataset (uploads, imports, analyses, deleting or relabelling meshes, deleting analyses) needs a
  writer or admin role and: admin, or the owner, or a grant. Managing it (visibility, grants, deleting it) needs
  admin or the owner (with a writer role). An operator's dataset (owner null) is written by admins and grantees
  and managed by admins (and by the operator through the CLI).
- Someone who may not read a dataset gets ``NotFoundError`` for it and everything in it, exactly as for a
  dataset that does not exist (a 403 would tell them it exists); someone who may read but not write gets
  :class:`ForbiddenError` (403).

The pure rules are :func:`may_read`, :func:`may_write`, :func:`may_manage`, :func:`may_create`; the ``require_*``
functions look the dataset up and raise. ``principal`` None is an anonymous reader (reads open, no key).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

from sqlalchemy.orm import Session

from service.errors import ForbiddenError, NotFoundError
from service.storage import repository as repo
from service.storage.models import ROLES, Analysis, Dataset, Mesh


@dataclass(frozen=True)
class Principal:
    """Who makes a request: a key's ``name`` and ``role``; ``key_id`` is None for a key that is not stored
    (an environment key, ``SCALESCOPE_API_KEYS``) and for the operator."""

    name: str
    role: str = "writer"
    key_id: int | None = None

    def __post_init__(self) -> None:
        if self.role not in ROLES:
            raise ValueError(f"unknown role {self.role!r}; roles are {', '.join(ROLES)}")


# The CLI with direct database access: it can do anything anyway, so it acts as an admin without a key.
OPERATOR = Principal("operator", "admin", None)


class Standing(NamedTuple):
    """What the rules need to know about one dataset for one principal."""

    owner_key_id: int | None
    visibility: str
    granted: bool


def is_admin(principal: Principal | None) -> bool:
    return principal is not None and principal.role == "admin"


def _is_owner(principal: Principal | None, standing: Standing) -> bool:
    return principal is not None and principal.key_id is not None and principal.key_id == standing.owner_key_id


def may_read(principal: Principal | None, standing: Standing) -> bool:
    if standing.visibility == "team" or is_admin(principal):
        return True
    return _is_owner(principal, standing) or (principal is not None and standing.granted)


def may_write(principal: Principal | None, standing: Standing) -> bool:
    if principal is None or principal.role == "reader":
        return False
    return is_admin(principal) or _is_owner(principal, standing) or standing.granted


def may_manage(principal: Principal | None, standing: Standing) -> bool:
    """Change the visibility, share, unshare, delete the dataset."""
    if principal is None or principal.role == "reader":
        return False
    return is_admin(principal) or _is_owner(principal, standing)


def may_create(principal: Principal | None) -> bool:
    return principal is not None and principal.role in ("writer", "admin")


def standing(session: Session, principal: Principal | None, dataset_id: int) -> Standing | None:
    """The dataset's owner, visibility and whether the principal holds a grant on it (one query; None: no such
    dataset)."""
    row = repo.dataset_standing(session, dataset_id, principal.key_id if principal is not None else None)
    return None if row is None else Standing(*row)


def readable_clause(principal: Principal | None) -> Any:
    """A WHERE clause on :class:`Dataset`: the datasets the principal may read (for lists); the same rule as
    :func:`may_read`."""
    return repo.readable_datasets_clause(principal.key_id if principal is not None else None,
                                         every=is_admin(principal))


def readable_ids(session: Session, principal: Principal | None) -> set[int] | None:
    """Ids of the datasets the principal may read; None for an admin (every one)."""
    if is_admin(principal):
        return None
    return repo.dataset_ids_where(session, readable_clause(principal))


def _refusal(session: Session, principal: Principal | None, dataset_id: int, standing_: Standing,
             what: str) -> ForbiddenError:
    who = f"key {principal.name!r} ({principal.role})" if principal is not None else "an anonymous request"
    if principal is not None and principal.role == "reader":
        return ForbiddenError(f"{who} may only read: {what} needs a writer or admin key")
    owner = repo.key_names(session, [standing_.owner_key_id]).get(standing_.owner_key_id)
    belongs = f"key {owner!r}" if owner else "the operator (created through the CLI)"
    return ForbiddenError(f"{who} may not {what} dataset {dataset_id}: it belongs to {belongs}; its owner or an "
                          "admin can share it (PUT /api/v1/datasets/<id>/grants/<key name>, or scalescope dataset "
                          "share)")


def require_dataset_access(session: Session, principal: Principal | None, dataset_id: int, need: str = "read",
                           *, not_found: NotFoundError | None = None) -> Standing:
    """Check ``need`` (``read`` | ``write`` | ``manage``) on the dataset: its :class:`Standing`, else
    ``not_found`` (default ``dataset_not_found``) when it does not exist or the principal may not read it, and
    :class:`ForbiddenError` when the principal may read it but not do this."""
    found = standing(session, principal, dataset_id)
    if found is None or not may_read(principal, found):
        raise not_found or NotFoundError(f"dataset {dataset_id} does not exist", kind="dataset")
    if need == "write" and not may_write(principal, found):
        raise _refusal(session, principal, dataset_id, found, "write into")
    if need == "manage" and not may_manage(principal, found):
        raise _refusal(session, principal, dataset_id, found, "change the sharing of, or delete,")
    return found


def require_dataset(session: Session, principal: Principal | None, dataset_id: int, need: str = "read") -> Dataset:
    """The dataset row after :func:`require_dataset_access`."""
    require_dataset_access(session, principal, dataset_id, need)
    dataset = repo.get_dataset_by_id(session, dataset_id)
    if dataset is None:  # deleted between the two statements
        raise NotFoundError(f"dataset {dataset_id} does not exist", kind="dataset")
    return dataset


def require_create(principal: Principal | None) -> None:
    if not may_create(principal):
        who = principal.name if principal is not None else "anonymous"
        raise ForbiddenError(f"key {who!r} is a reader: creating a dataset needs a writer or admin key")


def _require_row(session: Session, principal: Principal | None, get, row_id: int, kind: str, need: str):
    row = get(session, row_id)
    missing = NotFoundError(f"{kind} {row_id} does not exist", kind=kind)  # the same words either way
    if row is None:
        raise missing
    require_dataset_access(session, principal, row.dataset_id, need, not_found=missing)
    return row


def require_mesh(session: Session, principal: Principal | None, mesh_id: int, need: str = "read") -> Mesh:
    """The mesh, if the principal may ``need`` its dataset (``mesh_not_found`` when it may not read it)."""
    return _require_row(session, principal, repo.get_mesh, mesh_id, "mesh", need)


def require_analysis(session: Session, principal: Principal | None, analysis_id: int,
                     need: str = "read") -> Analysis:
    """The analysis, if the principal may ``need`` its dataset (``analysis_not_found`` when it may not read it)."""
    return _require_row(session, principal, repo.get_analysis, analysis_id, "analysis", need)


def require_mesh_dataset(session: Session, principal: Principal | None, mesh_id: int, dataset_id: int | None,
                         need: str = "read") -> None:
    """Check the dataset of a mesh already looked up (``dataset_id`` None: the mesh does not exist)."""
    missing = NotFoundError(f"mesh {mesh_id} does not exist", kind="mesh")
    if dataset_id is None:
        raise missing
    require_dataset_access(session, principal, dataset_id, need, not_found=missing)
