"""Faults with real processes on loopback: each test runs on a PRIVATE PostgreSQL and Redis (bench/faultkit.py),
so killing and restarting them does not disturb other tests or colleagues.

- a Celery worker SIGKILLed while one child computes a FAUST spectrum and the other runs an analysis;
- Redis restarted (killed) while tasks are queued and a worker is busy;
- PostgreSQL restarted (crashed, ``-m immediate``) while two worker processes write;
- the API (gunicorn) killed and started again in the middle of a stream of uploads;
- and the short (~20 s) version of the soak of bench/soak.py.

After recovery every accepted mesh is ``done`` (or ``failed`` with a reason), each has exactly one spectrum per
(mesh, k_max) and exactly one descriptor per parameter set of the grid, and analyses finish (or fail) and can be
re-run. All waits have deadlines; every process started is stopped in a ``finally``.

These are the slowest tests of the suite (a redelivery waits for the visibility timeout, 12 s here).
"""

from __future__ import annotations

import hashlib
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import pytest
from sqlalchemy import func, select

from bench import faultkit
from service.config import Settings
from service.pipeline import descriptor_grid, required_k_max
from service.storage import repository as repo
from service.storage.db import session_scope
from service.storage.models import Analysis, Dataset, Descriptor, Figure, Mesh, Spectrum
from tests.helpers import ellipsoid_off, private_servers, shared_dataset

pytestmark = [pytest.mark.services, pytest.mark.slow]

# seconds (an analysis with its report takes 2.5-5 s under load); visibility timeout = 1.2 * 12 + 5 = 19.4 s: how
# long a killed worker's task waits
TIME_LIMIT = 12


@dataclass
class Stack:
    """Private servers and the settings/environment that bind workers, API and this process to them."""

    pg: faultkit.PrivatePostgres
    redis: faultkit.PrivateRedis
    settings: Settings
    env: dict[str, str]
    queue: str
    producer: object
    logs: Path

    @property
    def grid(self):
        return descriptor_grid(self.settings.k, self.settings.t)

    @property
    def k_max(self) -> int:
        return required_k_max(self.grid, self.settings)

    def worker(self, name: str, concurrency: int = 1) -> faultkit.Service:
        worker = faultkit.celery_worker(self.env, self.logs / f"{name}.log", concurrency=concurrency)
        worker.wait_for_log(" ready.", timeout=60)
        return worker


@pytest.fixture()
def stack(tmp_path):
    # the rate limits are raised: these tests measure faults and load, and a fast machine's soak would otherwise
    # meet the per-key read limit (429s counted as errors)
    with private_servers(tmp_path, "faults", TIME_LIMIT, SCALESCOPE_LOG_LEVEL="INFO",
                         SCALESCOPE_READ_RATE_PER_MINUTE="10000000",
                         SCALESCOPE_UPLOAD_RATE_PER_MINUTE="10000000") as s:
        yield Stack(s.pg, s.redis, s.settings, s.env, s.queue, faultkit.producer(s.redis.url(), s.queue, TIME_LIMIT),
                    s.logs)


def faust_files(n: int) -> list[tuple[str, bytes]]:
    root = shared_dataset("faust-5k")
    paths = sorted((root / "meshes").glob("*.off"))[:n]
    return [(p.name, p.read_bytes()) for p in paths]


def small_files(n: int, seed: int = 0) -> list[tuple[str, bytes]]:
    """Noisy ellipsoids of 162 vertices in 3 shape classes (dense solve, ~0.1 s each)."""
    axes = [(1, 1, 1), (1, 1.6, 1), (1, 1, 2.2)]
    return [(f"e{seed}-{i}.off", ellipsoid_off(axes[i % 3], seed=seed * 1000 + i)) for i in range(n)]


def add_meshes(stack: Stack, files: list[tuple[str, bytes]], prefix: str) -> tuple[int, list[int]]:
    with session_scope(stack.settings) as session:
        dataset = repo.get_or_create_dataset(session, f"{prefix}-{uuid.uuid4().hex[:6]}")
        ids = [repo.add_mesh(session, dataset, data, name=name, fmt="off", label=f"c{i % 3}").id
               for i, (name, data) in enumerate(files)]
        return dataset.id, ids


def statuses(stack: Stack, ids: list[int]) -> dict[int, str]:
    with session_scope(stack.settings) as session:
        return dict(session.execute(select(Mesh.id, Mesh.status).where(Mesh.id.in_(ids))).all())


