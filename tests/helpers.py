"""Helpers shared by the tests (plain functions and classes; the fixtures live in ``tests/conftest.py``).

- :func:`shared_dataset`: a folder of ``../shared/datasets`` (or ``$SCALESCOPE_SHARED``), skipping the test when
  absent; :func:`create_database` / :func:`drop_database` on the local PostgreSQL.
- :class:`WorkerProcess`: one real ``celery worker`` subprocess; :func:`unique_name` for datasets no other test uses.
- small meshes (:func:`off_bytes`, :func:`ellipsoid_off`, :func:`sphere_obj`) and the API helpers
  (:func:`create_key`, :func:`new_dataset`, :func:`upload`, :func:`shrec_subset`, :func:`wait_until`).
"""

from __future__ import annotations

import csv
import io
import os
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest

from bench import faultkit
from bench.faultkit import PG_ADMIN_URL
from bench.faultkit import create_database as create_database  # re-exported: the tests import it from here
from bench.faultkit import drop_database as drop_database

REPO = Path(__file__).resolve().parents[1]
REDIS_HOST, REDIS_PORT = "127.0.0.1", 6379
# pytest-xdist runs one session per worker ("gw0", "gw1", ...; `make test` runs TEST_WORKERS of them): each gets its
# own database and Redis database number, so the workers never see each other's rows, queues or rate-limit counters.
XDIST_WORKER = os.environ.get("PYTEST_XDIST_WORKER", "")
TEST_DATABASE = os.environ.get("SCALESCOPE_TEST_DATABASE", "scalescope_test") + (f"_{XDIST_WORKER}" if XDIST_WORKER
                                                                                  else "")


def celery_redis_db() -> int:
    """This session's Redis database number for its Celery fixtures, in 8..15 (0 is a developer's own stack and
    1-7 belong to tests/system/test_deploy.py's throwaway claims): one per xdist worker, else one per process."""
    index = int(XDIST_WORKER[2:]) if XDIST_WORKER.startswith("gw") else os.getpid()
    return 8 + index % 8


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


def pg_unavailable() -> str | None:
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


def unique_name(prefix: str = "t") -> str:
    """A dataset name no other test (or concurrent test session) uses."""
    return f"{prefix}-{uuid.uuid4().hex[:10]}"


def redis_unavailable() -> str | None:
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


class WorkerProcess:
    """One ``celery worker`` subprocess in its own process group (so SIGKILL reaches its pool children too)."""

    def __init__(self, env: CeleryEnv, log_path: Path, concurrency: int = 1, queues: str | None = None):
        """``queues``: the ``-Q`` value (comma-separated queue names); default every queue of ``env.queue``."""
        self.log_path = log_path
        self._log = open(log_path, "wb")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "celery", "-A", "workers.celery_app", "worker", "--pool", "prefork",
             "-c", str(concurrency), "-Q", queues or faultkit.all_queues(env.queue), "--loglevel", "INFO",
             "--without-gossip",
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
        faultkit.kill_group(self.proc)

    def stop(self) -> None:
        faultkit.stop_group(self.proc, 15)
        self._log.close()


@dataclass
class PrivateServers:
    """A private PostgreSQL and Redis, and the settings/environment that bind this process and children to them."""

    pg: faultkit.PrivatePostgres
    redis: faultkit.PrivateRedis
    settings: object  # service.config.Settings
    env: dict[str, str]
    queue: str
    logs: Path


@contextmanager
def private_servers(tmp_path: Path, name: str, task_time_limit: int, **env: str) -> Iterator[PrivateServers]:
    """Own PostgreSQL (database ``name``, migrated) and Redis servers for tests that stop, crash or restart them.

    Skips the test when the server binaries are not installed; ``env`` is added to the children's environment
    (:func:`bench.faultkit.service_env`). On exit the pooled connections go before the servers do.
    """
    from service.config import Settings
    from service.storage.db import dispose_engines

    if faultkit.shutil.which("redis-server") is None:
        pytest.skip("redis-server not installed")
    try:
        pg = faultkit.PrivatePostgres()
    except (RuntimeError, KeyError) as exc:  # no server binaries, or no postgres user to run them as
        pytest.skip(f"cannot start a private PostgreSQL: {exc}")
    redis_server = None
    try:
        redis_server = faultkit.PrivateRedis(tmp_path / "redis")
        url = pg.create_database(name)
        queue = f"{name}-{uuid.uuid4().hex[:8]}"
        settings = Settings(database_url=url, broker_url=redis_server.url(), workers=1,
                            task_time_limit=task_time_limit, celery_queue=queue)
        child_env = faultkit.service_env(url, redis_server.url(), queue,
                                         SCALESCOPE_TASK_TIME_LIMIT=str(task_time_limit), **env)
        logs = tmp_path / "logs"
        logs.mkdir()
        yield PrivateServers(pg, redis_server, settings, child_env, queue, logs)
    finally:
        dispose_engines()  # pooled connections to the private server must not outlive it
        if redis_server is not None:
            redis_server.close()
        pg.close()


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


def create_key(settings, name: str | None = None, role: str = "writer") -> tuple[str, str]:
    """A committed API key: ``(name, plaintext)``. A writer by default (as ``scalescope apikey create``): it owns
    the datasets it creates; ``role="admin"`` for a test that writes into datasets it did not create."""
    from service.storage import repository as repo
    from service.storage.db import session_scope

    name = name or f"test-{uuid.uuid4().hex[:10]}"
    with session_scope(settings) as session:
        _, plaintext = repo.create_api_key(session, name, role)
    return name, plaintext


def new_dataset(client, auth, prefix: str = "api") -> int:
    response = client.post("/api/v1/datasets", json={"name": unique_name(prefix)}, headers=auth)
    assert response.status_code == 201, response.get_data(as_text=True)
    return response.get_json()["id"]


def upload(client, auth, dataset_id: int, files: list[tuple[str, bytes]], label: str | None = None):
    """POST the files as repeated multipart ``file`` parts (and the optional label)."""
    data: dict = {"file": [(io.BytesIO(content), name) for name, content in files]}
    if label is not None:
        data["label"] = label
    return client.post(f"/api/v1/datasets/{dataset_id}/meshes", data=data, headers=auth,
                       content_type="multipart/form-data")


def shrec_subset(n_classes: int, per_class: int) -> list[tuple[Path, str]]:
    """The first ``per_class`` meshes of the first ``n_classes`` classes (alphabetical) of SHREC'11 simplified."""
    root = shared_dataset("shrec11-simplified")
    with open(root / "labels.csv", newline="") as handle:
        rows = [(root / r["file"], r["class"]) for r in csv.DictReader(handle)]
    classes = sorted({label for _, label in rows})[:n_classes]
    picked = []
    for label in classes:
        picked += [(path, c) for path, c in rows if c == label][:per_class]
    return picked


def sphere_obj(subdivisions: int = 3) -> bytes:
    """A valid closed mesh (642 vertices at s=3) as OBJ bytes."""
    import numpy as np

    from bench.meshgen import icosphere

    vertices, faces = icosphere(subdivisions)
    buffer = io.StringIO()
    np.savetxt(buffer, vertices, fmt="v %.9f %.9f %.9f")
    np.savetxt(buffer, faces + 1, fmt="f %d %d %d")
    return buffer.getvalue().encode()


def wait_until(predicate, timeout: float, what: str, interval: float = 0.25):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")
