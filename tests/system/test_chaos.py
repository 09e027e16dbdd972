"""Chaos: a 100-mesh dataset uploaded through the API, computed by 2 Celery workers and analysed, while a seeded
chaos loop kills random worker processes, restarts Redis and restarts PostgreSQL at random moments.

Everything runs on PRIVATE servers (bench/faultkit.py): a PostgreSQL cluster and a Redis of this test alone, the
API under gunicorn, two ``celery worker`` processes (concurrency 1 each: a main process and one pool process).
First an undisturbed pass (same stack, no faults) gives the reference results; then the same files go into a
second dataset under chaos. At the end every mesh of the chaos pass is ``done`` exactly once (one row per file,
one spectrum, one descriptor per parameter key), the analysis finished, and its results document equals the
undisturbed one (everything but the timings and the dataset name).

The faults (seed ``CHAOS_SEED``): the first three are one of each kind in a seeded order, then a seeded random
kind, every 2-5 s, from the first upload until the analysis is done, at most ``MAX_FAULTS``:
- kill a random worker process (SIGKILL): a pool process (its main process requeues the task at once and forks
  a new one) or a main process (the whole worker dies; it is started again and its task is redelivered after the
  visibility timeout);
- restart Redis (SIGKILL, append-only file kept, down 1 s);
- restart PostgreSQL (``-m immediate``: a crash, WAL recovery, down 1-2 s).
Clients (the uploader, the pollers) retry like ``scalescope upload`` does: a refused connection or a 5xx is
retried, a 409 duplicate means the file was stored by an earlier try.
"""

from __future__ import annotations

import json
import random
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from sqlalchemy import func, select

from bench import faultkit
from service.config import Settings
from service.pipeline import descriptor_grid, descriptor_keys, required_k_max
from service.storage.db import session_scope
from service.storage.models import Descriptor, Mesh, Spectrum
from tests.helpers import create_key, ellipsoid_off, private_servers

pytestmark = [pytest.mark.services, pytest.mark.slow, pytest.mark.timeout(900)]

CHAOS_SEED = 17
N_MESHES = 100
N_CLASSES = 5
MAX_FAULTS = 12
TIME_LIMIT = 20  # seconds; visibility timeout 1.2 * 20 + 5 = 29 s: how long a dead main process's task waits
DEADLINE = 420  # seconds for one pass (upload + compute + analysis)


def chaos_files() -> list[tuple[str, bytes, str]]:
    """100 noisy ellipsoids (162 vertices) in 5 shape classes: (name, bytes, label)."""
    axes = [(1, 1, 1), (1, 1.6, 1), (1, 1, 2.2), (1.8, 1, 1), (1, 1.4, 1.9)]
    return [(f"c{i % N_CLASSES}-{i:03d}.off", ellipsoid_off(axes[i % N_CLASSES], seed=7000 + i, noise=0.02),
             f"class{i % N_CLASSES}") for i in range(N_MESHES)]


@dataclass
class ChaosStack:
    pg: faultkit.PrivatePostgres
    redis: faultkit.PrivateRedis
    settings: Settings
    env: dict[str, str]
    logs: Path
    base: str = ""
    workers: list[faultkit.Service] = field(default_factory=list)
    api: faultkit.Service | None = None
    lock: threading.Lock = field(default_factory=threading.Lock)

    def start_worker(self, index: int) -> faultkit.Service:
        return faultkit.celery_worker(self.env, self.logs / f"worker{index}-{time.time_ns()}.log", concurrency=1)

    def worker_logs(self) -> str:
        return "\n---\n".join(w.log(3000) for w in self.workers)


@pytest.fixture()
def chaos_stack(tmp_path):
    with private_servers(tmp_path, "chaos", TIME_LIMIT, SCALESCOPE_LOG_LEVEL="INFO",
                         SCALESCOPE_UPLOAD_RATE_PER_MINUTE="100000") as s:
        stack = ChaosStack(s.pg, s.redis, s.settings, s.env, s.logs)
        try:
            stack.workers = [stack.start_worker(i) for i in range(2)]
            for worker in stack.workers:
                worker.wait_for_log(" ready.", timeout=90)
            port = faultkit.free_port()
            stack.base = f"http://127.0.0.1:{port}"
            stack.api = faultkit.gunicorn(s.env, s.logs / "api.log", port, workers=2, threads=2)
            faultkit.wait_http_ready(stack.api, stack.base, timeout=90)
            yield stack
        finally:
            for service in [*stack.workers, *([stack.api] if stack.api else [])]:
                service.stop()


# ------------------------------------------------------------------------------------------------ clients


