"""The two jobs (one mesh; one analysis) as plain functions, and their Celery task wrappers.

Both take ids and open their own sessions, and are idempotent: a mesh's spectrum, descriptors, geometry and
``done`` status are written in ONE transaction (delete-then-insert under unique constraints), so a crash at any
point leaves either nothing or exactly one run's rows; an analysis replaces its own results and figures.
The embedded local pool (workers/local.py) calls the plain functions; Celery calls the tasks.
"""

from __future__ import annotations

import dataclasses
import logging
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from celery import Task
from celery.exceptions import SoftTimeLimitExceeded
from sqlalchemy.exc import IntegrityError, OperationalError

from service.config import Settings, get_settings
from service.errors import AnalysisError, MeshError, ScaleScopeError, SolverError
from service.pipeline import (
    compute_mesh,
    descriptor_grid,
    descriptor_keys,
    descriptors_from_spectrum,
    required_k_max,
)
from service.storage import repository as repo
from service.storage.db import session_scope
from service.storage.models import utcnow
from service.usecases import analysis_parameters, file_quality, laplacian_keys, repair_policy
from workers import leases
from workers.celery_app import app

log = logging.getLogger(__name__)

# Transient infrastructure errors: the task is retried with backoff, the mesh is not marked failed.
TRANSIENT_ERRORS: tuple[type[BaseException], ...] = (OperationalError,)
try:  # the broker's own connection errors (kombu is a Celery dependency)
    from kombu.exceptions import OperationalError as BrokerOperationalError

    TRANSIENT_ERRORS += (BrokerOperationalError,)
except ImportError:  # pragma: no cover
    pass

MAX_RETRIES = 5  # the analysis task's hand-written retries
ANALYSIS_TIME_LIMIT = 7 * 24 * 3600  # seconds: the analysis task (its blocks have the global task time limit)
# Celery's own retry of the mesh task on TRANSIENT_ERRORS: exponential backoff from 2 s, at most 60 s, full jitter
# (a uniformly random delay up to the backoff: many workers hit by one database restart do not all come back at
# once); 8 retries span up to ~4 minutes of outage (2+4+8+16+32+60+60+60 s before jitter).
MESH_RETRY_OPTIONS = {"autoretry_for": TRANSIENT_ERRORS, "retry_backoff": 2, "retry_backoff_max": 60,
                      "retry_jitter": True, "max_retries": 8}


# ------------------------------------------------------------------------------------------------ mesh job


@dataclass
class MeshWork:
    """Everything the computation of one mesh needs, read from the database (picklable: sent to pool processes)."""

    mesh_id: int
    hks_c: str
    grid: list[tuple[int, int]]
    k_max: int
    settings: Settings
    data: bytes | None = None  # the file, when the spectrum must be computed
    fmt: str = ""
    name: str = ""
    spectrum: Any = None  # the stored spectrum, when only descriptors are missing
    repair: dict | None = None  # the mesh's requested repair policy (None: the paper's path, no processing)
    laplacian: str = "cotan"  # cotan | robust
    measure: bool = False  # the file's quality was never measured: measure it (also when it is refused)


@dataclass
class MeshOutcome:
    """The result of :func:`compute_work`: a computation, or descriptors from a stored spectrum, or an error."""

    mesh_id: int
    k_max: int
    computation: Any = None  # service.pipeline.MeshComputation
    descriptors: dict | None = None
    error: str | None = None
    error_code: str | None = None
    seconds: float = 0.0
    laplacian: str = "cotan"
    quality: dict | None = None  # measured now (None: stored already, or the file cannot be parsed)


def claim_mesh(mesh_id: int, *, hks_c: str = "4pi2", K: int | None = None, T: int | None = None,
               settings: Settings | None = None, max_attempts: int | None = None,
               lease_holder: str | None = None) -> MeshWork | None:
    """Mark a mesh ``computing`` and read what its computation needs; None when there is nothing to compute.

    Nothing stored is recomputed: with a stored spectrum only the missing descriptors are derived from it.
    With ``max_attempts`` (the Celery path) the delivery is counted in ``meshes.attempts``; a mesh whose job
    already died ``max_attempts`` times without finishing (a poison mesh: out of memory, a native crash) is
    marked ``failed`` ("worker lost N times", code ``worker_lost``) instead, and None is returned.
    """
    return claim_meshes([mesh_id], hks_c=hks_c, K=K, T=T, settings=settings, max_attempts=max_attempts,
                        lease_holder=lease_holder)[0]


