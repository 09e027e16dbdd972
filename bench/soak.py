"""Soak: concurrent uploads and neighbour queries against a running ScaleScope API, for a bounded time.

This process is the client (a second process next to the API and the workers): one thread uploads a new
distinct mesh (a noisy 162-vertex ellipsoid) every ``--upload-interval`` seconds, ``--query-threads`` threads
ask for the neighbours of random finished meshes, and a sampler reads the resident memory (VmRSS in
/proc/<pid>/status, summed over the process and its children) of the API and worker process trees every second.
It prints one JSON report: throughput, error count and rate (anything but a 202 upload or a well-formed 200
answer is an error), latency percentiles, memory at start/end/max and its growth, and meshes left unfinished.
With ``--hold-seconds H`` the queries go on for H more seconds without uploads (the dataset stops growing):
``memory_hold`` is the trajectory of that phase, which tells warm-up or dataset-driven growth (flat once the
dataset is fixed) from a leak (climbs with requests whatever the dataset does).

    # against a running stack (pids of the gunicorn master and the celery worker main process)
    python bench/soak.py run --url http://127.0.0.1:8000 --key ss_... --seconds 180 --api-pid P --worker-pid W

    # self-contained: private PostgreSQL + Redis + gunicorn (2 workers) + a Celery worker (2 processes)
    python bench/soak.py stack --seconds 180 > bench/results/soak.json
"""

from __future__ import annotations

import argparse
import io
import json
import random
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from bench import faultkit  # noqa: E402 - the RSS readers and the private-server helpers

FINAL = ("done", "failed")


def ellipsoid(seed: int) -> bytes:
    """A distinct noisy icosphere (162 vertices) as OFF bytes, in one of three shape classes."""
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=2)
    rng = np.random.default_rng(seed)
    axes = np.array([(1, 1, 1), (1, 1.6, 1), (1, 1, 2.2)][seed % 3], dtype=float)
    vertices = sphere.vertices * axes * (1.0 + 0.01 * rng.standard_normal((len(sphere.vertices), 1)))
    out = io.StringIO()
    out.write(f"OFF\n{len(vertices)} {len(sphere.faces)} 0\n")
    np.savetxt(out, vertices, fmt="%.9g")
    np.savetxt(out, np.column_stack([np.full(len(sphere.faces), 3), sphere.faces]), fmt="%d")
    return out.getvalue().encode()


class MemorySampler(threading.Thread):
    """RSS (KiB) of each named process tree, once per ``interval`` seconds until stopped."""

    def __init__(self, pids: dict[str, int | None], interval: float = 1.0):
        super().__init__(daemon=True)
        self.pids = {name: pid for name, pid in pids.items() if pid}
        self.interval = interval
        self.samples: dict[str, list[int]] = {name: [] for name in self.pids}
        self._halt = threading.Event()
        self._split: dict[str, int] | None = None

    def run(self) -> None:
        while not self._halt.is_set():
            for name, pid in self.pids.items():
                self.samples[name].append(faultkit.tree_rss_kib(pid))
            self._halt.wait(self.interval)

    def split(self) -> None:
        """Start a second phase: :meth:`stop` then reports the samples before and after this call separately."""
        self._split = {name: len(values) for name, values in self.samples.items()}

    @staticmethod
    def _summary(values: list[int]) -> dict:
        values = [v for v in values if v > 0]
        if not values:
            return {"samples": 0}
        return {"samples": len(values), "start_kib": values[0], "end_kib": values[-1],
                "max_kib": max(values), "growth_kib": values[-1] - values[0],
                "growth_percent": round(100.0 * (values[-1] - values[0]) / values[0], 1),
                # RSS at 0, 1/4, 1/2, 3/4 and all of the run: a leak keeps climbing, warm-up flattens
                "trajectory_kib": [values[min(len(values) - 1, int(q * (len(values) - 1)))]
                                   for q in (0, 0.25, 0.5, 0.75, 1.0)]}

    def stop(self) -> tuple[dict, dict | None]:
        """``(report of the first phase, report of the second or None without split())``."""
        self._halt.set()
        self.join(5)
        if self._split is None:
            return {name: self._summary(v) for name, v in self.samples.items()}, None
        first = {name: self._summary(v[: self._split[name]]) for name, v in self.samples.items()}
        second = {name: self._summary(v[self._split[name]:]) for name, v in self.samples.items()}
        return first, second