def _call(session, method: str, url: str, deadline: float, ok=(200, 201, 202), **kwargs):
    """One API call, retried through faults (connection refused, 5xx) until it answers with one of ``ok`` or
    409; returns the response. AssertionError past ``deadline`` (monotonic)."""
    import requests

    last = None
    while time.monotonic() < deadline:
        try:
            response = session.request(method, url, timeout=15, **kwargs)
        except requests.RequestException as exc:
            last = exc
            time.sleep(0.2)
            continue
        if response.status_code in ok or response.status_code == 409:
            return response
        if response.status_code >= 500 or response.status_code == 429:
            last = f"{response.status_code} {response.text[:200]}"
            time.sleep(0.2)
            continue
        raise AssertionError(f"{method} {url}: {response.status_code} {response.text[:500]}")
    raise AssertionError(f"{method} {url}: no answer before the deadline (last: {last})")


def run_pass(stack: ChaosStack, key: str, name: str, files, deadline: float,
             gate: threading.Event | None = None) -> tuple[int, int, dict]:
    """Upload every file into a new dataset, wait until every mesh is done, analyse it; (dataset id, analysis id,
    results document). With ``gate``, the second half of the files is uploaded only once it is set (the chaos
    loop's first round of faults, one of each kind, has happened while the first half was in flight), so a fast
    machine cannot finish the pass before every kind of fault."""
    import requests

    auth = {"Authorization": f"Bearer {key}"}
    with requests.Session() as session:
        created = _call(session, "POST", f"{stack.base}/api/v1/datasets", deadline, json={"name": name},
                        headers=auth)
        if created.status_code == 409:  # created by a try whose answer was lost
            dataset_id = next(d["id"] for d in _call(session, "GET", f"{stack.base}/api/v1/datasets",
                                                     deadline).json()["items"] if d["name"] == name)
        else:
            dataset_id = created.json()["id"]
        for i, (file_name, data, label) in enumerate(files):
            if gate is not None and i == len(files) // 2:
                assert gate.wait(max(1.0, deadline - time.monotonic())), "the chaos loop's first round never ended"
            _call(session, "POST", f"{stack.base}/api/v1/datasets/{dataset_id}/meshes", deadline, headers=auth,
                  files={"file": (file_name, data)}, data={"label": label})

        while True:  # every mesh done (or failed: then the assertions below say which)
            counts = _call(session, "GET", f"{stack.base}/api/v1/datasets/{dataset_id}", deadline).json()["counts"]
            if counts["done"] + counts["failed"] == counts["total"] == len(files):
                break
            assert time.monotonic() < deadline, f"meshes not finished: {counts}\n{stack.worker_logs()}"
            time.sleep(0.5)
        assert counts["failed"] == 0, _failed(stack, dataset_id)

        started = _call(session, "POST", f"{stack.base}/api/v1/datasets/{dataset_id}/analyses", deadline,
                        json={"n_random": 5}, headers=auth)
        assert started.status_code == 202, started.text
        analysis_id = started.json()["id"]
        while True:
            status = _call(session, "GET", f"{stack.base}/api/v1/analyses/{analysis_id}", deadline).json()["status"]
            if status in ("done", "failed"):
                break
            assert time.monotonic() < deadline, f"analysis {analysis_id} still {status}\n{stack.worker_logs()}"
            time.sleep(0.5)
        assert status == "done", _call(session, "GET", f"{stack.base}/api/v1/analyses/{analysis_id}", deadline).text
        results = _call(session, "GET", f"{stack.base}/api/v1/analyses/{analysis_id}/results", deadline).json()
    return dataset_id, analysis_id, results


def _failed(stack: ChaosStack, dataset_id: int) -> str:
    with session_scope(stack.settings) as session:
        rows = session.execute(select(Mesh.id, Mesh.name, Mesh.error).where(Mesh.dataset_id == dataset_id,
                                                                             Mesh.status == "failed")).all()
    return f"failed meshes: {rows}"


# ------------------------------------------------------------------------------------------------ chaos loop


