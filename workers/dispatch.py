"""Where work runs: Celery when a broker is configured, else the embedded local pool (the same jobs, workers/jobs).

Each path's module is imported when that path is taken (workers.local: the numerical stack; workers.tasks:
Celery), so the local path never imports Celery and a command that computes nothing loads neither.

Callers (CLI, API) use only :func:`submit_meshes` and :func:`submit_analysis`. With ``wait=True`` both return
when the work is finished, reading progress from the database (the single source of truth for both paths),
so no Celery result backend is needed.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

from tqdm import tqdm

from service.config import Settings, get_settings
from service.errors import AnalysisError
from service.storage import leases
from service.storage import repository as repo
from service.storage.db import session_scope
from workers.broker import broker_kind, visibility_timeout
from workers.jobs.progress import PROGRESS_LISTENERS
from workers.retry import TRANSIENT_ERRORS

POLL_SECONDS = 0.5


@dataclass(frozen=True)
class CeleryOrLocal:
    """The project's :class:`service.usecases.Dispatcher`: Celery when ``settings`` name a broker, else the
    embedded local pool; both wait for the work and read its outcome from the database."""

    settings: Settings

    @property
    def kind(self) -> str:
        return broker_kind(self.settings)

    def redelivery_seconds(self) -> int:
        return visibility_timeout(self.settings)

    def submit_meshes(self, mesh_ids: Sequence[int], **options) -> dict[int, str]:
        return submit_meshes(mesh_ids, settings=self.settings, **options)

    def submit_analysis(self, analysis_id: int, **options) -> None:
        submit_analysis(analysis_id, settings=self.settings, **options)


def dispatcher(settings: Settings | None = None) -> CeleryOrLocal:
    """The dispatcher of ``settings`` (default: from the environment) for :mod:`service.usecases`."""
    return CeleryOrLocal(settings or get_settings())


def submit_meshes(mesh_ids: Sequence[int], *, settings: Settings | None = None, wait: bool = True,
                  progress: bool = True, timeout: float | None = None, hks_c: str = "4pi2",
                  K: int | None = None, T: int | None = None) -> dict[int, str]:
    """Compute the given meshes; ``{mesh id: status}`` (``queued`` ones only when ``wait=False`` on Celery)."""
    settings = settings or get_settings()
    ids = list(mesh_ids)
    if not ids:
        return {}
    options = {"hks_c": hks_c, "K": K, "T": T}
    if broker_kind(settings) == "local":
        from workers.local import run_meshes

        return run_meshes(ids, settings=settings, progress=progress, **options)

    _mark_queued(ids, settings)
    _send_mesh_tasks(ids, options)
    if not wait:
        return dict.fromkeys(ids, "queued")
    return wait_for_meshes(ids, settings=settings, progress=progress, timeout=timeout)


def _send_mesh_tasks(ids: list[int], options: dict) -> None:
    """One ``scalescope.compute_mesh`` message per mesh, sent by task name over one producer: the sender (the
    API, ``scalescope compute``) needs the Celery app only, not the task modules and the numerical stack they
    import; routing, time limits and retries come from the app's configuration and the worker's task."""
    from workers.celery_app import app
    from workers.reconcile import TASKS

    with app.producer_or_acquire() as producer:
        for mesh_id in ids:
            app.send_task(TASKS["mesh"], args=(mesh_id,), kwargs=options, producer=producer)


def _mark_queued(ids: list[int], settings: Settings, *, attempts: int = 6) -> None:
    """Mark the meshes ``queued`` (visible before any worker picks them up; ``computing`` ones are left alone),
    start a fresh count of deliveries (e.g. ``--retry-failed`` after a poison mesh was failed) and record when they
    were sent (``enqueued_at``), in one transaction.

    A database restart must not leave a stored mesh without its message: the transaction is retried (0.5, 1, 2,
    4, 4 s) on a transient error before it is given up."""
    for attempt in range(attempts):
        try:
            with session_scope(settings) as session:
                repo.reset_attempts(session, repo.queue_meshes(session, ids))
                # the reconciler's clock: a queued mesh whose message is in no broker queue this long after it
                # was sent is sent again (workers/reconcile.py)
                leases.mark_enqueued(session, "mesh", ids)
            return
        except TRANSIENT_ERRORS:
            if attempt == attempts - 1:
                raise
            time.sleep(min(4.0, 0.5 * 2 ** attempt))


def wait_for_meshes(mesh_ids: Sequence[int], *, settings: Settings | None = None, progress: bool = True,
                    timeout: float | None = None) -> dict[int, str]:
    """Poll the database until no given mesh is queued/computing; ``{id: status}``. TimeoutError on timeout."""
    settings = settings or get_settings()
    ids = list(mesh_ids)
    deadline = None if timeout is None else time.monotonic() + timeout
    with tqdm(total=len(ids), desc="meshes", unit="mesh", disable=not progress) as bar:
        while True:
            with session_scope(settings) as session:
                statuses = repo.mesh_statuses(session, ids)
            finished = sum(s in ("done", "failed") for s in statuses.values())
            bar.update(finished - bar.n)
            if finished == len(statuses):
                return statuses
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"{len(statuses) - finished} mesh(es) still queued or computing after {timeout} s")
            time.sleep(POLL_SECONDS)


def submit_analysis(analysis_id: int, *, settings: Settings | None = None, wait: bool = True,
                    progress: bool = True, timeout: float | None = None) -> str:
    """Run an analysis; returns its final status (or ``queued`` when ``wait=False`` on Celery)."""
    settings = settings or get_settings()
    if broker_kind(settings) == "local":
        from workers.local import run_analysis

        with tqdm(total=100, desc="analysis", unit="%", disable=not progress) as bar:
            def show(stage: str | None, fraction: float | None) -> None:
                if stage:
                    bar.set_description(f"analysis: {stage}", refresh=False)
                if fraction is not None:
                    bar.update(int(round(100 * fraction)) - bar.n)
                bar.refresh()

            PROGRESS_LISTENERS.append(show)
            try:
                status = run_analysis(analysis_id, settings=settings)
                show("done", 1.0)  # the job marks its row done directly, not through the progress writer
                return status
            finally:
                PROGRESS_LISTENERS.remove(show)

    from workers.tasks import run_analysis_task

    with session_scope(settings) as session:
        leases.mark_enqueued(session, "analysis", [analysis_id])
    run_analysis_task.apply_async(args=(analysis_id,))
    if not wait:
        return "queued"
    deadline = None if timeout is None else time.monotonic() + timeout
    with tqdm(total=100, desc="analysis", unit="%", disable=not progress) as bar:
        while True:
            with session_scope(settings) as session:
                analysis = repo.get_analysis(session, analysis_id)
                status, stage, fraction, error = analysis.status, analysis.stage, analysis.progress, analysis.error
            bar.set_description(f"analysis: {stage or status}")
            bar.update(int(round(100 * (fraction or 0.0))) - bar.n)
            if status in ("done", "failed"):
                if status == "failed":
                    raise AnalysisError(f"analysis {analysis_id} failed: {error}")
                return status
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"analysis {analysis_id} still {status} after {timeout} s")
            time.sleep(POLL_SECONDS)
