"""Leases on mesh and analysis jobs: the SQL of who holds a piece of work and until when (``meshes`` /
``analyses``: ``worker``, ``lease_expires_at``, ``enqueued_at``, ``attempts``).

The database is the source of truth for what must run (workers/reconcile.py reads it). Every statement here is
one conditional UPDATE, so two workers that claim the same row at once serialise on its row lock and exactly one
wins (PostgreSQL re-evaluates the WHERE clause against the committed row). Times come from the database's clock
(:func:`database_now`) so that workers on machines whose clocks differ compare leases against one clock.

Kinds: ``"mesh"`` (active status ``computing``) and ``"analysis"`` (active status ``running``).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta

from sqlalchemy import and_, case, func, or_, select, text, update
from sqlalchemy.orm import Session

from service.storage.models import Analysis, Dataset, Mesh, utcnow

ACTIVE = {"mesh": "computing", "analysis": "running"}
_MODEL = {"mesh": Mesh, "analysis": Analysis}
# pg_try_advisory_xact_lock key of the reconciler ("scalescope reconcile"): one reconciler per database at a time
RECONCILE_LOCK_KEY = 0x5C0_4EC0


def _model(kind: str):
    try:
        return _MODEL[kind]
    except KeyError:
        raise ValueError(f"unknown kind of work {kind!r}: expected one of {sorted(_MODEL)}") from None


def _aware(value: datetime | None) -> datetime | None:
    """SQLite returns naive UTC datetimes: make them comparable with aware ones."""
    return value.replace(tzinfo=UTC) if value is not None and value.tzinfo is None else value


def database_now(session: Session) -> datetime:
    """The database's clock (PostgreSQL ``now()``, timezone-aware UTC); this process' clock on other databases."""
    if session.get_bind().dialect.name == "postgresql":
        return _aware(session.scalar(select(func.now())))
    return utcnow()


def try_reconcile_lock(session: Session) -> bool:
    """True when this transaction holds the reconciler's advisory lock (PostgreSQL; released at commit). Other
    databases have no advisory locks: True (a SQLite file is one machine's; the UPDATEs below are idempotent)."""
    if session.get_bind().dialect.name != "postgresql":
        return True
    return bool(session.scalar(text("SELECT pg_try_advisory_xact_lock(:key)"), {"key": RECONCILE_LOCK_KEY}))


def take(session: Session, kind: str, row_id: int, holder: str, seconds: float, *,
         dead_holder: str | None = None) -> bool:
    """Claim one row for ``holder`` until now + ``seconds``; True when this call holds it now.

    Free is: not in its active status (a mesh ``queued``, ``done`` or ``failed``; an analysis ``queued``), or active
    with no lease, an expired lease, a lease of ``holder`` itself, or a lease of ``dead_holder`` (a process the
    caller has checked is gone). An analysis that is ``done`` or ``failed`` is never claimed: a stale message of a
    finished analysis must not run it again. A mesh's status is set by its claim (workers/tasks.py); an analysis
    becomes ``running`` here, with its delivery counted in ``attempts``.
    """
    model, now = _model(kind), database_now(session)
    held = [model.lease_expires_at.is_(None), model.lease_expires_at < now, model.worker == holder]
    if dead_holder is not None:
        held.append(model.worker == dead_holder)
    free = or_(model.status != ACTIVE[kind], *held)
    values = {"worker": holder, "lease_expires_at": now + timedelta(seconds=seconds)}
    if kind == "analysis":
        free = and_(model.status.in_(("queued", "running")), free)
        values.update(status="running", attempts=model.attempts + 1)
    result = session.execute(update(model).where(model.id == row_id, free).values(**values)
                             .execution_options(synchronize_session=False))
    return bool(result.rowcount)


def fail_if_lost_too_often(session: Session, analysis_id: int, max_attempts: int) -> str | None:
    """After a claim: fail the analysis when this delivery is past ``max_attempts`` (every earlier one died without
    finishing: a poison analysis, e.g. one that kills its worker by running out of memory); its error, else None."""
    attempts = int(session.scalar(select(Analysis.attempts).where(Analysis.id == analysis_id)))
    if attempts <= max_attempts:
        return None
    error = (f"worker lost {attempts - 1} times: the analysis job died without finishing on every delivery "
             f"(SCALESCOPE_MAX_ATTEMPTS={max_attempts})")
    session.execute(update(Analysis).where(Analysis.id == analysis_id)
                    .values(status="failed", finished_at=utcnow(), error=error, worker=None, lease_expires_at=None)
                    .execution_options(synchronize_session=False))
    return error


def holder_of(session: Session, kind: str, row_id: int) -> tuple[str | None, str | None]:
    """``(status, worker)`` of one row (``(None, None)`` when it is gone)."""
    model = _model(kind)
    row = session.execute(select(model.status, model.worker).where(model.id == row_id)).one_or_none()
    return (row.status, row.worker) if row is not None else (None, None)


def renew(session: Session, kind: str, row_id: int, holder: str, seconds: float) -> bool:
    """Extend ``holder``'s lease to now + ``seconds``; False when the row is no longer ``holder``'s (another
    worker took it over after the lease expired, or the job ended)."""
    model, now = _model(kind), database_now(session)
    result = session.execute(
        update(model).where(model.id == row_id, model.worker == holder, model.status == ACTIVE[kind])
        .values(lease_expires_at=now + timedelta(seconds=seconds)).execution_options(synchronize_session=False))
    return bool(result.rowcount)


def release(session: Session, kind: str, row_ids: Iterable[int], holder: str, *, requeue: bool = False) -> list[int]:
    """Drop ``holder``'s leases of these rows; with ``requeue`` an active row also goes back to ``queued`` (a job
    that stops without finishing, e.g. to be retried). A row that has finished (``done`` / ``failed``) also
    forgets its delivery count: only deliveries that died count. Returns the ids released."""
    model, ids = _model(kind), list(row_ids)
    if not ids:
        return []
    finished = model.status.in_(("done", "failed"))
    values: dict = {"worker": None, "lease_expires_at": None,
                    "attempts": case((finished, 0), else_=model.attempts)}
    where = [model.id.in_(ids), model.worker == holder]
    if requeue:
        values.update(status="queued", enqueued_at=database_now(session))
        where.append(model.status == ACTIVE[kind])
    released = list(session.scalars(update(model).where(*where).values(**values).returning(model.id)
                                    .execution_options(synchronize_session=False)))
    if requeue and kind == "mesh":
        _bump_datasets(session, released)
    return released


def mark_enqueued(session: Session, kind: str, row_ids: Sequence[int]) -> None:
    """Record that these rows' messages were sent now (``enqueued_at``): the reconciler's clock for lost messages."""
    model = _model(kind)
    if row_ids:
        session.execute(update(model).where(model.id.in_(list(row_ids))).values(enqueued_at=database_now(session))
                        .execution_options(synchronize_session=False))


@dataclass(frozen=True)
class Held:
    """One active row: its id, holder, lease end and when it was last touched (meshes' ``updated_at``, analyses'
    ``started_at`` or ``created_at``)."""

    id: int
    worker: str | None
    lease_expires_at: datetime | None
    touched_at: datetime | None


def active_rows(session: Session, kind: str) -> list[Held]:
    """Every ``computing`` mesh or ``running`` analysis with its lease (the ``ix_*_dataset_status`` index)."""
    model = _model(kind)
    touched = model.updated_at if kind == "mesh" else func.coalesce(model.started_at, model.created_at)
    rows = session.execute(select(model.id, model.worker, model.lease_expires_at, touched)
                           .where(model.status == ACTIVE[kind]).order_by(model.id))
    return [Held(i, w, _aware(lease), _aware(t)) for i, w, lease, t in rows]


def lost_candidates(session: Session, kind: str, sent_before: datetime) -> list[int]:
    """Ids of ``queued`` rows whose message was sent before ``sent_before`` (never-sent rows, ``enqueued_at``
    NULL, are left alone: ``scalescope ingest`` stores meshes that only ``compute`` sends)."""
    model = _model(kind)
    return list(session.scalars(select(model.id).where(model.status == "queued", model.enqueued_at.is_not(None),
                                                       model.enqueued_at < sent_before).order_by(model.id)))


def queued_count(session: Session, kind: str) -> int:
    model = _model(kind)
    return int(session.scalar(select(func.count()).select_from(model).where(model.status == "queued")))


def requeue_active(session: Session, kind: str, row_ids: Sequence[int], *, now: datetime, untouched_before: datetime,
                   dead_holders: Sequence[str] = ()) -> list[int]:
    """Back to ``queued`` (``enqueued_at`` = now, lease dropped) the active rows among ``row_ids`` that are still
    abandoned when this UPDATE runs: lease expired, held by one of ``dead_holders``, or without a lease and
    untouched since ``untouched_before``. A holder that renewed meanwhile keeps its row. Returns the ids."""
    model = _model(kind)
    if not row_ids:
        return []
    touched = model.updated_at if kind == "mesh" else func.coalesce(model.started_at, model.created_at)
    abandoned = [model.lease_expires_at < now, and_(model.lease_expires_at.is_(None), touched < untouched_before)]
    if dead_holders:
        abandoned.append(model.worker.in_(list(dead_holders)))
    stmt = (update(model).where(model.id.in_(list(row_ids)), model.status == ACTIVE[kind], or_(*abandoned))
            .values(status="queued", worker=None, lease_expires_at=None, enqueued_at=now).returning(model.id)
            .execution_options(synchronize_session=False))
    ids = list(session.scalars(stmt))
    if kind == "mesh":
        _bump_datasets(session, ids)
    return ids


def requeue_lost(session: Session, kind: str, row_ids: Sequence[int], *, now: datetime,
                 sent_before: datetime) -> list[int]:
    """``enqueued_at`` = now for the rows among ``row_ids`` still ``queued`` and sent before ``sent_before`` (their
    message is being sent again); returns the ids."""
    model = _model(kind)
    if not row_ids:
        return []
    stmt = (update(model).where(model.id.in_(list(row_ids)), model.status == "queued",
                                model.enqueued_at < sent_before)
            .values(enqueued_at=now).returning(model.id).execution_options(synchronize_session=False))
    return list(session.scalars(stmt))


def _bump_datasets(session: Session, mesh_ids: Sequence[int]) -> None:
    """A mesh status changed outside ``repository.set_mesh_status``: bump its dataset's version the same way."""
    if not mesh_ids:
        return
    datasets = select(Mesh.dataset_id).where(Mesh.id.in_(list(mesh_ids))).distinct().scalar_subquery()
    session.execute(update(Dataset).where(Dataset.id.in_(datasets)).values(version=Dataset.version + 1)
                    .execution_options(synchronize_session=False))
