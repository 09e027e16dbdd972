"""Analysis blocks: the scratch rows of workers/blocks.py (one per run, round and block) and the analysis row
lock concurrent deliveries serialise on.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import delete, func, select, update
from sqlalchemy.orm import Session

from service.storage.models import Analysis, AnalysisBlock, utcnow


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