def claim_meshes(mesh_ids: Sequence[int], *, hks_c: str = "4pi2", K: int | None = None, T: int | None = None,
                 settings: Settings | None = None, max_attempts: int | None = None,
                 lease_holder: str | None = None) -> list[MeshWork | None]:
    """:func:`claim_mesh` for several meshes in ONE transaction (one commit, not one per mesh); same order.

    With ``lease_holder`` (the Celery path) the claim is a lease (workers/leases.py): a mesh a live worker holds
    is not claimed (None: this delivery backs off), and its delivery is not counted."""
    settings = settings or get_settings()
    grid = descriptor_grid(K or settings.k, T or settings.t)
    cotan_keys = descriptor_keys(grid, hks_c, families=settings.families)
    k_max = required_k_max(grid, settings)
    works: list[MeshWork | None] = []
    with session_scope(settings) as session:
        for mesh_id in mesh_ids:
            mesh = repo.require_mesh(session, mesh_id)
            if mesh.sha256 is None:  # a descriptor-only shape (imported): no file, nothing to compute
                works.append(None)
                continue
            keys = set(laplacian_keys(cotan_keys, mesh.laplacian))  # the mesh's own Laplacian's descriptors
            stored_spectrum = repo.has_spectrum(session, mesh_id, k_max, mesh.laplacian)
            if not stored_spectrum:  # the same bytes computed with the same parameters in any dataset: copy
                stored_spectrum = _reuse(session, mesh, k_max, keys)
                if stored_spectrum is None:  # complete now: nothing to compute
                    works.append(None)
                    continue
            if mesh.status == "done" and stored_spectrum and keys <= repo.descriptor_keys(session, mesh_id):
                works.append(None)
                continue
            if lease_holder is not None and not leases.claim(session, "mesh", mesh_id, lease_holder, settings):
                log.info("mesh %s is held by a live worker: this delivery backs off", mesh_id)
                works.append(None)
                continue
            if max_attempts is not None:
                # counted in the claim's transaction: a delivery that dies later has been counted; one whose
                # claim never committed (database down) has not
                attempts = repo.count_attempt(session, mesh_id)
                if attempts > max_attempts:
                    lost = attempts - 1
                    repo.set_mesh_status(
                        session, mesh_id, "failed", error_code="worker_lost",
                        error=f"worker lost {lost} times: the mesh job died without finishing on every delivery "
                              f"(SCALESCOPE_MAX_ATTEMPTS={max_attempts}; `scalescope compute --retry-failed` sends "
                              f"it again)")
                    log.error("mesh %s failed: worker lost %s times", mesh_id, lost)
                    works.append(None)
                    continue
            work = MeshWork(mesh_id, hks_c, grid, k_max, settings, repair=mesh.repair, laplacian=mesh.laplacian,
                            measure=mesh.quality is None)
            if stored_spectrum:
                work.spectrum = repo.load_spectrum(session, mesh_id, k_max, mesh.laplacian)
            else:
                work.data, work.fmt, work.name = repo.mesh_bytes(session, mesh_id)
            repo.set_mesh_status(session, mesh_id, "computing")
            works.append(work)
    return works


def _reuse(session, mesh, k_max: int, keys: set[str]) -> bool | None:
    """Copy the spectrum and descriptors of a finished mesh with the same sha256, Laplacian and repair policy
    (``repository.reusable_source``) instead of solving again: None when that completes the mesh (marked done),
    True when only some descriptors are still to derive from the copied spectrum, False when there is no source."""
    source = repo.reusable_source(session, mesh, k_max, mesh.laplacian)
    if source is None:
        return False
    have = repo.copy_computation(session, source, mesh.id, k_max=k_max, laplacian=mesh.laplacian)
    log.info("mesh %s: spectrum and descriptors copied from mesh %s (same sha256)", mesh.id, source)
    if keys <= have:
        repo.set_mesh_status(session, mesh.id, "done")
        return None
    return True


