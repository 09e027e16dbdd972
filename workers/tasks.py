"""The Celery tasks of the mesh and analysis jobs (workers/jobs): each calls its job and maps
:data:`workers.retry.TRANSIENT_ERRORS` (database or broker unreachable) to a retry; a bad mesh or a refused
analysis is the job's recorded outcome, never retried.

The job functions are also importable from here under their names of old (``compute_mesh_job``,
``run_analysis_job``, ``claim_mesh``, ...): callers written before workers/jobs existed keep working.
"""

from __future__ import annotations

import logging

from celery import Task
from celery.exceptions import SoftTimeLimitExceeded

from service.config import get_settings
from service.errors import ScaleScopeError
from service.usecases import analysis_parameters
from workers import leases
from workers.blocks import CeleryRunner
from workers.broker import broker_kind
from workers.celery_app import app
from workers.jobs.analysis import claim_analysis, run_analysis_job
from workers.jobs.mesh import (
    TIME_LIMIT_ERRORS,
    MeshOutcome,
    MeshWork,
    claim_mesh,
    claim_meshes,
    compute_mesh_job,
    compute_work,
    mark_mesh_failed,
    store_outcome,
    store_outcomes,
)
from workers.jobs.progress import PROGRESS_LISTENERS
from workers.jobs.report import make_mesh_provider
from workers.retry import MAX_RETRIES, MESH_RETRY_OPTIONS, TRANSIENT_ERRORS, AnalysisBusy, retry_delay

__all__ = ["PROGRESS_LISTENERS", "TRANSIENT_ERRORS", "MeshOutcome", "MeshWork", "analysis_parameters",
           "claim_analysis", "claim_mesh", "claim_meshes", "compute_mesh_job", "compute_mesh_task", "compute_work",
           "make_mesh_provider", "run_analysis_job", "run_analysis_task", "store_outcome", "store_outcomes"]

log = logging.getLogger(__name__)

TIME_LIMIT_ERRORS.append(SoftTimeLimitExceeded)  # a mesh past the soft time limit is failed, not retried
ANALYSIS_TIME_LIMIT = 7 * 24 * 3600  # seconds: the analysis task (its blocks have the global task time limit)


class MeshTask(Task):
    """Marks the mesh ``failed`` once Celery's retries of a transient error are exhausted (best effort: the
    database may still be down; then the mesh stays ``computing`` and `scalescope compute` re-sends it)."""

    def on_failure(self, exc, task_id, args, kwargs, einfo):
        if isinstance(exc, TRANSIENT_ERRORS) and args:
            try:
                mark_mesh_failed(get_settings(), int(args[0]), f"gave up after {self.max_retries} retries: {exc}",
                                 "transient_error")
            except TRANSIENT_ERRORS:
                log.warning("mesh %s: retries exhausted and the database is still unavailable", args[0])


# Transient errors are retried by Celery (MESH_RETRY_OPTIONS: autoretry_for); a bad mesh never raises here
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
    settings, holder = get_settings(), leases.identity()
    refused = claim_analysis(settings, analysis_id, holder)
    if refused is not None:
        log.info("analysis %s not run by this delivery: %s", analysis_id, refused)
        return f"not run: {refused}"
    # the blocks on the workers (a broker is configured wherever this task runs but in an eager test)
    runner = (CeleryRunner(settings, analysis_id, local_below=settings.distributed_min_shapes, leased=True)
              if broker_kind(settings) == "celery" else None)
    try:
        with leases.renewing(settings, "analysis", analysis_id, holder):
            return run_analysis_job(analysis_id, settings=settings, runner=runner)
    except AnalysisBusy:  # a live caller of an unleased run holds the blocks
        return "not run: a live caller computes it"
    except TRANSIENT_ERRORS as exc:
        leases.release(settings, "analysis", analysis_id, holder, requeue=True)  # the retry claims it again
        raise self.retry(exc=exc, countdown=retry_delay(self.request.retries)) from exc
    except ScaleScopeError as exc:  # stored on the row already; no retry for a refused analysis
        return f"failed: {exc.detail}"
    finally:
        leases.release(settings, "analysis", analysis_id, holder)