def _upload(session, base: str, dataset_id: int, seed: int, headers: dict) -> tuple[int, int | None]:
    response = session.post(f"{base}/api/v1/datasets/{dataset_id}/meshes", headers=headers, timeout=30,
                            files={"file": (f"soak-{seed}.off", ellipsoid(seed))}, data={"label": f"c{seed % 3}"})
    return response.status_code, (response.json().get("id") if response.status_code == 202 else None)


def _statuses(session, base: str, dataset_id: int) -> dict[int, str]:
    found, page = {}, 1
    while True:
        body = session.get(f"{base}/api/v1/datasets/{dataset_id}/meshes", params={"per_page": 500, "page": page},
                           timeout=30).json()
        found.update({m["id"]: m["status"] for m in body["items"]})
        if page * body["per_page"] >= body["total"]:
            return found
        page += 1


class _Load:
    """The load phase's shared state and its threads: one uploader, one refresher of the finished meshes and the
    neighbour queriers, each until its stop time."""

    def __init__(self, base: str, headers: dict, dataset_id: int, done_ids: list[int], *, seconds: float,
                 hold_seconds: float, seed: int, seed_meshes: int, upload_interval: float, k: int):
        self.base, self.headers, self.dataset_id, self.done_ids = base, headers, dataset_id, done_ids
        self.seed, self.seed_meshes, self.upload_interval, self.k = seed, seed_meshes, upload_interval, k
        self.lock = threading.Lock()
        self.uploads = {"sent": 0, "accepted": 0, "refused": {}}
        self.queries = {"sent": 0, "ok": 0, "latencies": []}
        self.errors: list[str] = []
        self.stop_at = time.monotonic() + seconds
        self.queries_stop_at = self.stop_at + hold_seconds  # queries (and the list refresher) go on without uploads

    def uploader(self) -> None:
        import requests

        counter = self.seed_meshes
        with requests.Session() as session:
            while time.monotonic() < self.stop_at:
                t0 = time.monotonic()
                try:
                    status, _ = _upload(session, self.base, self.dataset_id, self.seed * 100_000 + counter,
                                        self.headers)
                except requests.RequestException as exc:
                    status = f"{type(exc).__name__}"
                counter += 1
                self._count_upload(status)
                time.sleep(max(0.0, self.upload_interval - (time.monotonic() - t0)))

    def _count_upload(self, status: int | str) -> None:
        with self.lock:
            self.uploads["sent"] += 1
            if status == 202:
                self.uploads["accepted"] += 1
            else:
                self.uploads["refused"][str(status)] = self.uploads["refused"].get(str(status), 0) + 1
                self.errors.append(f"upload: {status}")

    def refresher(self) -> None:  # the neighbour queries pick among the meshes finished so far
        import requests

        with requests.Session() as session:
            while time.monotonic() < self.queries_stop_at:
                try:
                    ids = [m for m, s in _statuses(session, self.base, self.dataset_id).items() if s == "done"]
                    with self.lock:
                        self.done_ids[:] = ids
                except requests.RequestException:
                    pass
                time.sleep(1.0)

    def querier(self, slot: int) -> None:
        import requests

        rng = random.Random(self.seed * 1000 + slot)
        with requests.Session() as session:
            while time.monotonic() < self.queries_stop_at:
                with self.lock:
                    mesh_id = rng.choice(self.done_ids)
                t0 = time.perf_counter()
                try:
                    problem = self._query(session, mesh_id)
                except requests.RequestException as exc:
                    problem = f"neighbors: {type(exc).__name__}"
                elapsed = time.perf_counter() - t0
                with self.lock:
                    self.queries["sent"] += 1
                    self.queries["latencies"].append(elapsed)
                    if problem:
                        self.errors.append(problem)
                    else:
                        self.queries["ok"] += 1

    def _query(self, session, mesh_id: int) -> str | None:
        """One neighbour query; what is wrong with its answer, or None."""
        response = session.get(f"{self.base}/api/v1/meshes/{mesh_id}/neighbors", params={"k": self.k}, timeout=30)
        if response.status_code != 200:
            return f"neighbors: {response.status_code}"
        items = response.json()["neighbors"]
        distances = [n["distance"] for n in items]
        ids = [n["id"] for n in items]
        if not items or mesh_id in ids or len(set(ids)) != len(ids) or distances != sorted(distances):
            return "neighbors: malformed answer"
        return None

    def counts(self) -> dict:
        with self.lock:
            return {"queries": self.queries["sent"], "ok": self.queries["ok"], "errors": len(self.errors)}


