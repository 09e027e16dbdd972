"""Fixtures, registered once for every test (no test imports a fixture): the shared datasets folder, a real
PostgreSQL test database, Redis, real Celery workers and the API app.

- ``shared_datasets``: ``../shared/datasets`` beside the repo (or ``$SCALESCOPE_SHARED``), skipping when absent.
- ``pg_url``: a dedicated database (``scalescope_test`` unless ``SCALESCOPE_TEST_DATABASE`` names another, with
  ``_gw0``, ``_gw1``, ... appended under pytest-xdist), dropped and created anew through the ``postgres`` database
  and migrated with ``alembic upgrade head`` once per session (two sessions at once need two names).
- ``db_session``: a session joined to an outer transaction that is rolled back after the test (SQLAlchemy's
  "joining a session into an external transaction" recipe): tests may commit, nothing persists.
- ``celery_env`` / ``start_worker``: real ``celery -A workers.celery_app worker --pool prefork`` subprocesses on a
  Redis database and queue unique to this session, with OPENBLAS_NUM_THREADS=1; every worker started is stopped.
- ``api_settings`` / ``make_app`` / ``app`` / ``client`` / ``api_key`` / ``auth``: the real app against the test
  database with the Redis broker configured (uploads enqueue real Celery tasks).

Every test lives in one tier, a folder that is also its marker (``-m unit``): ``tests/unit`` needs no service and
runs no whole pipeline (pure functions and fakes, about a minute in all; ``tests/unit/conftest.py`` refuses the
fixtures above and connections to PostgreSQL and Redis), ``tests/integration`` PostgreSQL and/or Redis, or a whole
in-process pipeline (the analysis suite, report rendering, many meshes computed), ``tests/system`` a whole job
(workers/jobs) or other processes: real Celery workers, local worker pools, the CLI or pip in a subprocess,
gunicorn, a browser, compose, faults.
"""

from __future__ import annotations

import os
import threading
import uuid
from dataclasses import replace
from pathlib import Path

import pytest

from tests.helpers import (
    REDIS_HOST,
    REDIS_PORT,
    REPO,
    TEST_DATABASE,
    TEST_TASK_TIME_LIMIT,
    XDIST_WORKER,
    CeleryEnv,
    WorkerProcess,
    celery_redis_db,
    create_database,
    create_key,
    pg_unavailable,
    redis_unavailable,
    shared_root,
)

TESTS = Path(__file__).resolve().parent
TIERS = ("unit", "integration", "system")


def pytest_collection_modifyitems(config, items):
    """Mark every test with its tier (the first folder under tests/); a test outside the tiers is an error."""
    outside = []
    for item in items:
        tier = _tier(item)
        if tier in TIERS:
            item.add_marker(getattr(pytest.mark, tier))
        elif tier is not None:
            outside.append(item.nodeid)
    if outside:
        raise pytest.UsageError(f"tests outside tests/{{{','.join(TIERS)}}}/ (put each in its tier): {outside[:5]}")
    if XDIST_WORKER:
        # xdist hands out test files in collection order: the system tier's long files first and the unit tier's
        # short ones last, so that both workers finish at about the same time (longest first). The sort is stable.
        items.sort(key=lambda item: -TIERS.index(tier) if (tier := _tier(item)) in TIERS else 0)


def _tier(item: pytest.Item) -> str | None:
    """The first folder of ``item`` under tests/; None for a test collected from elsewhere (a path given on the
    command line)."""
    try:
        return item.path.resolve().relative_to(TESTS).parts[0]
    except ValueError:
        return None


@pytest.fixture(autouse=True)
def _no_heartbeat_outlives_its_test():
    """A CeleryRunner left open keeps beating its heartbeat into every later test (into the unit tier, where the
    beats fail and log tracebacks from a second thread): the test that left it fails here instead."""
    yield
    left = [t for t in threading.enumerate() if t.name == "analysis-heartbeat" and t.is_alive()]
    assert not left, f"{len(left)} analysis heartbeat thread(s) still running: close the CeleryRunner (close())"


@pytest.fixture(scope="session")
def shared_datasets() -> Path:
    root = shared_root()
    if not root.is_dir():
        pytest.skip(f"shared datasets folder not found at {root} (set SCALESCOPE_SHARED)")
    return root


