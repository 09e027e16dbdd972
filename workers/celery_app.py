"""The Celery application, configured from :func:`service.config.get_settings` (the same settings as the API).

Reliability choices: a task is acknowledged only after it finished (``acks_late``) and is re-queued
if its worker process dies (``task_reject_on_worker_lost``); each worker process reserves one task at a time
(prefetch 1: mesh tasks are long and uneven); the broker's visibility timeout exceeds the task time limit, so a
task that is merely slow is never handed to a second worker while the first still runs, while a task whose
worker was SIGKILLed is redelivered once the timeout passes.

Queues: one per kind of task (mesh, analysis, blocks; their names and the task -> kind map in workers/broker.py).
A worker started without ``-Q`` consumes all three. Every worker registers every task, so a message on any of them
runs wherever it lands.

Recovery does not rest on the visibility timeout alone (72 minutes by default): each mesh and analysis job holds a
lease in the database (workers/leases.py), and the main process of every worker runs the reconciler
(workers/reconcile.py), which re-sends work whose lease expired or whose message the broker lost.
"""

from __future__ import annotations

import logging
import os

from celery import Celery
from celery.signals import worker_init, worker_process_init, worker_ready, worker_shutdown
from kombu import Exchange, Queue
from threadpoolctl import threadpool_limits

from service.config import Settings, get_settings
from service.retrieval import warm_up
from service.storage.db import dispose_engines
from workers.broker import QUEUE_KINDS, TASK_KIND, broker_kind, queue_names, visibility_timeout
from workers.reconcile import Reconciler

log = logging.getLogger(__name__)


def parse_queue_kinds(spec: str, base: str | None = None) -> list[str]:
    """Queue names of a ``--queues`` value: comma-separated kinds (``mesh,analysis,blocks``) or ``all``.

    Raises ValueError for an unknown or empty kind (a typo must not start a worker that consumes nothing)."""
    names = queue_names(base)
    kinds = [k.strip() for k in spec.split(",")]
    if kinds == ["all"]:
        return list(names.values())
    unknown = [k for k in kinds if k not in names]
    if unknown or not kinds:
        raise ValueError(f"unknown queue kind(s) {unknown}: expected a comma-separated subset of "
                         f"{', '.join(QUEUE_KINDS)}, or all")
    return [names[k] for k in dict.fromkeys(kinds)]


def configure(app: Celery, settings: Settings) -> Celery:
    """Apply ``settings`` (broker, time limits, the queues of ``settings.celery_queue``) to ``app``; returns it."""
    timeout = visibility_timeout(settings)
    queues = queue_names(settings.celery_queue)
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
        # Publishing retries through a broker restart (~15 s: 0.5 s, then +0.5 s per try, at most 2 s apart),
        # so that an upload or `scalescope compute` does not leave a stored mesh without its message; Celery's
        # default gives up after ~0.6 s.
        task_publish_retry=True,
        task_publish_retry_policy={"max_retries": 10, "interval_start": 0.5, "interval_step": 0.5,
                                   "interval_max": 2.0},
        task_default_queue=queues["mesh"],
        # one queue per kind of task, each bound to its own exchange and key (a bare Queue(name) takes the default
        # queue's exchange and key, binding all three to one key); `celery worker` without -Q consumes all of them
        task_queues=[Queue(name, Exchange(name, type="direct"), routing_key=name) for name in queues.values()],
        task_routes={task: {"queue": queues[kind]} for task, kind in TASK_KIND.items()},
        worker_hijack_root_logger=False,
        worker_send_task_events=False,
        timezone="UTC",
    )
    return app


# Every worker imports both task modules: the mesh and analysis jobs, and the analysis blocks.
app = configure(Celery("scalescope", include=["workers.tasks", "workers.blocks"]), get_settings())


@worker_init.connect
def _load_ranking_kernel(**_kwargs) -> None:
    """In the worker's main process, before the pool forks: every child inherits the compiled ranking kernel
    instead of paying numba's start-up (~1-3 s) inside its first analysis task's time limit."""
    warm_up()


@worker_process_init.connect
def _one_blas_thread_per_process(**_kwargs) -> None:
    """Each prefork child: one BLAS thread (2 cores, N processes) and no DB connection inherited from the parent."""
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    os.environ["OMP_NUM_THREADS"] = "1"
    threadpool_limits(1)
    dispose_engines()


_RECONCILER: list = []  # the one reconciler thread of this worker's main process


@worker_ready.connect
def _start_reconciler(**_kwargs) -> None:
    """The reconciler runs wherever a worker runs (``scalescope worker``, ``celery -A workers.celery_app worker``),
    in the main process, once the pool is up; ``SCALESCOPE_RECONCILE_SECONDS=0`` turns it off."""
    settings = get_settings()
    if settings.reconcile_seconds > 0 and broker_kind(settings) == "celery" and not _RECONCILER:
        _RECONCILER.append(Reconciler(settings, app).start())
        log.info("reconciler started: a look every %s s, leases of %s s", settings.reconcile_seconds,
                 settings.lease_seconds)


@worker_shutdown.connect
def _stop_reconciler(**_kwargs) -> None:
    while _RECONCILER:
        _RECONCILER.pop().stop()
