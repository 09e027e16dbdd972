"""Analyses: creation, look-up, listing, status and progress, figures, and the parts of stored results the
pages read.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from sqlalchemy import delete, func, select, update
from sqlalchemy.orm import Session

from service.storage._common import _require
from service.storage.datasets import delete_with_children
from service.storage.models import Analysis, AnalysisBlock, Dataset, Figure, utcnow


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
    delete_with_children(session, analysis, analysis.dataset_id, (Figure.analysis_id, AnalysisBlock.analysis_id))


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


def start_analysis(session: Session, analysis_id: int, *, stage: str) -> Analysis:
    """The analysis is ``running`` from now, at ``stage`` with no progress and no error; the row."""
    analysis = require_analysis(session, analysis_id)
    analysis.status, analysis.stage, analysis.progress = "running", stage, 0.0
    analysis.started_at, analysis.error = utcnow(), None
    return analysis


def mark_analysis_failed(session: Session, analysis_id: int, error: str) -> None:
    """The analysis ended ``failed`` with ``error`` (its reason, shown to the user)."""
    analysis = require_analysis(session, analysis_id)
    analysis.status, analysis.finished_at, analysis.error = "failed", utcnow(), error


def finish_analysis(session: Session, analysis_id: int, *, results: Mapping[str, Any], report: str,
                    timings: Mapping[str, float], figures: Mapping[str, bytes]) -> None:
    """The analysis ended ``done``: its results document, report.md, timings and report files (replacing a
    rerun's)."""
    analysis = require_analysis(session, analysis_id)
    analysis.results, analysis.report, analysis.timings = dict(results), report, dict(timings)
    replace_figures(session, analysis_id, figures)
    analysis.status, analysis.stage, analysis.progress = "done", "done", 1.0
    analysis.finished_at = utcnow()


def add_result_timings(session: Session, analysis_id: int, timings: Mapping[str, float]) -> dict[str, Any]:
    """Merge ``timings`` (seconds by stage, e.g. the whole pipeline's ingest and compute) into the stored results
    document's ``timings``; returns the document."""
    analysis = require_analysis(session, analysis_id)
    results = dict(analysis.results or {})
    results["timings"] = {**results.get("timings", {}), **timings}
    analysis.results = results
    return results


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


def figure_sizes(session: Session, analysis_id: int) -> list[tuple[str, int]]:
    """``(name, bytes)`` of every stored report file of an analysis, by name (sizes from the database: no bytes
    are loaded)."""
    query = select(Figure.name, func.length(Figure.png)).where(Figure.analysis_id == analysis_id)
    return [(name, int(size or 0)) for name, size in session.execute(query.order_by(Figure.name))]
