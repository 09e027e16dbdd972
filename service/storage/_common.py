"""Private helpers shared by several storage modules: the byte layouts, the row-or-404 look-up, the
dialect test, long id lists, the session's driver connection, the PostgreSQL binary COPY framing and the version
bump of a mesh's dataset.
"""

from __future__ import annotations

from typing import TypeVar

import numpy as np
from sqlalchemy import any_, bindparam, select, update
from sqlalchemy.dialects.postgresql import ARRAY, BIGINT
from sqlalchemy.orm import Session

from service.errors import NotFoundError
from service.storage.models import Dataset, Mesh

_Row = TypeVar("_Row")
_F64 = np.dtype("<f8")
_F32 = np.dtype("<f4")


def _require(session: Session, model: type[_Row], row_id: int, kind: str) -> _Row:
    """The row of ``model`` with primary key ``row_id``; :class:`NotFoundError` ``<kind>_not_found`` if none."""
    row = session.get(model, row_id)
    if row is None:
        raise NotFoundError(f"{kind} {row_id} does not exist", kind=kind)
    return row


def _bump_version_of_mesh(session: Session, mesh_id: int) -> None:
    dataset_id = select(Mesh.dataset_id).where(Mesh.id == mesh_id).scalar_subquery()
    session.execute(update(Dataset).where(Dataset.id == dataset_id).values(version=Dataset.version + 1))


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


IMPORT_KIND = "import"
_PGCOPY_HEADER = b"PGCOPY\n\xff\r\n\x00" + (0).to_bytes(4, "big") + (0).to_bytes(4, "big")
_PGCOPY_TRAILER = (-1).to_bytes(2, "big", signed=True)