@pytest.fixture(scope="session")
def pg_url() -> str:
    reason = pg_unavailable()
    if reason:
        pytest.skip(reason)
    from service.config import Settings
    from service.storage.db import upgrade

    # A new database every session: rows committed by an earlier run (Celery and API tests commit) would
    # otherwise be found again, e.g. by the reuse of computed meshes (same sha256), and change what a test sees.
    url = create_database(TEST_DATABASE, drop_first=True)
    upgrade(Settings(database_url=url))
    return url


@pytest.fixture(scope="session")
def pg_settings(pg_url):
    """Settings for the test database with the embedded local pool (no broker), 2 worker processes."""
    from service.config import Settings

    return Settings(database_url=pg_url, broker_url=None, workers=2)


@pytest.fixture(scope="session")
def pg_engine(pg_url):
    from service.storage.db import make_engine

    engine = make_engine(pg_url)
    yield engine
    engine.dispose()


@pytest.fixture()
def db_session(pg_engine):
    """A Session inside an outer transaction rolled back at the end (commits become savepoint releases)."""
    from sqlalchemy.orm import Session

    connection = pg_engine.connect()
    outer = connection.begin()
    session = Session(bind=connection, join_transaction_mode="create_savepoint", expire_on_commit=False)
    try:
        yield session
    finally:
        session.close()
        outer.rollback()
        connection.close()


@pytest.fixture(scope="session")
def celery_env(pg_url, tmp_path_factory) -> CeleryEnv:
    reason = redis_unavailable()
    if reason:
        pytest.skip(reason)
    import redis

    from service.config import Settings

    redis_db = celery_redis_db()
    queue = f"scalescope-test-{uuid.uuid4().hex[:8]}"
    broker = f"redis://{REDIS_HOST}:{REDIS_PORT}/{redis_db}"
    env = {
        **os.environ,
        "DATABASE_URL": pg_url,
        "CELERY_BROKER_URL": broker,
        "SCALESCOPE_CELERY_QUEUE": queue,
        "SCALESCOPE_TASK_TIME_LIMIT": str(TEST_TASK_TIME_LIMIT),
        "OPENBLAS_NUM_THREADS": "1",
        "OMP_NUM_THREADS": "1",
        "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
    }
    env.pop("CELERY_RESULT_BACKEND", None)
    settings = Settings(database_url=pg_url, broker_url=broker, workers=1, task_time_limit=TEST_TASK_TIME_LIMIT,
                        celery_queue=queue)

    # The producer side (this process) must publish to the same broker and queue as the workers.
    os.environ["SCALESCOPE_CELERY_QUEUE"] = queue
    from workers.celery_app import app, configure

    configure(app, settings)
    yield CeleryEnv(settings=settings, env=env, queue=queue, redis_db=redis_db)
    client = redis.Redis(host=REDIS_HOST, port=REDIS_PORT, db=redis_db)
    client.delete(queue)


@pytest.fixture()
def start_worker(celery_env, tmp_path):
    """Factory: ``start_worker(concurrency=1, queues=None) -> WorkerProcess`` (ready; ``queues``: its ``-Q``, default
    every queue); all are stopped after the test."""
    started: list[WorkerProcess] = []

    def start(concurrency: int = 1, queues: str | None = None) -> WorkerProcess:
        worker = WorkerProcess(celery_env, tmp_path / f"worker-{len(started)}.log", concurrency, queues)
        started.append(worker)
        worker.wait_ready()
        return worker

    yield start
    for worker in started:
        worker.stop()


@pytest.fixture()
def celery_settings(celery_env):
    return replace(celery_env.settings)


@pytest.fixture()
def api_settings(celery_settings, tmp_path_factory):
    """Settings of the app under test: PostgreSQL + Redis broker, generous rate limits, quiet logs, the
    neighbour index files of this test session in its own folder."""
    return replace(celery_settings, log_level="WARNING", upload_rate_per_minute=10_000, read_rate_per_minute=100_000,
                   auth_failures_per_minute=100_000,  # many tests send refused keys on purpose
                   neighbors_cache_dir=str(tmp_path_factory.getbasetemp() / "neighbors"))


@pytest.fixture()
def make_app(api_settings):
    """Factory: ``make_app(**overrides) -> Flask app`` (overrides replace Settings fields)."""
    from api import create_app

    def make(**overrides):
        return create_app(replace(api_settings, **overrides))

    return make


@pytest.fixture()
def app(make_app):
    return make_app()


@pytest.fixture()
def client(app):
    return app.test_client()


@pytest.fixture()
def api_key(api_settings) -> str:
    return create_key(api_settings)[1]


@pytest.fixture()
def auth(api_key) -> dict[str, str]:
    return {"Authorization": f"Bearer {api_key}"}