def wait_final(stack: Stack, ids: list[int], timeout: float, logs: list[faultkit.Service] = ()) -> dict[int, str]:
    def final():
        current = statuses(stack, ids)
        return current if all(s in ("done", "failed") for s in current.values()) else None

    try:
        return faultkit.wait_until(final, timeout, f"meshes {ids} done or failed", interval=0.25)
    except AssertionError as exc:
        raise AssertionError(f"{exc}: {statuses(stack, ids)}\n" + "\n---\n".join(w.log() for w in logs)) from None


def assert_rows_exact(stack: Stack, ids: list[int]) -> None:
    """Every mesh done, with one spectrum at k_max and exactly one descriptor per key of the grid."""
    from service.pipeline import descriptor_keys

    n_keys = len(descriptor_keys(stack.grid, "4pi2"))  # HKS, WKS per (K, T); SIHKS, ShapeDNA per K (issue 11)
    with session_scope(stack.settings) as session:
        meshes = {m.id: m for m in session.scalars(select(Mesh).where(Mesh.id.in_(ids)))}
        spectra = dict(session.execute(select(Spectrum.mesh_id, func.count()).where(Spectrum.mesh_id.in_(ids))
                                       .group_by(Spectrum.mesh_id)).all())
        k_max = dict(session.execute(select(Spectrum.mesh_id, Spectrum.k_max).where(Spectrum.mesh_id.in_(ids))).all())
        keys = session.execute(select(Descriptor.mesh_id, func.count(), func.count(Descriptor.key.distinct()))
                               .where(Descriptor.mesh_id.in_(ids)).group_by(Descriptor.mesh_id)).all()
        vectors = session.execute(select(Descriptor.mesh_id, Descriptor.kind, Descriptor.K, Descriptor.T,
                                         func.length(Descriptor.vector)).where(Descriptor.mesh_id.in_(ids))).all()
    for mesh_id in ids:
        mesh = meshes[mesh_id]
        assert (mesh.status, mesh.error) == ("done", None), (mesh_id, mesh.status, mesh.error)
        assert mesh.n_vertices and mesh.area
        assert spectra.get(mesh_id) == 1 and k_max[mesh_id] == stack.k_max, mesh_id
    assert {m: (n, d) for m, n, d in keys} == {m: (n_keys, n_keys) for m in ids}
    # no half-written vector: (2T,) float64, or (K,) for ShapeDNA
    assert all(length == (K if kind == "ShapeDNA" else 2 * T) * 8 for _, kind, K, T, length in vectors)


# ------------------------------------------------------------------------------------------------ worker kill


def test_worker_sigkilled_mid_spectrum_and_mid_analysis(stack):
    from workers.tasks import analysis_parameters

    worker = stack.worker("w1", concurrency=2)
    workers = [worker]
    try:
        dataset_a, small = add_meshes(stack, small_files(12), "analysis")
        faultkit.send_meshes(stack.producer, stack.queue, small)
        wait_final(stack, small, 60, workers)
        with session_scope(stack.settings) as session:
            analysis_id = repo.create_analysis(session, session.get(Dataset, dataset_a),
                                               analysis_parameters(n_random=5)).id
        _, faust = add_meshes(stack, faust_files(3), "faust")
        faultkit.send_analysis(stack.producer, stack.queue, analysis_id)
        faultkit.send_meshes(stack.producer, stack.queue, faust)

        def both_in_flight():
            with session_scope(stack.settings) as session:
                running = session.get(Analysis, analysis_id).status == "running"
            return running and "computing" in statuses(stack, faust).values()

        faultkit.wait_until(both_in_flight, 30, "an analysis running and a FAUST mesh computing", interval=0.02)
        worker.kill()  # the main process and both pool children, no cleanup
        with session_scope(stack.settings) as session:
            assert session.get(Analysis, analysis_id).status == "running"  # left behind mid-run
        killed = [m for m, s in statuses(stack, faust).items() if s == "computing"]
        assert killed
        with session_scope(stack.settings) as session:  # the killed computation wrote nothing
            assert session.scalar(select(func.count()).select_from(Spectrum)
                                  .where(Spectrum.mesh_id.in_(killed))) == 0

        workers.append(stack.worker("w2", concurrency=2))  # redelivery after the visibility timeout
        wait_final(stack, faust, 90, workers)
        assert_rows_exact(stack, small + faust)

        def analysis_final():
            with session_scope(stack.settings) as session:
                analysis = session.get(Analysis, analysis_id)
                return analysis.status if analysis.status in ("done", "failed") else None

        if faultkit.wait_until(analysis_final, 60, "the analysis") != "done":
            with session_scope(stack.settings) as session:  # say why (under heavy load: the 12 s time limit)
                raise AssertionError(f"analysis failed: {session.get(Analysis, analysis_id).error}")
        with session_scope(stack.settings) as session:
            figures = session.scalar(select(func.count()).select_from(Figure).where(Figure.analysis_id == analysis_id))
            analysis = session.get(Analysis, analysis_id)
            assert analysis.results["config"]["n_shapes"] == 12 and analysis.report and figures > 0
            analysis.status = "queued"  # re-run the same analysis: it replaces its results and figures
        faultkit.send_analysis(stack.producer, stack.queue, analysis_id)
        faultkit.wait_until(lambda: analysis_final() == "done" and _finished_after_requeue(stack, analysis_id),
                            60, "the re-run")
        with session_scope(stack.settings) as session:
            assert session.scalar(select(func.count()).select_from(Figure)
                                  .where(Figure.analysis_id == analysis_id)) == figures
    finally:
        for w in workers:
            w.stop()