class Chaos:
    """The seeded fault loop (a thread): see the module docstring."""

    KINDS = ("kill_worker_process", "restart_redis", "restart_postgres")

    def __init__(self, stack: ChaosStack, seed: int):
        self.stack, self.rng = stack, random.Random(seed)
        self.stop = threading.Event()
        self.faults: list[tuple[float, str, str]] = []  # (seconds since start, kind, detail)
        self.error: BaseException | None = None
        self.started = time.monotonic()
        first = list(self.KINDS)
        self.rng.shuffle(first)
        self.plan = first
        self.planned = threading.Event()  # set once every kind of fault has happened once
        self.thread = threading.Thread(target=self._run, name="chaos", daemon=True)

    def __enter__(self) -> Chaos:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join(120)

    def _run(self) -> None:
        try:
            while len(self.faults) < MAX_FAULTS and not self.stop.wait(self.rng.uniform(2.0, 5.0)):
                kind = self.plan.pop(0) if self.plan else self.rng.choice(self.KINDS)
                detail = getattr(self, kind)()
                self.faults.append((round(time.monotonic() - self.started, 1), kind, detail))
                if not self.plan:
                    self.planned.set()
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            self.error = exc
            self.planned.set()  # nobody waits for a round that will not come

    def kill_worker_process(self) -> str:
        stack = self.stack
        with stack.lock:
            # every live process of both workers: main processes and their pool processes
            candidates = [(i, pid) for i, w in enumerate(stack.workers) if w.alive()
                          for pid in faultkit.descendants(w.pid)]
            if not candidates:
                return "no live worker process"
            index, pid = self.rng.choice(sorted(candidates))
            worker = stack.workers[index]
            if pid == worker.pid:  # the main process: the whole worker crashes; start a new one
                worker.kill()
                stack.workers[index] = stack.start_worker(index)
                return f"worker {index} main process {pid} (restarted)"
            try:
                faultkit.os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                return f"worker {index} pool process {pid} (already gone)"
            return f"worker {index} pool process {pid}"

    def restart_redis(self) -> str:
        self.stack.redis.restart(crash=True, down_seconds=1.0)
        return "redis SIGKILL, down 1 s"

    def restart_postgres(self) -> str:
        down = round(self.rng.uniform(1.0, 2.0), 1)
        self.stack.pg.restart("immediate", down_seconds=down)
        return f"postgres -m immediate, down {down} s"


# ------------------------------------------------------------------------------------------------ the test


def _comparable(results: dict) -> dict:
    """The results document without what legitimately differs between two runs: timings and the dataset name."""
    doc = json.loads(json.dumps(results))
    doc.pop("timings", None)
    doc.get("config", {}).pop("dataset", None)
    return doc


def test_chaos_upload_compute_analyse_equals_undisturbed_run(chaos_stack):
    stack = chaos_stack
    files = chaos_files()
    _, key = create_key(stack.settings)

    t0 = time.monotonic()
    _, _, reference = run_pass(stack, key, "undisturbed", files, time.monotonic() + DEADLINE)
    undisturbed_s = time.monotonic() - t0

    t1 = time.monotonic()
    with Chaos(stack, CHAOS_SEED) as chaos:
        dataset_id, analysis_id, disturbed = run_pass(stack, key, "chaos", files, time.monotonic() + DEADLINE,
                                                      gate=chaos.planned)
    chaos_s = time.monotonic() - t1
    assert chaos.error is None, f"the chaos loop itself failed: {chaos.error!r}"
    kinds = [kind for _, kind, _ in chaos.faults]
    print(f"\nchaos: {len(files)} meshes, undisturbed pass {undisturbed_s:.1f} s, chaos pass {chaos_s:.1f} s, "
          f"{len(kinds)} faults: " + "; ".join(f"{t} s {k}: {d}" for t, k, d in chaos.faults))
    assert set(kinds) == set(Chaos.KINDS), chaos.faults  # every kind of fault really happened

    # every mesh done exactly once: one row per file, one spectrum at k_max, one descriptor per key
    grid = descriptor_grid(stack.settings.k, stack.settings.t)
    k_max, n_keys = required_k_max(grid, stack.settings), len(descriptor_keys(grid, "4pi2"))
    with session_scope(stack.settings) as session:
        meshes = session.execute(select(Mesh.id, Mesh.name, Mesh.status, Mesh.attempts)
                                 .where(Mesh.dataset_id == dataset_id)).all()
        ids = [m.id for m in meshes]
        spectra = dict(session.execute(select(Spectrum.mesh_id, func.count()).where(Spectrum.mesh_id.in_(ids))
                                       .group_by(Spectrum.mesh_id)).all())
        k_maxes = set(session.scalars(select(Spectrum.k_max).where(Spectrum.mesh_id.in_(ids))))
        descriptors = session.execute(select(Descriptor.mesh_id, func.count(), func.count(Descriptor.key.distinct()))
                                      .where(Descriptor.mesh_id.in_(ids)).group_by(Descriptor.mesh_id)).all()
    assert sorted(m.name for m in meshes) == sorted(name for name, _, _ in files)  # no duplicate upload
    assert {m.status for m in meshes} == {"done"}
    assert all(m.attempts == 0 for m in meshes)  # every job finished (no count left behind)
    assert spectra == dict.fromkeys(ids, 1) and k_maxes == {k_max}
    assert {m: (n, d) for m, n, d in descriptors} == dict.fromkeys(ids, (n_keys, n_keys))

    # the analysis finished and its results equal the undisturbed run's
    assert disturbed["config"]["n_shapes"] == N_MESHES and disturbed["config"]["n_failed"] == 0
    assert _comparable(disturbed) == _comparable(reference)
