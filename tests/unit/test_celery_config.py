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
        app = configure(Celery("scalescope-config-test", set_as_current=False),
                        Settings(broker_url="redis://127.0.0.1:6379/0", result_backend=backend))
        assert app.conf.task_ignore_result is True
        assert app.conf.task_acks_late is True and app.conf.task_reject_on_worker_lost is True
        assert app.conf.worker_prefetch_multiplier == 1
        timeout = app.conf.broker_transport_options["visibility_timeout"]
        assert timeout > app.conf.task_time_limit  # a task is never redelivered while it may still run


def test_mesh_analysis_and_block_tasks_have_their_own_queues(monkeypatch):
    import pytest

    from workers.celery_app import parse_queue_kinds, queue_names

    monkeypatch.setenv("SCALESCOPE_CELERY_QUEUE", "team-a")
    app = configure(Celery("scalescope-routes-test", set_as_current=False),
                    Settings(broker_url="redis://127.0.0.1:6379/0", celery_queue="team-a"))
    routes = app.conf.task_routes
    assert routes["scalescope.compute_mesh"] == {"queue": "team-a"}  # meshes keep the base name
    assert routes["scalescope.run_analysis"] == {"queue": "team-a.analysis"}
    assert routes["scalescope.analysis_block"] == {"queue": "team-a.blocks"}
    assert sorted(q.name for q in app.conf.task_queues) == ["team-a", "team-a.analysis", "team-a.blocks"]
    # each queue on its own exchange and key: a message for one kind never lands in the other two
    assert all(q.exchange.name == q.name == q.routing_key for q in app.conf.task_queues)
    assert parse_queue_kinds("all") == list(queue_names().values())
    assert parse_queue_kinds("analysis, blocks") == ["team-a.analysis", "team-a.blocks"]
    for bad in ("analyses", "", "mesh,,blocks"):
        with pytest.raises(ValueError, match="unknown queue kind"):
            parse_queue_kinds(bad)


def test_every_routed_task_is_a_registered_task_on_its_own_queue():
    """The routes name the tasks the workers register: a renamed task must not fall back to the mesh queue."""
    import workers.blocks  # noqa: F401  (registers the block task)
    import workers.tasks  # noqa: F401
    from workers.celery_app import TASK_KIND, app, queue_names

    names = queue_names(app.conf.task_default_queue)
    assert set(TASK_KIND.values()) == set(names)
    for task, kind in TASK_KIND.items():
        assert task in app.tasks, f"route for {task}, which no worker registers"
        queue = app.amqp.router.route({}, task)["queue"]
        assert queue.name == names[kind]


def test_mesh_task_retries_only_transient_errors_with_backoff_and_jitter():
    from service.errors import MeshError, SolverError
    from workers.tasks import TRANSIENT_ERRORS, compute_mesh_task

    assert tuple(compute_mesh_task.autoretry_for) == TRANSIENT_ERRORS
    assert compute_mesh_task.retry_backoff and compute_mesh_task.retry_jitter is True
    assert compute_mesh_task.max_retries >= 5 and compute_mesh_task.retry_backoff_max <= 60
    # a bad mesh is never retried: neither error can be caught as a transient one
    assert not any(issubclass(err, TRANSIENT_ERRORS) for err in (MeshError, SolverError))


def test_max_attempts_is_parsed_strictly(monkeypatch):
    import pytest

    from service.config import get_settings
    from service.errors import ScaleScopeError

    monkeypatch.delenv("SCALESCOPE_MAX_ATTEMPTS", raising=False)
    assert get_settings().max_attempts == 3
    monkeypatch.setenv("SCALESCOPE_MAX_ATTEMPTS", "5")
    assert get_settings().max_attempts == 5
    for bad in ("0", "-1", "three"):
        monkeypatch.setenv("SCALESCOPE_MAX_ATTEMPTS", bad)
        with pytest.raises((ValueError, ScaleScopeError), match="SCALESCOPE_MAX_ATTEMPTS"):  # ConfigError on main
            get_settings()


def test_worker_command_refuses_an_unknown_queue_kind(monkeypatch):
    from click.testing import CliRunner

    from cli import cli

    monkeypatch.setenv("CELERY_BROKER_URL", "redis://127.0.0.1:6379/15")
    result = CliRunner().invoke(cli, ["worker", "--queues", "meshes"])
    assert result.exit_code == 2 and "unknown queue kind" in result.output, result.output
