"""Hand work to ``workers.dispatch`` without blocking the request.

With a broker, ``submit_*(wait=False)`` only enqueues Celery tasks. Without one, dispatch runs the jobs in the
embedded local pool synchronously, so the API calls it from one background thread per process (jobs run in
submission order, the request returns 202 at once, the database holds the progress either way).
"""

from __future__ import annotations

import logging
import threading
from concurrent.futures import ThreadPoolExecutor

from service.config import Settings

log = logging.getLogger("api.jobs")
_executor: ThreadPoolExecutor | None = None
_lock = threading.Lock()


def _background() -> ThreadPoolExecutor:
    global _executor
    with _lock:
        if _executor is None:
            _executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="scalescope-local-jobs")
        return _executor


def _run_logged(what: str, func, *args, **kwargs) -> None:
    try:
        func(*args, **kwargs)
    except Exception:  # the job functions record failures on their rows; this is for the log
        log.exception("%s failed in the local pool", what)


def submit_meshes(settings: Settings, mesh_ids: list[int]) -> None:
    from workers import dispatch

    if not mesh_ids:
        return
    if dispatch.broker_kind(settings) == "celery":
        dispatch.submit_meshes(mesh_ids, settings=settings, wait=False, progress=False)
    else:
        _background().submit(_run_logged, f"meshes {mesh_ids}", dispatch.submit_meshes, mesh_ids,
                             settings=settings, wait=False, progress=False)


def submit_analysis(settings: Settings, analysis_id: int) -> None:
    from workers import dispatch

    if dispatch.broker_kind(settings) == "celery":
        dispatch.submit_analysis(analysis_id, settings=settings, wait=False, progress=False)
    else:
        _background().submit(_run_logged, f"analysis {analysis_id}", dispatch.submit_analysis, analysis_id,
                             settings=settings, wait=False, progress=False)
