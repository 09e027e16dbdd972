"""Service benchmark (issue 7, item 6): meshes per second from upload to stored descriptors through the API
(gunicorn, 2 workers x 4 threads) and 2 Celery worker processes, on FAUST-5k and SHREC'11; then the neighbours
endpoint at 600 stored shapes (SHREC'11) and at 100,000 (synthetic descriptor rows bulk-inserted through the
storage models), p50/p99 latency and requests/s with bench/api_load.py's client.

Everything runs on throwaway infrastructure: a PostgreSQL database created for this run and dropped after it,
Redis database 15 with a queue of its own (only this run's keys are deleted). Uploads go one file per request
from ONE client thread (two concurrent uploads into one dataset race for the same ``position`` and one gets a
500: see bench/README.md); the clock runs from the first upload to the last mesh ``done`` in the database.
CPU seconds of the server processes come from getrusage(RUSAGE_CHILDREN) after they stop.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/service_throughput.py [--quick] [--out PATH]

``--quick``: 10 FAUST + 60 SHREC'11 meshes, 10,000 synthetic rows, 3 s of load per point.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import os
import resource
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import api_load  # noqa: E402  (the load client of the API engineer)
from descriptors import shared_root  # noqa: E402

from bench import faultkit  # noqa: E402
from cli.bench import write_result  # noqa: E402

PG_ADMIN = os.environ.get("SCALESCOPE_BENCH_PG", "postgresql://postgres@127.0.0.1:5432/postgres")
REDIS_URL = os.environ.get("SCALESCOPE_BENCH_REDIS", "redis://127.0.0.1:6379/15")
API_KEY = "bench-" + uuid.uuid4().hex


def children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def admin(sql: str) -> None:
    import psycopg

    with psycopg.connect(PG_ADMIN, autocommit=True) as conn:
        conn.execute(sql)


def labelled(folder: Path, limit: int | None) -> list[tuple[Path, str]]:
    with open(folder / "labels.csv", newline="") as fh:
        rows = [(folder / r["file"], r["class"]) for r in csv.DictReader(fh)]
    return rows[:limit] if limit else rows


def upload_throughput(base: str, name: str, files: list[tuple[Path, str]], settings, threads: int = 1) -> dict:
    """Create a dataset, upload every file (one per request, ``threads`` clients), wait until all are done."""
    import requests

    from service.storage import repository as repo
    from service.storage.db import session_scope

    auth = {"Authorization": f"Bearer {API_KEY}"}
    created = requests.post(f"{base}/api/v1/datasets", json={"name": name}, headers=auth, timeout=30)
    created.raise_for_status()
    dataset_id = created.json()["id"]
    errors: list[str] = []
    upload_ms: list[float] = []
    queue = list(files)
    lock = threading.Lock()

    def client() -> None:
        with requests.Session() as session:
            while True:
                with lock:
                    if not queue:
                        return
                    path, label = queue.pop(0)
                t0 = time.perf_counter()
                with open(path, "rb") as fh:
                    r = session.post(f"{base}/api/v1/datasets/{dataset_id}/meshes", headers=auth, timeout=120,
                                     files={"file": (path.name, fh)}, data={"label": label})
                upload_ms.append(1000 * (time.perf_counter() - t0))
                if r.status_code != 202:
                    errors.append(f"{path.name}: {r.status_code} {r.text[:200]}")

    started = time.perf_counter()
    pool = [threading.Thread(target=client) for _ in range(threads)]
    for t in pool:
        t.start()
    for t in pool:
        t.join()
    uploaded = time.perf_counter() - started
    while True:
        with session_scope(settings) as session:
            counts = repo.dataset_status_counts(session, dataset_id)
        if counts["queued"] + counts["computing"] == 0:
            break
        if time.perf_counter() - started > 1800:
            raise TimeoutError(f"{name}: meshes still pending after 30 min: {counts}")
        time.sleep(0.25)
    elapsed = time.perf_counter() - started
    done = counts["done"]
    return {"dataset": name, "dataset_id": dataset_id, "files": len(files), "done": done,
            "failed": counts["failed"], "upload_errors": errors[:5], "n_upload_errors": len(errors),
            "upload_phase_s": uploaded, "total_s": elapsed, "meshes_per_s": done / elapsed,
            "upload_request_ms_p50": float(np.percentile(upload_ms, 50)) if upload_ms else None}


def bulk_synthetic(settings, name: str, n: int, T: int = 32, K: int = 100, seed: int = 0) -> dict:
    """``n`` done meshes with unit random WKS and HKS descriptors (the neighbours endpoint's default keys)."""
    from sqlalchemy import insert

    from service.descriptors import DescriptorParams
    from service.storage import repository as repo
    from service.storage.db import session_scope
    from service.storage.models import Descriptor, Mesh

    started = time.perf_counter()
    rng = np.random.default_rng(seed)
    params = [DescriptorParams(kind, K, T) for kind in ("WKS", "HKS")]
    chunk = 10_000
    with session_scope(settings) as session:
        dataset_id = repo.get_or_create_dataset(session, name).id
    for start in range(0, n, chunk):
        stop = min(n, start + chunk)
        meshes = []
        for i in range(start, stop):  # metadata only: no Python loop touches numerical data
            data = f"synthetic shape {i}".encode()
            meshes.append({"dataset_id": dataset_id, "name": f"syn{i:06d}.off", "label": f"c{i % 500}",
                           "sha256": hashlib.sha256(data).hexdigest(), "format": "off", "data": data,
                           "status": "done", "position": i, "n_vertices": 0, "n_faces": 0})
        with session_scope(settings) as session:
            ids = list(session.scalars(insert(Mesh).returning(Mesh.id, sort_by_parameter_order=True), meshes))
            for p in params:
                X = np.abs(rng.normal(size=(len(ids), 2 * T)))
                X /= np.linalg.norm(X, axis=1, keepdims=True)
                fields = {"kind": p.kind, "K": p.K, "T": p.T, "hks_c": p.hks_c, "wks_sigma": p.wks_sigma,
                          "key": p.key}
                session.execute(insert(Descriptor), [{"mesh_id": m, "vector": row.tobytes(), **fields}
                                                     for m, row in zip(ids, X, strict=False)])
    return {"dataset": name, "rows": n, "keys": [p.key for p in params], "insert_s": time.perf_counter() - started}


def _done_ids(settings) -> dict[str, list[int]]:
    from sqlalchemy import select

    from service.storage.db import session_scope
    from service.storage.models import Dataset, Mesh

    with session_scope(settings) as session:
        rows = session.execute(select(Dataset.name, Mesh.id).join(Mesh, Mesh.dataset_id == Dataset.id)
                               .where(Mesh.status == "done")).all()
    out: dict[str, list[int]] = {}
    for name, mesh_id in rows:
        out.setdefault(name, []).append(mesh_id)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--seconds", type=float, default=15.0, help="load duration per neighbours point")
    parser.add_argument("--synthetic", type=int, default=100_000)
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "service_throughput.json"))
    args = parser.parse_args()
    root = shared_root()
    if root is None:
        sys.exit("shared/datasets not found (set SCALESCOPE_SHARED)")
    faust_n, shrec_n = (10, 60) if args.quick else (None, None)
    if args.quick:
        args.seconds, args.synthetic = 3.0, 10_000

    db_name = f"scalescope_bench_{uuid.uuid4().hex[:8]}"
    db_url = f"postgresql+psycopg://postgres@127.0.0.1:5432/{db_name}"
    queue = f"scalescope-bench-{uuid.uuid4().hex[:8]}"
    tmp = Path(tempfile.mkdtemp(prefix="scalescope-bench-service-"))
    env = faultkit.service_env(db_url, REDIS_URL, queue, SCALESCOPE_API_KEYS=API_KEY,
                               SCALESCOPE_UPLOAD_RATE_PER_MINUTE="1000000", SCALESCOPE_LOG_LEVEL="WARNING")
    os.environ.update({k: env[k] for k in ("DATABASE_URL", "CELERY_BROKER_URL", "SCALESCOPE_CELERY_QUEUE")})
    admin(f'CREATE DATABASE "{db_name}"')
    servers: list[faultkit.Service] = []
    doc: dict = {"benchmark": "service_throughput", "database": "throwaway PostgreSQL " + db_name,
                 "redis": REDIS_URL, "gunicorn": "-w 2 --threads 4", "celery_worker_processes": 2}
    try:
        from service.config import get_settings
        from service.storage.db import dispose_engines, ensure_schema

        settings = get_settings()
        ensure_schema(settings)
        port = faultkit.free_port()
        base = f"http://127.0.0.1:{port}"
        cpu_before = children_cpu()
        worker = faultkit.celery_worker(env, tmp / "celery.log", concurrency=2)
        servers.append(faultkit.started(worker, lambda: b" ready." in worker.log_path.read_bytes()))
        api = faultkit.gunicorn(env, tmp / "gunicorn.log", port, workers=2, threads=4)
        servers.append(faultkit.started(api, faultkit.http_ok(base)))

        uploads = []
        for folder, name, limit in ((root / "faust-5k", "faust5k", faust_n),
                                    (root / "shrec11-simplified", "shrec600", shrec_n)):
            row = upload_throughput(base, name, labelled(folder, limit), settings)
            uploads.append(row)
            print(f"upload {name}: {row['done']}/{row['files']} done in {row['total_s']:.1f} s = "
                  f"{row['meshes_per_s']:.2f} meshes/s ({row['failed']} failed)", flush=True)
        doc["uploads"] = uploads

        syn = bulk_synthetic(settings, "synthetic", args.synthetic)
        print(f"bulk insert: {syn['rows']} shapes in {syn['insert_s']:.1f} s", flush=True)
        doc["synthetic_insert"] = syn
        neighbours = []
        ids = _done_ids(settings)
        # api_load lists a dataset's ids through the paginated API (200 pages at 100,000): read them once here.
        api_load._dataset_mesh_ids = lambda _session, _base, dataset: ids[dataset]
        for dataset in ("shrec600", "synthetic"):
            api_load.run(base, dataset, 2, 2.0, 10, "uniform", 99)  # warm-up: both gunicorn caches fill
            for threads in (1, 4):
                row = api_load.run(base, dataset, threads, args.seconds, 10, "uniform", 0)
                neighbours.append(row)
                print(f"neighbours {dataset} (N={row['collection']}) {threads} thread(s): p50 "
                      f"{row['latency_ms']['p50']} ms p99 {row['latency_ms']['p99']} ms "
                      f"{row['throughput_rps']} req/s, {row['errors']} errors", flush=True)
        doc["neighbours"] = neighbours
        dispose_engines()
    finally:
        for server in reversed(servers):
            server.stop(30)
        doc["server_cpu_s (gunicorn + celery, incl. start-up)"] = children_cpu() - cpu_before \
            if "cpu_before" in locals() else None
        import redis

        redis.Redis.from_url(REDIS_URL).delete(queue)
        from service.storage.db import dispose_engines

        dispose_engines()
        admin(f'DROP DATABASE IF EXISTS "{db_name}" WITH (FORCE)')
    print(f"wrote {write_result(args.out, doc)}")


if __name__ == "__main__":
    main()