def compute_work(work: MeshWork) -> MeshOutcome:
    """The numerical part, no database: a bad mesh becomes an outcome with its reason, never an exception."""
    started = time.perf_counter()
    outcome = MeshOutcome(work.mesh_id, work.k_max, laplacian=work.laplacian)
    try:
        if work.spectrum is not None:
            outcome.descriptors = descriptors_from_spectrum(work.spectrum, hks_c=work.hks_c, grid=work.grid,
                                                            families=work.settings.families)
        else:
            outcome.computation = compute_mesh(work.data, work.fmt, k_max=work.k_max, hks_c=work.hks_c,
                                               settings=work.settings, grid=work.grid, name=work.name,
                                               families=work.settings.families,
                                               repair=repair_policy(work.repair), laplacian=work.laplacian,
                                               quality=work.measure)  # measured at ingest as a rule
            outcome.descriptors = outcome.computation.descriptors
            if work.measure:
                outcome.quality = outcome.computation.quality
    except (MeshError, SolverError) as exc:  # the mesh itself is the problem: no retry, keep its reason
        outcome.error, outcome.error_code = exc.detail, exc.code
        if work.measure and work.data is not None:  # a refused file keeps its measurement too
            outcome.quality = file_quality(work.data, work.fmt)
    except SoftTimeLimitExceeded:
        outcome.error = f"time limit of {work.settings.task_time_limit} s exceeded (SCALESCOPE_TASK_TIME_LIMIT)"
        outcome.error_code = "time_limit"
    except Exception as exc:  # a bug or an unexpected library error: record it, do not stop the other meshes
        log.exception("mesh %s failed unexpectedly", work.mesh_id)
        outcome.error, outcome.error_code = f"{type(exc).__name__}: {exc}", "internal_error"
    outcome.seconds = time.perf_counter() - started
    return outcome


def store_outcome(outcome: MeshOutcome, settings: Settings | None = None) -> str:
    """Write spectrum, geometry, descriptors and ``done`` in ONE transaction (or ``failed`` + reason)."""
    return store_outcomes([outcome], settings)[0]


def store_outcomes(outcomes: Sequence[MeshOutcome], settings: Settings | None = None) -> list[str]:
    """:func:`store_outcome` for several meshes in ONE transaction; their statuses, same order.

    Each mesh's rows stay all-or-nothing (a crash leaves none of the batch's rows, and those meshes are
    claimed again). On a unique-constraint race the batch falls back to one transaction per mesh, where
    each race is resolved on its own.
    """
    settings = settings or get_settings()
    if not outcomes:
        return []
    try:
        with session_scope(settings) as session:
            statuses = [_write_outcome(session, outcome) for outcome in outcomes]
    except IntegrityError:
        if len(outcomes) > 1:
            return [store_outcome(outcome, settings) for outcome in outcomes]
        # Another worker committed the same rows between our delete and insert: its run is the one run. Or the
        # mesh was deleted meanwhile (its rows' foreign key): nothing to store, nothing wrong.
        with session_scope(settings) as session:
            mesh = repo.get_mesh(session, outcomes[0].mesh_id)
            if mesh is None:
                log.info("mesh %s was deleted while it computed; its result is dropped", outcomes[0].mesh_id)
                return ["deleted"]
            if mesh.status == "done":
                return ["done"]
        raise
    for outcome, status in zip(outcomes, statuses, strict=False):
        if status == "done":
            log.info("mesh %s done in %.2f s", outcome.mesh_id, outcome.seconds)
    return statuses


def _write_outcome(session, outcome: MeshOutcome) -> str:
    """The rows of one outcome in the caller's transaction: ``failed`` + reason, or every row + ``done``
    (``deleted``, nothing written, when the mesh was deleted while it computed)."""
    mesh_id, computation = outcome.mesh_id, outcome.computation
    if repo.get_mesh(session, mesh_id) is None:  # deleted while it computed (DELETE /api/v1/meshes/<id>)
        log.info("mesh %s was deleted while it computed; its result is dropped", mesh_id)
        return "deleted"
    repo.reset_attempts(session, [mesh_id])  # the job finished: only deliveries that died count
    if outcome.quality is not None:
        repo.set_mesh_quality(session, mesh_id, outcome.quality)
    if outcome.error is not None:
        repo.set_mesh_status(session, mesh_id, "failed", error=outcome.error,
                             error_code=outcome.error_code or "mesh_invalid")
        return "failed"
    if computation is not None:
        repo.save_spectrum(session, mesh_id, computation.spectrum, k_max=outcome.k_max, laplacian=outcome.laplacian)
        repo.set_mesh_repair_log(session, mesh_id, computation.repair_log)
        repo.set_mesh_geometry(session, mesh_id, n_vertices=computation.mesh.n_vertices,
                               n_faces=computation.mesh.n_faces, area=computation.mesh.area)
    repo.save_descriptors(session, mesh_id, outcome.descriptors)
    repo.set_mesh_status(session, mesh_id, "done")
    return "done"


