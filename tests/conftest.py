"""Shared fixtures: the shared datasets folder, a real PostgreSQL test database, Redis, and real Celery workers.

- ``shared_datasets`` / :func:`shared_dataset`: ``../shared/datasets`` beside the repo (or ``$SCALESCOPE_SHARED``),
  skipping with a clear reason when absent.
- ``pg_url``: a dedicated database (``scalescope_test`` unless ``SCALESCOPE_TEST_DATABASE`` names another), created
  through the ``postgres`` database if absent and migrated with ``alembic upgrade head`` once per session.
- ``db_session``: a session joined to an outer transaction that is rolled back after the test (SQLAlchemy's
  "joining a session into an external transaction" recipe): tests may commit, nothing persists.
- ``celery_env`` / ``start_worker``: real ``celery -A workers.celery_app worker --pool prefork`` subprocesses on a
  Redis database and queue unique to this session, with OPENBLAS_NUM_THREADS=1; every worker started is stopped.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass, replace
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PG_ADMIN_URL = os.environ.get("SCALESCOPE_TEST_PG_ADMIN", "postgresql+psycopg://postgres@127.0.0.1:5432/postgres")
TEST_DATABASE = os.environ.get("SCALESCOPE_TEST_DATABASE", "scalescope_test")
REDIS_HOST, REDIS_PORT = "127.0.0.1", 6379


def _all_queues(base: str) -> list[str]:
    """The mesh, analysis and block queues of a base queue name (workers.celery_app.queue_names)."""
    from workers.celery_app import queue_names

    return list(queue_names(base).values())


# ------------------------------------------------------------------------------------------------ shared data


def shared_root() -> Path:
    """``$SCALESCOPE_SHARED/datasets`` (or ``$SCALESCOPE_SHARED`` itself) else ``../shared/datasets``."""
    env = os.environ.get("SCALESCOPE_SHARED")
    if env:
        root = Path(env)
        return root / "datasets" if (root / "datasets").is_dir() else root
    return Path(__file__).resolve().parents[2] / "shared" / "datasets"


def shared_dataset(name: str) -> Path:
    """The shared dataset folder ``name``; skips the test when it is not on this machine."""
    path = shared_root() / name
    if not path.is_dir():
        pytest.skip(f"shared dataset {name!r} not found at {path} (set SCALESCOPE_SHARED to its parent folder)")
    return path


@pytest.fixture(scope="session")
def shared_datasets() -> Path:
    root = shared_root()
    if not root.is_dir():
        pytest.skip(f"shared datasets folder not found at {root} (set SCALESCOPE_SHARED)")
    return root


# ------------------------------------------------------------------------------------------------ PostgreSQL


def _pg_available() -> str | None:
    """None when PostgreSQL answers, else the reason."""
    from sqlalchemy import create_engine, text

    try:
        engine = create_engine(PG_ADMIN_URL, connect_args={"connect_timeout": 3})
        with engine.connect() as conn:
            conn.execute(text("SELECT 1"))
        engine.dispose()
    except Exception as exc:  # noqa: BLE001 - any failure means "not available" here
        return f"PostgreSQL not reachable at {PG_ADMIN_URL}: {type(exc).__name__}"
    return None


def create_database(name: str, *, drop_first: bool = False) -> str:
    """Create database ``name`` (via the ``postgres`` database) if absent; returns its URL."""
    from sqlalchemy import create_engine, text

    engine = create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT")
    with engine.connect() as conn:
        if drop_first:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        exists = conn.execute(text("SELECT 1 FROM pg_database WHERE datname = :n"), {"n": name}).scalar()
        if not exists:
            conn.execute(text(f'CREATE DATABASE "{name}"'))
    engine.dispose()
    return PG_ADMIN_URL.rsplit("/", 1)[0] + "/" + name


def drop_database(name: str) -> None:
    from sqlalchemy import create_engine, text

    engine = create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT")
    with engine.connect() as conn:
        conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    engine.dispose()


@pytest.fixture(scope="session")
def pg_url() -> str:
    reason = _pg_available()
    if reason:
        pytest.skip(reason)
    from service.config import Settings
    from service.storage.db import upgrade

    url = create_database(TEST_DATABASE)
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


def unique_name(prefix: str = "t") -> str:
    """A dataset name no other test (or concurrent test session) uses."""
    return f"{prefix}-{uuid.uuid4().hex[:10]}"


# ------------------------------------------------------------------------------------------------ Redis + Celery


def _redis_available() -> str | None:
    import redis

    try:
        redis.Redis(host=REDIS_HOST, port=REDIS_PORT, socket_connect_timeout=2).ping()
    except Exception as exc:  # noqa: BLE001
        return f"Redis not reachable at {REDIS_HOST}:{REDIS_PORT}: {type(exc).__name__}"
    return None


@dataclass
class CeleryEnv:
    """Where this session's workers listen: a Redis database number and a queue name no one else uses."""

    settings: object  # service.config.Settings with broker_url set
    env: dict[str, str]
    queue: str
    redis_db: int


