"""The analysis job without Celery: claim (the lease, on the Celery path) -> load inputs -> run the suite ->
render the report -> store, each status change through the repository.

The job replaces its own results and figures (a rerun leaves one set). Where its query blocks run is the caller's
choice (``runner``): the engine's in-process / embedded pool by default, Celery workers when the Celery task
passes a ``workers.blocks.CeleryRunner``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from service.analysis.engine import LocalRunner
from service.analysis.request import AnalysisRequest
from service.config import Settings, get_settings
from service.errors import AnalysisError, ScaleScopeError
from service.storage import leases as lease_sql
from service.storage import repository as repo
from service.storage.db import session_scope
from workers import leases
from workers.jobs.inputs import load_inputs
from workers.jobs.progress import ProgressWriter
from workers.jobs.report import config_document, quality_document, render_report
from workers.retry import TRANSIENT_ERRORS, AnalysisBusy

if TYPE_CHECKING:
    from service.analysis import Collection

log = logging.getLogger(__name__)


@dataclass
class Inputs:
    """What the run reads from the database: the request, the dataset, its status counts and the matrices."""

    request: AnalysisRequest
    dataset_id: int
    dataset_name: str
    counts: dict[str, int]
    bulk: repo.DescriptorMatrices
    scales: dict[str, Any]


def claim_analysis(settings: Settings, analysis_id: int, holder: str) -> str | None:
    """Take the analysis' lease for ``holder`` (it becomes ``running``, the delivery is counted); None when taken,
    else why not: it is done or failed, a live worker holds it, or its job died ``SCALESCOPE_MAX_ATTEMPTS`` times
    already (then it is failed here with "worker lost N times")."""
    with session_scope(settings) as session:
        if not leases.claim(session, "analysis", analysis_id, holder, settings):
            status, worker = lease_sql.holder_of(session, "analysis", analysis_id)
            return f"it is {status}" + (f", held by the live worker {worker}" if status == "running" else "")
        error = lease_sql.fail_if_lost_too_often(session, analysis_id, settings.max_attempts)
    if error is not None:
        log.error("analysis %s failed: %s", analysis_id, error)
    return error


def run_analysis_job(analysis_id: int, *, settings: Settings | None = None, runner: Any = None) -> str:
    """Run one stored analysis: bulk-load descriptors, ``run_analysis``, store results, report and figures.

    Refuses (``AnalysisError``, analysis marked ``failed``) while meshes of its dataset are queued or computing,
    unless its parameters say ``use_finished``. ``runner``: where the query blocks run (default the engine's
    ``LocalRunner`` with ``settings.workers`` processes), closed after the run. An error is recorded on the row
    (``failed``) and raised, except :data:`workers.retry.TRANSIENT_ERRORS` and :class:`workers.retry.AnalysisBusy`,
    which leave the row to the caller.
    """
    settings = settings or get_settings()
    try:
        return _run(analysis_id, settings, runner)
    except (AnalysisBusy, *TRANSIENT_ERRORS):
        raise
    except Exception as exc:
        with session_scope(settings) as session:
            repo.mark_analysis_failed(session, analysis_id, exc.detail if isinstance(exc, ScaleScopeError)
                                      else f"{type(exc).__name__}: {exc}")
        if not isinstance(exc, ScaleScopeError):
            log.exception("analysis %s failed", analysis_id)
        raise


def _run(analysis_id: int, settings: Settings, runner: Any) -> str:
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    inputs = _load(settings, analysis_id)
    timings["load_descriptors_seconds"] = time.perf_counter() - t0

    t1 = time.perf_counter()
    collection, results = _analyse(settings, analysis_id, inputs, runner)
    timings["run_analysis_seconds"] = time.perf_counter() - t1
    results["quality"] = quality_document(settings, collection, inputs.bulk, inputs.request)
    results["config"] = config_document(settings, inputs.dataset_name, inputs.request, inputs.bulk, inputs.counts)

    t2 = time.perf_counter()
    ProgressWriter(settings, analysis_id)("writing report", 0.9)
    report_md, figures = render_report(results, settings, inputs.dataset_id)
    timings["report_seconds"] = time.perf_counter() - t2
    timings["analysis_job_seconds"] = time.perf_counter() - t0
    results["timings"] = {**results.get("timings", {}), **timings}

    with session_scope(settings) as session:
        repo.finish_analysis(session, analysis_id, results=results, report=report_md, timings=timings,
                             figures=figures)
    return "done"


def _load(settings: Settings, analysis_id: int) -> Inputs:
    """Read the request, refuse a dataset still computing (unless ``use_finished``), mark the analysis running
    and load its descriptor matrices (labels required)."""
    with session_scope(settings) as session:
        analysis = repo.require_analysis(session, analysis_id)
        request = AnalysisRequest.from_params(analysis.parameters)
        dataset_id, dataset_name = analysis.dataset.id, analysis.dataset.name
        counts = repo.dataset_status_counts(session, dataset_id)
        pending = counts["queued"] + counts["computing"]
        if pending and not request.use_finished:
            raise AnalysisError(
                f"dataset {dataset_name!r} still has {pending} mesh(es) queued or computing; wait for them or "
                f"analyse the finished ones (--use-finished)"
            )
        repo.start_analysis(session, analysis_id, stage="loading descriptors")
        bulk, scales = load_inputs(session, dataset_id, dataset_name, request)
    if any(label is None for label in bulk.labels):
        raise AnalysisError(f"dataset {dataset_name!r} has meshes without a class label: retrieval needs labels")
    return Inputs(request, dataset_id, dataset_name, counts, bulk, scales)


def _analyse(settings: Settings, analysis_id: int, inputs: Inputs, runner: Any) -> tuple[Collection, dict[str, Any]]:
    """The collection and the suite's results document (every results.json key but quality, config, timings'
    job part), its blocks on ``runner``; progress 0-85 %."""
    from service.analysis import Collection, run_analysis  # loaded when an analysis runs (see jobs/report.py)

    bulk = inputs.bulk
    collection = Collection(names=bulk.names, labels=bulk.labels, descriptors=bulk.matrices, order=bulk.positions,
                            scales=inputs.scales)
    runner = runner if runner is not None else LocalRunner(settings.workers)
    try:
        results = run_analysis(collection, **inputs.request.suite_options(), runner=runner,
                               progress=ProgressWriter(settings, analysis_id, (0.0, 0.85)))
    finally:
        if hasattr(runner, "close"):
            runner.close()  # block rows are scratch: reduced into the results above
    return collection, dict(results)