def compute_mesh_job(mesh_id: int, *, hks_c: str = "4pi2", K: int | None = None, T: int | None = None,
                     settings: Settings | None = None, leased: bool = False) -> str:
    """Compute (or complete) one stored mesh; returns its final status (``done`` or ``failed``; ``computing`` when
    a live worker holds it).

    claim (read + mark computing) -> compute (no database) -> store (one transaction). A crash anywhere
    before the final commit leaves no rows; running it again leaves the rows of one run. ``leased`` (the Celery
    task): the claim takes a lease, renewed while the mesh computes, and a job that stops without storing (a
    transient error, to be retried) puts the mesh back to ``queued``.
    """
    settings = settings or get_settings()
    holder = leases.identity() if leased else None
    work = claim_mesh(mesh_id, hks_c=hks_c, K=K, T=T, settings=settings, max_attempts=settings.max_attempts,
                      lease_holder=holder)
    if work is None:  # complete already, failed as a poison mesh just now, or held by a live worker
        with session_scope(settings) as session:
            return repo.require_mesh(session, mesh_id).status
    try:
        with leases.renewing(settings, "mesh", mesh_id, holder):
            outcome = compute_work(work)
        return store_outcome(outcome, settings)
    except BaseException:
        if holder is not None:
            leases.release(settings, "mesh", mesh_id, holder, requeue=True)
        raise


def _mark_failed(settings: Settings, mesh_id: int, reason: str, code: str) -> None:
    with session_scope(settings) as session:
        repo.set_mesh_status(session, mesh_id, "failed", error=reason, error_code=code)


# ------------------------------------------------------------------------------------------------ analysis job


class _ProgressWriter:
    """``progress(stage, fraction)`` callback writing the analysis row in its own short transaction.

    Writes are throttled (at most ~4 per second) except when the stage changes.
    """

    def __init__(self, settings: Settings, analysis_id: int, span: tuple[float, float] = (0.0, 1.0)):
        self.settings, self.analysis_id, self.span = settings, analysis_id, span
        self._last = (None, 0.0)

    def __call__(self, stage: str | float | None = None, fraction: float | None = None, *_args, **_kwargs) -> None:
        if isinstance(stage, (int, float)) and fraction is None:  # progress(fraction) form
            stage, fraction = None, float(stage)
        low, high = self.span
        overall = None if fraction is None else low + (high - low) * min(1.0, max(0.0, float(fraction)))
        now = time.monotonic()
        if stage == self._last[0] and now - self._last[1] < 0.25:
            return
        self._last = (stage, now)
        with session_scope(self.settings) as session:
            repo.set_analysis_progress(session, self.analysis_id, stage=stage, progress=overall)
        for listener in PROGRESS_LISTENERS:  # this process's terminal (workers.dispatch, the local path)
            listener(stage, overall)


# ``listener(stage or None, overall fraction 0-1 or None)`` called after each progress write of an analysis run
# in this process (the database stays the source of truth; a terminal bar listens here instead of polling it).
PROGRESS_LISTENERS: list[Callable[[str | None, float | None], None]] = []


def run_analysis_job(analysis_id: int, *, settings: Settings | None = None, leased: bool = False) -> str:
    """Run one stored analysis: bulk-load descriptors, ``run_analysis``, store results, report and figures.

    Refuses (``AnalysisError``, analysis marked ``failed``) while meshes of its dataset are queued or computing,
    unless its parameters say ``use_finished``. ``leased``: the caller holds the analysis' lease (the Celery
    task), which supersedes the block rows' heartbeat as the guard against a second live run.
    """
    settings = settings or get_settings()
    from workers.blocks import AnalysisBusy

    try:
        return _run_analysis(analysis_id, settings, leased)
    except (AnalysisBusy, *TRANSIENT_ERRORS):
        raise
    except Exception as exc:
        with session_scope(settings) as session:
            analysis = repo.require_analysis(session, analysis_id)
            analysis.status, analysis.finished_at = "failed", utcnow()
            analysis.error = exc.detail if isinstance(exc, ScaleScopeError) else f"{type(exc).__name__}: {exc}"
        if not isinstance(exc, ScaleScopeError):
            log.exception("analysis %s failed", analysis_id)
        raise