def _seed_dataset(http, base: str, headers: dict, seed: int, seed_meshes: int) -> int:
    """A new dataset with ``seed_meshes`` finished meshes (so that neighbour queries have something to rank)."""
    created = http.post(f"{base}/api/v1/datasets", json={"name": f"soak-{time.time_ns()}"}, headers=headers,
                        timeout=30)
    created.raise_for_status()
    dataset_id = created.json()["id"]
    for i in range(seed_meshes):
        status, _ = _upload(http, base, dataset_id, seed * 100_000 + i, headers)
        if status != 202:
            raise SystemExit(f"seeding upload answered {status}")
    faultkit.wait_until(lambda: list(_statuses(http, base, dataset_id).values()).count("done") >= seed_meshes,
                        180, "the seed meshes to finish", interval=0.5)
    return dataset_id


def _settle(http, base: str, dataset_id: int, settle_seconds: float) -> tuple[dict[int, str], list[int]]:
    """Every accepted mesh must finish: wait for the queue to drain (bounded); (final statuses, unfinished ids)."""
    settle_deadline = time.monotonic() + settle_seconds
    while True:
        final = _statuses(http, base, dataset_id)
        stuck = [m for m, s in final.items() if s not in FINAL]
        if not stuck or time.monotonic() > settle_deadline:
            return final, stuck
        time.sleep(0.5)


def run(base: str, key: str, seconds: float, *, api_pid: int | None = None, worker_pid: int | None = None,
        seed_meshes: int = 6, upload_interval: float = 0.5, query_threads: int = 2, k: int = 5,
        settle_seconds: float = 90.0, seed: int = 0, hold_seconds: float = 0.0) -> dict:
    """The soak itself (module docstring); returns the report."""
    import requests

    base = base.rstrip("/")
    headers = {"Authorization": f"Bearer {key}"}
    http = requests.Session()
    dataset_id = _seed_dataset(http, base, headers, seed, seed_meshes)
    done_ids = [m for m, s in _statuses(http, base, dataset_id).items() if s == "done"]
    load = _Load(base, headers, dataset_id, done_ids, seconds=seconds, hold_seconds=hold_seconds, seed=seed,
                 seed_meshes=seed_meshes, upload_interval=upload_interval, k=k)

    sampler = MemorySampler({"api": api_pid, "worker": worker_pid})
    sampler.start()
    started = time.monotonic()
    upload_thread = threading.Thread(target=load.uploader)
    threads = [upload_thread, threading.Thread(target=load.refresher)]
    threads += [threading.Thread(target=load.querier, args=(i,)) for i in range(query_threads)]
    for thread in threads:
        thread.start()
    upload_thread.join()
    elapsed = time.monotonic() - started
    load_counts = load.counts()
    hold_meshes_start = len(done_ids)
    if hold_seconds > 0:
        sampler.split()
    for thread in threads:
        thread.join()
    hold_elapsed = time.monotonic() - started - elapsed

    final, stuck = _settle(http, base, dataset_id, settle_seconds)
    memory, memory_hold = sampler.stop()
    http.close()
    report = _report(load, load_counts, elapsed, base=base, dataset_id=dataset_id, memory=memory, final=final,
                     stuck=stuck)
    if memory_hold is not None:
        hold_queries = load.queries["sent"] - load_counts["queries"]
        report["hold"] = {"seconds": round(hold_elapsed, 1), "queries": hold_queries,
                          "ok": load.queries["ok"] - load_counts["ok"],
                          "errors": len(load.errors) - load_counts["errors"],
                          "per_second": round(hold_queries / hold_elapsed, 1) if hold_elapsed else 0.0,
                          "done_meshes_at_start": hold_meshes_start}
        report["memory_hold"] = memory_hold
    return report


