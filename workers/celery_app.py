"""The Celery application, configured from :func:`service.config.get_settings` (the same settings as the API).

Reliability choices (issue 4): a task is acknowledged only after it finished (``acks_late``) and is re-queued
if its worker process dies (``task_reject_on_worker_lost``); each worker process reserves one task at a time
(prefetch 1: mesh tasks are long and uneven); the broker's visibility timeout exceeds the task time limit, so a
task that is merely slow is never handed to a second worker while the first still runs, while a task whose
worker was SIGKILLed is redelivered once the timeout passes.

Environment beyond service.config: ``SCALESCOPE_CELERY_QUEUE`` (default ``scalescope``) names the queue, so
that several deployments (or test sessions) can share one Redis.
"""

from __future__ import annotations

import os

from celery import Celery
from celery.signals import worker_init, worker_process_init

from service.config import Settings, get_settings

def visibility_timeout(settings: Settings) -> int:
    """Seconds before an unacknowledged message is redelivered: comfortably above the hard time limit."""
    return int(settings.task_time_limit * 1.2) + 5


def queue_name() -> str:
    return get_settings().celery_queue


def configure(app: Celery, settings: Settings) -> Celery:
    timeout = visibility_timeout(settings)
    app.conf.update(
        broker_url=settings.broker_url or "memory://",
        result_backend=settings.result_backend,
        # Status and results live in the database; nothing reads task results. Storing them anyway (with a
        # backend configured) made every sender keep one result-channel subscription per task, forever.
        task_ignore_result=True,
        task_serializer="json",
        accept_content=["json"],
        result_serializer="json",
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        worker_prefetch_multiplier=1,
        task_time_limit=settings.task_time_limit,
        # The soft limit lets a task record "time limit exceeded" on its mesh before the hard kill.
        task_soft_time_limit=max(1, int(settings.task_time_limit * 0.9)),
        broker_transport_options={
            "visibility_timeout": timeout,
            # Sweep for abandoned (unacked) messages every few seconds, scanning on every sweep: kombu's
            # defaults (10 s x throttle 10) would leave a killed worker's task waiting ~100 s beyond the timeout.
            "unacked_restore_interval": max(1, min(10, timeout // 10)),
            "unacked_restore_throttle": 1,
            # A worker killed during a sweep leaves kombu's restore mutex behind until it expires.
            "unacked_mutex_expire": min(300, timeout),
        },
        result_backend_transport_options={"visibility_timeout": timeout},
        broker_connection_retry_on_startup=True,
        task_default_queue=queue_name(),
        worker_hijack_root_logger=False,
        worker_send_task_events=False,
        timezone="UTC",
    )
    return app


app = configure(Celery("scalescope", include=["workers.tasks"]), get_settings())


@worker_init.connect
def _load_ranking_kernel(**_kwargs) -> None:
    """In the worker's main process, before the pool forks: every child inherits the compiled ranking kernel
    instead of paying numba's start-up (~1-3 s) inside its first analysis task's time limit."""
    from service.retrieval import warm_up

    warm_up()


@worker_process_init.connect
def _one_blas_thread_per_process(**_kwargs) -> None:
    """Each prefork child: one BLAS thread (2 cores, N processes) and no DB connection inherited from the parent."""
    from threadpoolctl import threadpool_limits

    from service.storage.db import dispose_engines

    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    os.environ["OMP_NUM_THREADS"] = "1"
    threadpool_limits(1)
    dispose_engines()