def _run_analysis(analysis_id: int, settings: Settings, leased: bool = False) -> str:
    from service.analysis import Collection, run_analysis

    if broker_kind(settings) == "celery" and not leased:
        from workers.blocks import AnalysisBusy, live_caller

        if live_caller(settings, analysis_id):  # a second delivery while the first run is alive: leave it
            raise AnalysisBusy(f"analysis {analysis_id} is being computed by a live caller")

    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    with session_scope(settings) as session:
        analysis = repo.require_analysis(session, analysis_id)
        params = analysis_parameters(**analysis.parameters)
        dataset = analysis.dataset
        dataset_id, dataset_name = dataset.id, dataset.name
        counts = repo.dataset_status_counts(session, dataset_id)
        pending = counts["queued"] + counts["computing"]
        if pending and not params["use_finished"]:
            raise AnalysisError(
                f"dataset {dataset_name!r} still has {pending} mesh(es) queued or computing; wait for them or "
                f"analyse the finished ones (--use-finished)"
            )
        analysis.status, analysis.stage, analysis.progress = "running", "loading descriptors", 0.0
        analysis.started_at, analysis.error = utcnow(), None

        bulk, scales = _load_inputs(session, dataset_id, dataset_name, params)
    if any(label is None for label in bulk.labels):
        raise AnalysisError(f"dataset {dataset_name!r} has meshes without a class label: retrieval needs labels")
    timings["load_descriptors_seconds"] = time.perf_counter() - t0

    collection = Collection(names=bulk.names, labels=bulk.labels, descriptors=bulk.matrices, order=bulk.positions,
                            scales=scales)
    t1 = time.perf_counter()
    runner = _analysis_runner(settings, analysis_id, leased)
    options = {"descriptors": params.get("descriptors"), "primary": params.get("primary")}
    if params.get("exact_budget") is not None:
        options["exact_budget"] = params["exact_budget"]
    try:
        # analyses stored before the bootstrap have no n_boot: the default
        results = run_analysis(collection, K=params["K"], T=params["T"], hks_c=params["hks_c"], seed=params["seed"],
                               n_random=params["n_random"], n_boot=int(params.get("n_boot", 1000)), runner=runner,
                               **options,
                               progress=_ProgressWriter(settings, analysis_id, (0.0, 0.85)))
    finally:
        if hasattr(runner, "close"):
            runner.close()  # block rows are scratch: reduced into the results above
    timings["run_analysis_seconds"] = time.perf_counter() - t1
    results = dict(results)
    results["quality"] = _quality_document(settings, collection, bulk, params)
    results["config"] = _config_document(settings, dataset_name, params, bulk, counts)

    t2 = time.perf_counter()
    _ProgressWriter(settings, analysis_id)("writing report", 0.9)
    report_md, figures = _render_report(results, settings, dataset_id)
    timings["report_seconds"] = time.perf_counter() - t2
    timings["analysis_job_seconds"] = time.perf_counter() - t0
    results["timings"] = {**results.get("timings", {}), **timings}

    with session_scope(settings) as session:
        analysis = repo.require_analysis(session, analysis_id)
        analysis.results, analysis.report, analysis.timings = results, report_md, timings
        repo.replace_figures(session, analysis_id, figures)
        analysis.status, analysis.stage, analysis.progress = "done", "done", 1.0
        analysis.finished_at = utcnow()
    return "done"


