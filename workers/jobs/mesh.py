"""The mesh job without Celery: claim (read what to compute, mark ``computing``) -> compute (no database) ->
store (one transaction).

A mesh's spectrum, descriptors, geometry and ``done`` status are written in ONE transaction (delete-then-insert
under unique constraints), so a crash at any point leaves either nothing or exactly one run's rows. The embedded
local pool (workers/local.py) runs :func:`compute_work` in its processes and claims and stores here; the Celery
task (workers/tasks.py) runs :func:`compute_mesh_job`.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from sqlalchemy.exc import IntegrityError

from service.config import Settings, get_settings
from service.errors import MeshError, SolverError
from service.pipeline import compute_mesh, descriptor_grid, descriptor_keys, descriptors_from_spectrum, required_k_max
from service.storage import repository as repo
from service.storage.db import session_scope
from service.usecases import file_quality, laplacian_keys, repair_policy
from workers import leases

log = logging.getLogger(__name__)

# What a worker raises when a computation runs out of its time: the mesh is failed with code ``time_limit``. The
# Celery task module registers Celery's soft time limit here; the local pool has no time limit.
TIME_LIMIT_ERRORS: list[type[BaseException]] = []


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
    except tuple(TIME_LIMIT_ERRORS):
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


def mark_mesh_failed(settings: Settings, mesh_id: int, reason: str, code: str) -> None:
    """Mark one mesh ``failed`` with its reason and code, in a transaction of its own."""
    with session_scope(settings) as session:
        repo.set_mesh_status(session, mesh_id, "failed", error=reason, error_code=code)