def _finished_after_requeue(stack: Stack, analysis_id: int) -> bool:
    with session_scope(stack.settings) as session:
        analysis = session.get(Analysis, analysis_id)
        return analysis.finished_at is not None and analysis.started_at is not None and \
            analysis.finished_at > analysis.started_at and analysis.stage == "done"


# ------------------------------------------------------------------------------------------------ Redis


def test_redis_killed_while_tasks_are_queued(stack):
    worker = stack.worker("w1", concurrency=1)
    workers = [worker]
    try:
        _, faust = add_meshes(stack, faust_files(1), "redis-faust")
        _, small = add_meshes(stack, small_files(5, seed=1), "redis-small")
        faultkit.send_meshes(stack.producer, stack.queue, faust + small)  # one busy child, five queued
        faultkit.wait_until(lambda: statuses(stack, faust)[faust[0]] == "computing", 30, "the FAUST mesh computing",
                            interval=0.02)
        import redis

        queued = redis.Redis(port=stack.redis.port).llen(stack.queue)
        assert queued >= 4  # still in the broker when it dies
        stack.redis.restart(crash=True, down_seconds=1.0)  # SIGKILL: only the append-only file survives
        ids = faust + small
        wait_final(stack, ids, 90, workers)  # the same worker reconnects and drains the queue
        assert_rows_exact(stack, ids)
    finally:
        for w in workers:
            w.stop()


def test_redis_without_persistence_loses_queued_tasks_and_compute_recovers_them(stack, tmp_path):
    """Without the append-only file a Redis restart drops the queued messages: the meshes stay ``queued`` in the
    database (the source of truth), and ``scalescope compute`` sends them again. This is why docker-compose.yml
    runs Redis with ``--appendonly yes``."""
    volatile = faultkit.PrivateRedis(tmp_path / "volatile", appendonly=False)
    worker = None
    try:
        env = {**stack.env, "CELERY_BROKER_URL": volatile.url()}
        dataset_id, ids = add_meshes(stack, small_files(4, seed=4), "volatile")
        faultkit.send_meshes(faultkit.producer(volatile.url(), stack.queue, TIME_LIMIT), stack.queue, ids)
        volatile.restart(crash=True)
        worker = faultkit.celery_worker(env, stack.logs / "volatile-worker.log")
        worker.wait_for_log(" ready.", timeout=60)
        time.sleep(1.0)
        assert set(statuses(stack, ids).values()) == {"queued"}  # the messages are gone, the rows are not
        with session_scope(stack.settings) as session:
            name = session.get(Dataset, dataset_id).name
        import subprocess
        import sys

        # the recovery step: `scalescope compute --dataset NAME` re-sends every queued mesh
        done = subprocess.run([sys.executable, "-c", "from cli import main; main()", "compute", "--dataset",
                               name], env=env, capture_output=True, text=True, timeout=120, cwd=faultkit.REPO)
        assert done.returncode == 0, done.stderr[-3000:]
        assert "4 mesh(es) computed via celery" in done.stdout and "0 failed" in done.stdout, done.stdout
        assert_rows_exact(stack, ids)
    finally:
        if worker is not None:
            worker.stop()
        volatile.close()