def _load_inputs(session, dataset_id: int, dataset_name: str, params: dict[str, Any]):
    """The descriptor matrices an analysis needs, every one in the same row order (mesh position), and the scale
    maps of the non-HKS/WKS ones. HKS and WKS (and the sensitivity grid) come in ONE query; any other NAME (an
    imported set, SIHKS, ShapeDNA) through ``repository.load_descriptor_set_matrix``; rows are the shapes that
    have every requested descriptor."""
    import numpy as np

    from service.descriptors import stored_T

    names = params.get("descriptors") or ["HKS", "WKS"]
    builtin = [n for n in names if n in ("HKS", "WKS")]
    others = [n for n in names if n not in ("HKS", "WKS")]
    # the paper's suite reads HKS and WKS only: meshes stored before SIHKS/ShapeDNA existed still count
    keys = list(descriptor_keys(descriptor_grid(params["K"], params["T"]), params["hks_c"], families=False)) \
        if builtin else []
    laplacian = params.get("laplacian", "cotan")  # one Laplacian's descriptors, never a mix
    if laplacian != "cotan" and any(stored_T(n.split("/")[0], 1) is not None for n in others):
        raise AnalysisError(f"--laplacian {laplacian} analyses HKS and WKS (and imported sets) only")
    bulk = repo.load_descriptor_matrices(session, dataset_id, laplacian_keys(keys, laplacian)) if keys else None
    if bulk is not None and laplacian != "cotan":  # the suite names them by their cotan keys
        bulk = dataclasses.replace(bulk, matrices=dict(zip(keys, (bulk.matrices[k] for k in
                                                                  laplacian_keys(keys, laplacian)), strict=True)))
    sets = {}
    for name in others:
        # a bare SIHKS / ShapeDNA is stored with the family's own number of scales, not the analysis' T
        T = stored_T(name, params["K"]) or params["T"]
        try:
            sets[name] = repo.load_descriptor_set_matrix(session, dataset_id, name, K=params["K"], T=T,
                                                         hks_c=params["hks_c"])
        except repo.NotFoundError as exc:
            raise AnalysisError(f"dataset {dataset_name!r}: {exc.detail}") from exc
    if bulk is None:  # only named sets: the first one's rows, intersected below
        first = sets[others[0]]
        bulk = repo.DescriptorMatrices(mesh_ids=[int(i) for i in first.mesh_ids], names=list(first.names),
                                       labels=list(first.labels), positions=[int(p) for p in first.positions],
                                       matrices={})
    keep = np.asarray(bulk.mesh_ids, dtype=np.int64)
    for m in sets.values():
        keep = keep[np.isin(keep, m.mesh_ids)]
    if keep.size == 0:
        families = [n for n in others if stored_T(n.split("/")[0], 1) is not None and len(sets[n].mesh_ids) == 0]
        hint = (f" ({', '.join(families)}: computed only with SCALESCOPE_FAMILIES on, the default; `scalescope "
                f"compute --dataset {dataset_name}` with it on derives them from the stored spectra)"
                if families else "")
        raise AnalysisError(f"dataset {dataset_name!r} has no finished shape with descriptors "
                            f"{', '.join(keys[:1] + others)}...{hint}")
    rows = np.flatnonzero(np.isin(np.asarray(bulk.mesh_ids, dtype=np.int64), keep))
    matrices = {k: v[rows] for k, v in bulk.matrices.items()}
    for name, m in sets.items():
        at = {int(i): j for j, i in enumerate(m.mesh_ids)}
        matrices[name] = np.asarray(m.X)[[at[int(i)] for i in keep]]
    out = repo.DescriptorMatrices(mesh_ids=[int(i) for i in keep], names=[bulk.names[r] for r in rows],
                                  labels=[bulk.labels[r] for r in rows], positions=[bulk.positions[r] for r in rows],
                                  matrices=matrices)
    return out, {name: np.asarray(m.scales, dtype=np.int64) for name, m in sets.items()}


def _quality_document(settings: Settings, collection, bulk, params: dict[str, Any]) -> dict:
    """results["quality"] of the analysed shapes (service.analysis.quality), for the primary descriptor."""
    from service.analysis.quality import quality_section
    from service.analysis.suite import resolve_descriptors
    from service.retrieval import evaluate

    _, primary, matrices, _ = resolve_descriptors(collection, params.get("descriptors"), params.get("primary"),
                                                  K=params["K"], T=params["T"], hks_c=params["hks_c"])
    with session_scope(settings) as session:
        rows = repo.mesh_quality_rows(session, bulk.mesh_ids)
    ordered = [rows.get(int(i), (None, None, "cotan")) for i in bulk.mesh_ids]
    return quality_section(collection.names, [r[0] for r in ordered], [r[1] for r in ordered],
                           [params.get("laplacian", "cotan")] * len(ordered), primary=primary,
                           ap=evaluate(matrices[primary], collection.labels).ap, codes=collection.codes,
                           seed=params["seed"], n_boot=int(params.get("n_boot", 1000)))


