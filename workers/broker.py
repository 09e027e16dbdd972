"""The broker's vocabulary without Celery: whether there is one, the queues, which task goes where, and when an
unacknowledged message comes back.

Queues: mesh, analysis and block tasks are routed to three queues, so that an analysis never waits behind
thousands of queued meshes and workers can be dedicated to one kind of work (``scalescope worker --queues
analysis``). Their names derive from ``SCALESCOPE_CELERY_QUEUE`` (default ``scalescope``; lets several deployments
or test sessions share one Redis): meshes on ``<base>`` itself (messages queued before the split are still
consumed), analyses on ``<base>.analysis``, query blocks on ``<base>.blocks``.

The Celery app (workers/celery_app.py), the reconciler (workers/reconcile.py), the block runner
(workers/blocks.py), the dispatcher and the jobs read these names here, so none of them needs another's module and
the local path never imports Celery.
"""

from __future__ import annotations

from service.config import Settings, get_settings

QUEUE_KINDS = ("mesh", "analysis", "blocks")
TASK_KIND = {"scalescope.compute_mesh": "mesh", "scalescope.run_analysis": "analysis",
             "scalescope.analysis_block": "blocks"}


def broker_kind(settings: Settings | None = None) -> str:
    """``"celery"`` when ``settings`` (default: from the environment) name a broker, else ``"local"`` (the
    embedded pool)."""
    return "celery" if (settings or get_settings()).broker_url else "local"


def visibility_timeout(settings: Settings) -> int:
    """Seconds before an unacknowledged message is redelivered: comfortably above the hard time limit."""
    return int(settings.task_time_limit * 1.2) + 5


def queue_name() -> str:
    """The base queue name (``SCALESCOPE_CELERY_QUEUE``); the mesh queue is this name itself."""
    return get_settings().celery_queue


def queue_names(base: str | None = None) -> dict[str, str]:
    """``{kind: queue}`` for the kinds mesh, analysis and blocks of the base queue name (default :func:`queue_name`)."""
    base = base or queue_name()
    return {"mesh": base, "analysis": f"{base}.analysis", "blocks": f"{base}.blocks"}