# ------------------------------------------------------------------------------------------------ PostgreSQL


def test_postgres_crashed_while_workers_write(stack):
    worker = stack.worker("w1", concurrency=2)
    try:
        _, ids = add_meshes(stack, small_files(10, seed=2) + faust_files(2), "pg")
        faultkit.send_meshes(stack.producer, stack.queue, ids)
        faultkit.wait_until(lambda: list(statuses(stack, ids).values()).count("done") >= 2, 60, "two meshes done",
                            interval=0.02)
        stack.pg.restart("immediate", down_seconds=2.0)  # a crash: connections cut, WAL recovery on start
        final = wait_final(stack, ids, 120, [worker])
        assert set(final.values()) == {"done"}, final
        assert_rows_exact(stack, ids)
        assert "OperationalError" in worker.log(200_000)  # the fault really hit the workers
    finally:
        worker.stop()


# ------------------------------------------------------------------------------------------------ API


def test_api_killed_and_restarted_during_uploads(stack):
    import requests

    from tests.helpers import create_key

    port = faultkit.free_port()
    base = f"http://127.0.0.1:{port}"
    worker = stack.worker("w1", concurrency=2)
    api = faultkit.gunicorn(stack.env, stack.logs / "api-1.log", port)
    servers = [api]
    try:
        faultkit.wait_http_ready(api, base)
        _, key = create_key(stack.settings)
        auth = {"Authorization": f"Bearer {key}"}
        dataset_id = requests.post(f"{base}/api/v1/datasets", json={"name": "uploads"}, headers=auth).json()["id"]
        files = small_files(16, seed=3)
        outcome: dict[str, int] = {}
        connection_errors = [0]

        def uploader():
            # like `scalescope upload`: retry a file until the server answers; 409 means it was stored before
            with requests.Session() as session:
                for name, data in files:
                    deadline = time.monotonic() + 60
                    while time.monotonic() < deadline:
                        try:
                            response = session.post(f"{base}/api/v1/datasets/{dataset_id}/meshes", headers=auth,
                                                    files={"file": (name, data)}, data={"label": "e"}, timeout=10)
                        except requests.RequestException:
                            connection_errors[0] += 1
                            time.sleep(0.1)
                            continue
                        outcome[name] = response.status_code
                        break
                    time.sleep(0.05)

        thread = threading.Thread(target=uploader, daemon=True)
        thread.start()
        faultkit.wait_until(lambda: len(outcome) >= 5, 60, "five uploads answered", interval=0.02)
        api.kill()  # master and workers at once, mid-stream
        time.sleep(0.5)
        restarted = faultkit.gunicorn(stack.env, stack.logs / "api-2.log", port)
        servers.append(restarted)
        faultkit.wait_http_ready(restarted, base)
        thread.join(120)
        assert not thread.is_alive()

        assert set(outcome) == {name for name, _ in files}
        assert set(outcome.values()) <= {202, 409}, outcome  # stored exactly once, never a 5xx
        assert connection_errors[0] > 0  # the restart really happened under the client
        with session_scope(stack.settings) as session:
            rows = session.execute(select(Mesh.id, Mesh.sha256).where(Mesh.dataset_id == dataset_id)).all()
        assert sorted(sha for _, sha in rows) == sorted(hashlib.sha256(d).hexdigest() for _, d in files)
        ids = [mesh_id for mesh_id, _ in rows]
        wait_final(stack, ids, 90, [worker])
        assert_rows_exact(stack, ids)
    finally:
        for server in servers:
            server.stop()
        worker.stop()


# ------------------------------------------------------------------------------------------------ soak