def _analysis_runner(settings: Settings, analysis_id: int, leased: bool = False):
    """Where the blocks run: Celery workers when a broker is configured, else the embedded pool (in-process for
    one worker)."""
    from service.analysis.engine import LocalRunner

    if broker_kind(settings) == "celery":
        from workers.blocks import CeleryRunner

        return CeleryRunner(settings, analysis_id, local_below=settings.distributed_min_shapes, leased=leased)
    return LocalRunner(settings.workers)


def broker_kind(settings: Settings) -> str:
    return "celery" if settings.broker_url else "local"


def _config_document(settings: Settings, dataset_name: str, params: dict[str, Any], bulk, counts) -> dict:
    from importlib.metadata import PackageNotFoundError, version

    from service.storage.db import backend_name

    versions = {}
    for package in ("scalescope", "numpy", "scipy", "trimesh", "sqlalchemy", "celery"):
        try:
            versions[package] = version(package)
        except PackageNotFoundError:
            versions[package] = None
    with session_scope(settings) as session:
        solvers = repo.solvers_used(session, bulk.mesh_ids)
    return {
        "K": params["K"],
        "T": params["T"],
        "hks_c": params["hks_c"],
        "wks_sigma": "paper",
        "seed": params["seed"],
        "n_random": params["n_random"],
        "n_boot": int(params.get("n_boot", 1000)),
        "solver": solvers,
        "versions": versions,
        "dataset": dataset_name,
        "laplacian": params.get("laplacian", "cotan"),
        "n_shapes": len(bulk.mesh_ids),
        "n_classes": len(set(bulk.labels)),
        "n_failed": counts["failed"],
        "database": backend_name(settings.database_url),
        "broker": "celery" if settings.broker_url else "local",
    }


def _render_report(results: dict, settings: Settings, dataset_id: int) -> tuple[str, dict[str, bytes]]:
    """``write_report`` into a temp dir; returns (report.md text, {stored name: bytes}): the figures in every
    format and the tables (names as ``service.report.report_files`` gives them)."""
    from service.report import report_files, write_report

    with tempfile.TemporaryDirectory(prefix="scalescope-report-") as tmp:
        config = results.get("config") or {}
        provider = make_mesh_provider(settings, dataset_id, K=config.get("K"), T=config.get("T"))
        path = Path(write_report(results, tmp, mesh_provider=provider))
        report_file = path if path.is_file() else Path(tmp) / "report.md"
        report_md = report_file.read_text(encoding="utf-8")
        figures = report_files(Path(tmp))
    return report_md, figures


def make_mesh_provider(settings: Settings, dataset_id: int, *, K: int | None = None,
                       T: int | None = None) -> Callable[[str], Any]:
    """``mesh_provider(class_name) -> (mesh, per-vertex WKS (n, T))`` for the report's saliency figures.

    Loads the first finished mesh of that class (by position) with its stored spectrum; None if there is none.
    ``K``, ``T``: the analysis' own (default the server's ``SCALESCOPE_K`` / ``SCALESCOPE_T``), so that Figure 6
    draws the scales the analysis measured.
    """
    K, T = int(K or settings.k), int(T or settings.t)

    def provider(class_name: str):
        from service.descriptors import DescriptorParams, per_vertex
        from service.mesh import load_mesh

        with session_scope(settings) as session:
            meshes, _ = repo.list_meshes(session, dataset_id=dataset_id, status="done", label=class_name, limit=None)
            # descriptor-only shapes have no mesh to draw, point clouds no surface
            meshes = [m for m in meshes if m.sha256 is not None and m.n_faces != 0]
            if not meshes:
                return None
            mesh_id, repair, laplacian = meshes[0].id, meshes[0].repair, meshes[0].laplacian or "cotan"
            data, fmt, name = repo.mesh_bytes(session, mesh_id)
            spectrum = repo.load_spectrum(session, mesh_id)
        # the geometry its spectrum was computed on (repaired when it asked for repair)
        mesh = load_mesh(data, fmt=fmt, name=name, repair=repair_policy(repair), laplacian=laplacian)
        params = DescriptorParams("WKS", K=min(K, len(spectrum.eigenvalues)), T=T)
        return mesh, per_vertex(spectrum, params)

    return provider


