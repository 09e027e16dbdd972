"""The Celery configuration: task results are never stored, even with a result backend configured.

Status and results live in the database. With results kept, every process that sent a task held one
result-channel subscription per task for ever (found by the API memory soak).
"""

from __future__ import annotations

from celery import Celery

from service.config import Settings
from workers.celery_app import configure


def test_results_are_ignored_with_or_without_a_backend():
    for backend in (None, "redis://127.0.0.1:6379/1"):
        app = configure(Celery("scalescope-config-test"), Settings(broker_url="redis://127.0.0.1:6379/0",
                                                                   result_backend=backend))
        assert app.conf.task_ignore_result is True
        assert app.conf.task_acks_late is True and app.conf.task_reject_on_worker_lost is True
        assert app.conf.worker_prefetch_multiplier == 1
        timeout = app.conf.broker_transport_options["visibility_timeout"]
        assert timeout > app.conf.task_time_limit  # a task is never redelivered while it may still run