def test_short_soak_holds_with_no_errors(stack):
    """bench/soak.py for ~20 s: concurrent uploads and neighbour queries from a second process."""
    import json
    import subprocess
    import sys

    from tests.helpers import create_key

    port = faultkit.free_port()
    base = f"http://127.0.0.1:{port}"
    worker = stack.worker("w1", concurrency=1)
    api = faultkit.gunicorn(stack.env, stack.logs / "api.log", port)
    try:
        faultkit.wait_http_ready(api, base)
        _, key = create_key(stack.settings)

        def soak() -> dict:
            out = subprocess.run(
                [sys.executable, str(faultkit.REPO / "bench" / "soak.py"), "run", "--url", base, "--key", key,
                 "--seconds", "20", "--api-pid", str(api.pid), "--worker-pid", str(worker.pid), "--seed-meshes", "4"],
                capture_output=True, text=True, timeout=180, cwd=faultkit.REPO, env=stack.env)
            assert out.stdout.strip(), out.stderr[-3000:]
            return json.loads(out.stdout)

        report = soak()
        # (an occasional "neighbors: 500" here was a shared index file rebuilt in a loop under uploads: fixed, and
        # covered by tests/integration/test_neighbors_index.py; the soak no longer gets a second try)
        assert report["errors"] == 0 and report["error_rate"] == 0.0, report
        assert report["uploads"]["accepted"] > 0 and report["queries"]["ok"] > 0
        assert report["memory"]["api"]["samples"] >= 3 and report["memory"]["api"]["start_kib"] > 0
        assert report["memory"]["worker"]["end_kib"] > 0
        assert report["meshes"]["stuck"] == 0, report["meshes"]
    finally:
        api.stop()
        worker.stop()


# ------------------------------------------------------------------------------------------------ poison mesh


def test_poison_mesh_fails_after_max_attempts_and_retry_failed_sends_it_again(stack):
    """A mesh whose job kills its worker process every time (tests/crashing_worker.py's trigger
    SCALESCOPE_TEST_CRASH_MESH, like an out-of-memory kill) ends ``failed`` "worker lost 3 times" while the other meshes
    finish; ``scalescope compute --retry-failed`` starts a fresh count (and, with the cause gone, computes it)."""
    import subprocess
    import sys

    files = small_files(6, seed=5)
    files[2] = ("poison-2.off", files[2][1])  # a valid mesh: only the trigger makes it deadly
    dataset_id, ids = add_meshes(stack, files, "poison")
    poison = ids[2]
    crashing = {**stack.env, "SCALESCOPE_TEST_CRASH_MESH": "poison-*", "SCALESCOPE_MAX_ATTEMPTS": "3"}
    worker = faultkit.celery_worker(crashing, stack.logs / "poison-1.log", concurrency=2,
                                    app="tests.crashing_worker")
    workers = [worker]
    try:
        worker.wait_for_log(" ready.", timeout=60)
        faultkit.send_meshes(stack.producer, stack.queue, ids)
        final = wait_final(stack, ids, 120, workers)
        assert final[poison] == "failed" and all(final[m] == "done" for m in ids if m != poison), final
        assert_rows_exact(stack, [m for m in ids if m != poison])
        with session_scope(stack.settings) as session:
            mesh = session.get(Mesh, poison)
            assert mesh.error_code == "worker_lost" and mesh.error.startswith("worker lost 3 times"), mesh.error
            assert mesh.attempts == 4  # three deliveries died, the fourth found the count past the limit
            assert session.scalar(select(func.count()).select_from(Spectrum).where(Spectrum.mesh_id == poison)) == 0
            name = session.get(Dataset, dataset_id).name
        assert worker.alive() and "WorkerLostError" in worker.log(200_000)  # the pool really lost its children

        def retry_failed(env) -> str:
            done = subprocess.run([sys.executable, "-c", "from cli import main; main()", "compute",
                                   "--dataset", name, "--retry-failed"], env=env, capture_output=True, text=True,
                                  timeout=180, cwd=faultkit.REPO)
            assert done.returncode == 0, done.stderr[-3000:]
            return done.stdout

        # still deadly (the crashing worker still runs): sent again with a fresh count, so it fails after three more
        # lost workers (not at once)
        assert "1 mesh(es) computed via celery" in retry_failed(crashing)
        with session_scope(stack.settings) as session:
            mesh = session.get(Mesh, poison)
            assert (mesh.status, mesh.attempts) == ("failed", 4) and mesh.error.startswith("worker lost 3 times")
        worker.stop()
        workers.append(stack.worker("healthy", concurrency=1))  # the cause is gone (no trigger)
        assert "0 failed" in retry_failed(stack.env)
        assert_rows_exact(stack, ids)
        with session_scope(stack.settings) as session:
            assert session.get(Mesh, poison).attempts == 0  # a finished job leaves no count behind
    finally:
        for w in workers:
            w.stop()