def _report(load: _Load, load_counts: dict, elapsed: float, *, base: str, dataset_id: int, memory: dict,
            final: dict[int, str], stuck: list[int]) -> dict:
    """The load phase's figures (uploads + queries over ``seconds``); the hold phase is reported apart."""
    uploads, queries, errors = load.uploads, load.queries, load.errors
    latencies_ms = np.asarray(queries["latencies"][: load_counts["queries"]]) * 1000.0
    total = uploads["sent"] + queries["sent"]
    p50, p99 = (np.percentile(latencies_ms, [50, 99]) if latencies_ms.size else (float("nan"),) * 2)
    return {
        "url": base, "dataset_id": dataset_id, "seconds": round(elapsed, 1),
        "uploads": {"sent": uploads["sent"], "accepted": uploads["accepted"], "refused": uploads["refused"],
                    "per_second": round(uploads["sent"] / elapsed, 2)},
        "queries": {"sent": load_counts["queries"], "ok": load_counts["ok"],
                    "per_second": round(load_counts["queries"] / elapsed, 1),
                    "latency_ms": {"p50": round(float(p50), 2), "p99": round(float(p99), 2)}},
        "errors": len(errors), "error_rate": round(len(errors) / total, 6) if total else 0.0,
        "first_errors": errors[:10],
        "memory": memory,
        "meshes": {"total": len(final), "done": sum(s == "done" for s in final.values()),
                   "failed": sum(s == "failed" for s in final.values()), "stuck": len(stuck)},
    }


def stack(seconds: float, *, api_workers: int = 2, worker_concurrency: int = 2, **options) -> dict:
    """Start private PostgreSQL, Redis, gunicorn and a Celery worker (bench/faultkit.py), soak, stop them all."""
    import tempfile
    import uuid

    from service.config import Settings
    from service.storage import repository as repo
    from service.storage.db import dispose_engines, session_scope

    tmp = Path(tempfile.mkdtemp(prefix="scalescope-soak-"))
    pg = faultkit.PrivatePostgres()
    services: list[faultkit.Service] = []
    redis_server = None
    try:
        redis_server = faultkit.PrivateRedis(tmp / "redis")
        url = pg.create_database("soak")
        env = faultkit.service_env(url, redis_server.url(), f"soak-{uuid.uuid4().hex[:8]}",
                                   SCALESCOPE_LOG_LEVEL="WARNING")
        with session_scope(Settings(database_url=url)) as session:
            _, key = repo.create_api_key(session, "soak")
        worker = faultkit.celery_worker(env, tmp / "worker.log", concurrency=worker_concurrency)
        services.append(worker)
        port = faultkit.free_port()
        api = faultkit.gunicorn(env, tmp / "api.log", port, workers=api_workers)
        services.append(api)
        worker.wait_for_log(" ready.", timeout=60)
        faultkit.wait_http_ready(api, f"http://127.0.0.1:{port}")
        report = run(f"http://127.0.0.1:{port}", key, seconds, api_pid=api.pid, worker_pid=worker.pid, **options)
        report["stack"] = {"api_workers": api_workers, "worker_concurrency": worker_concurrency,
                           "postgres": "private", "redis": "private (appendonly)"}
        return report
    finally:
        for service in reversed(services):
            service.stop()
        dispose_engines()
        if redis_server is not None:
            redis_server.close()
        pg.close()
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    for name in ("run", "stack"):
        p = sub.add_parser(name)
        p.add_argument("--seconds", type=float, default=180.0)
        p.add_argument("--seed-meshes", type=int, default=6)
        p.add_argument("--upload-interval", type=float, default=0.5, help="seconds between uploads")
        p.add_argument("--query-threads", type=int, default=2)
        p.add_argument("--k", type=int, default=5)
        p.add_argument("--hold-seconds", type=float, default=0.0,
                       help="then this many seconds of queries without uploads (memory_hold: plateau or leak?)")
        if name == "run":
            p.add_argument("--url", required=True)
            p.add_argument("--key", required=True, help="an API key (scalescope apikey create NAME)")
            p.add_argument("--api-pid", type=int, help="gunicorn master pid (RSS of it and its workers)")
            p.add_argument("--worker-pid", type=int, help="celery worker main pid (RSS of it and its pool)")
    args = parser.parse_args()
    options = {"seed_meshes": args.seed_meshes, "upload_interval": args.upload_interval,
               "query_threads": args.query_threads, "k": args.k, "hold_seconds": args.hold_seconds}
    if args.command == "run":
        report = run(args.url, args.key, args.seconds, api_pid=args.api_pid, worker_pid=args.worker_pid, **options)
    else:
        report = stack(args.seconds, **options)
    print(json.dumps(report, indent=2))
    sys.exit(0 if report["errors"] == 0 and report["meshes"]["stuck"] == 0 else 1)


if __name__ == "__main__":
    main()