# Small hard time limit for tests: the visibility timeout (1.2 x limit + 5 s) decides how soon a SIGKILLed
# worker's task is redelivered, so the crash test stays short. Every test mesh computes in well under this.
TEST_TASK_TIME_LIMIT = 12


@pytest.fixture(scope="session")
def celery_env(pg_url, tmp_path_factory) -> CeleryEnv:
    reason = _redis_available()
    if reason:
        pytest.skip(reason)
    import redis

    from service.config import Settings

    redis_db = 8 + os.getpid() % 8  # 8..15: away from db 0 that a developer's own stack uses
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
    settings = Settings(database_url=pg_url, broker_url=broker, workers=1, task_time_limit=TEST_TASK_TIME_LIMIT)

    # The producer side (this process) must publish to the same broker and queue as the workers.
    os.environ["SCALESCOPE_CELERY_QUEUE"] = queue
    from workers.celery_app import app, configure

    configure(app, settings)
    yield CeleryEnv(settings=settings, env=env, queue=queue, redis_db=redis_db)
    client = redis.Redis(host=REDIS_HOST, port=REDIS_PORT, db=redis_db)
    client.delete(queue)


class WorkerProcess:
    """One ``celery worker`` subprocess in its own process group (so SIGKILL reaches its pool children too)."""

    def __init__(self, env: CeleryEnv, log_path: Path, concurrency: int = 1):
        self.log_path = log_path
        self._log = open(log_path, "wb")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "celery", "-A", "workers.celery_app", "worker", "--pool", "prefork",
             "-c", str(concurrency), "-Q", ",".join(_all_queues(env.queue)), "--loglevel", "INFO", "--without-gossip",
             "--without-mingle", "--without-heartbeat", "-n", f"w{uuid.uuid4().hex[:6]}@%h"],
            cwd=REPO, env=env.env, stdout=self._log, stderr=subprocess.STDOUT, start_new_session=True,
        )

    def wait_ready(self, timeout: float = 60) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"celery worker exited with {self.proc.returncode}:\n{self.log()}")
            if b" ready." in self.log_path.read_bytes():
                return
            time.sleep(0.2)
        raise TimeoutError(f"celery worker not ready after {timeout} s:\n{self.log()}")

    def log(self) -> str:
        return self.log_path.read_bytes().decode(errors="replace")[-4000:]

    def kill(self) -> None:
        """SIGKILL the whole worker (main process and pool children): a crash, no cleanup."""
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(10)

    def stop(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.kill()
        self._log.close()


@pytest.fixture()
def start_worker(celery_env, tmp_path):
    """Factory: ``start_worker(concurrency=1) -> WorkerProcess`` (ready); all are stopped after the test."""
    started: list[WorkerProcess] = []

    def start(concurrency: int = 1) -> WorkerProcess:
        worker = WorkerProcess(celery_env, tmp_path / f"worker-{len(started)}.log", concurrency)
        started.append(worker)
        worker.wait_ready()
        return worker

    yield start
    for worker in started:
        worker.stop()


@pytest.fixture()
def celery_settings(celery_env):
    return replace(celery_env.settings)


# ------------------------------------------------------------------------------------------------ small meshes


def off_bytes(vertices, faces) -> bytes:
    """An OFF file of (n, 3) vertices and (m, 3) faces."""
    import io

    import numpy as np

    vertices, faces = np.asarray(vertices, dtype=float), np.asarray(faces, dtype=np.int64)
    out = io.StringIO()
    out.write(f"OFF\n{len(vertices)} {len(faces)} 0\n")
    np.savetxt(out, vertices, fmt="%.9g")
    np.savetxt(out, np.column_stack([np.full(len(faces), 3), faces]), fmt="%d")
    return out.getvalue().encode()


def ellipsoid_off(axes=(1.0, 1.0, 1.0), *, subdivisions: int = 2, seed: int = 0, noise: float = 0.01) -> bytes:
    """A noisy icosphere scaled to ``axes`` (162 vertices at 2 subdivisions, 2,562 at 4): distinct bytes per seed."""
    import numpy as np
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    rng = np.random.default_rng(seed)
    vertices = sphere.vertices * np.asarray(axes) * (1.0 + noise * rng.standard_normal((len(sphere.vertices), 1)))
    return off_bytes(vertices, sphere.faces)