# ------------------------------------------------------------------------------------------------ Celery


def _retry_delay(retries: int) -> int:
    return min(60, 2 ** (retries + 1))  # 2, 4, 8, 16, 32 s


# ------------------------------------------------------------------------------------------------ Celery tasks


class MeshTask(Task):
    """Marks the mesh ``failed`` once Celery's retries of a transient error are exhausted (best effort: the
    database may still be down; then the mesh stays ``computing`` and `scalescope compute` re-sends it)."""

    def on_failure(self, exc, task_id, args, kwargs, einfo):
        if isinstance(exc, TRANSIENT_ERRORS) and args:
            try:
                _mark_failed(get_settings(), int(args[0]), f"gave up after {self.max_retries} retries: {exc}",
                             "transient_error")
            except TRANSIENT_ERRORS:
                log.warning("mesh %s: retries exhausted and the database is still unavailable", args[0])


# Transient errors (database or broker unavailable) are retried by Celery; a bad mesh never raises here
# (compute_work turns MeshError/SolverError into a `failed` outcome), so it is never retried.
@app.task(bind=True, base=MeshTask, name="scalescope.compute_mesh", acks_late=True, **MESH_RETRY_OPTIONS)
def compute_mesh_task(self, mesh_id: int, hks_c: str = "4pi2", K: int | None = None, T: int | None = None):
    return compute_mesh_job(mesh_id, hks_c=hks_c, K=K, T=T, leased=True)


# The analysis task waits for its blocks (and computes some): it may run far longer than one mesh or one
# block, so it has its own time limit. It holds the analysis' lease (workers/leases.py) while it runs: a second
# delivery (Redis redelivers past its visibility timeout; the reconciler re-sends abandoned work) finds the live
# lease and backs off, so one analysis never runs twice at once.
@app.task(bind=True, name="scalescope.run_analysis", max_retries=MAX_RETRIES, acks_late=True,
          time_limit=ANALYSIS_TIME_LIMIT, soft_time_limit=ANALYSIS_TIME_LIMIT - 60)
def run_analysis_task(self, analysis_id: int, duplicate: bool = False):
    from workers.blocks import AnalysisBusy

    settings, holder = get_settings(), leases.identity()
    refused = claim_analysis(settings, analysis_id, holder)
    if refused is not None:
        log.info("analysis %s not run by this delivery: %s", analysis_id, refused)
        return f"not run: {refused}"
    try:
        with leases.renewing(settings, "analysis", analysis_id, holder):
            return run_analysis_job(analysis_id, settings=settings, leased=True)
    except AnalysisBusy:  # not with a lease held (kept for a run started by older code)
        return "not run: a live caller computes it"
    except TRANSIENT_ERRORS as exc:
        leases.release(settings, "analysis", analysis_id, holder, requeue=True)  # the retry claims it again
        raise self.retry(exc=exc, countdown=_retry_delay(self.request.retries)) from exc
    except ScaleScopeError as exc:  # stored on the row already; no retry for a refused analysis
        return f"failed: {exc.detail}"
    finally:
        leases.release(settings, "analysis", analysis_id, holder)


def claim_analysis(settings: Settings, analysis_id: int, holder: str) -> str | None:
    """Take the analysis' lease for ``holder`` (it becomes ``running``, the delivery is counted); None when taken,
    else why not: it is done or failed, a live worker holds it, or its job died ``SCALESCOPE_MAX_ATTEMPTS`` times
    already (then it is failed here with "worker lost N times")."""
    from service.storage import leases as lease_sql

    with session_scope(settings) as session:
        if not leases.claim(session, "analysis", analysis_id, holder, settings):
            status, worker = lease_sql.holder_of(session, "analysis", analysis_id)
            return f"it is {status}" + (f", held by the live worker {worker}" if status == "running" else "")
        error = lease_sql.fail_if_lost_too_often(session, analysis_id, settings.max_attempts)
    if error is not None:
        log.error("analysis %s failed: %s", analysis_id, error)
    return error
