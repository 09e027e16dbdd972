"""Load client for the neighbours endpoint (run it in its own process, against a server on loopback).

    # 1. store the 600 SHREC'11 shapes with their descriptors (through service.pipeline, 2 processes)
    python bench/api_load.py seed ../shared/datasets/shrec11-simplified --dataset shrec600
    # 2. start the API (another terminal): gunicorn -w 2 --threads 4 -b 127.0.0.1:8000 api.wsgi:app
    # 3. hammer GET /api/v1/meshes/{id}/neighbors from N threads for S seconds
    python bench/api_load.py run --url http://127.0.0.1:8000 --dataset shrec600 --threads 8 --seconds 20

``run`` prints one JSON document: requests, errors, throughput (requests/s), latency p50/p90/p99/max (ms).
Both use DATABASE_URL (seed writes through the repository; run only speaks HTTP).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import random
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np


def _compute(args: tuple[str, str]):
    """One mesh file -> (name, label, bytes, n_vertices, n_faces, area, {key: (2T,)}) at the server defaults."""
    from service.config import get_settings
    from service.pipeline import compute_mesh, descriptor_grid, required_k_max

    path, label = args
    settings = get_settings()
    grid = [(settings.k, settings.t)]
    data = Path(path).read_bytes()
    result = compute_mesh(data, Path(path).suffix.lstrip("."), k_max=required_k_max(descriptor_grid(settings.k,
                          settings.t), settings), hks_c="4pi2", grid=grid, name=Path(path).name)
    return (Path(path).name, label, data, result.mesh.n_vertices, result.mesh.n_faces, float(result.mesh.area),
            result.descriptors)


def seed(dataset_dir: Path, dataset: str, processes: int) -> None:
    """Ingest every labelled mesh of ``dataset_dir`` as a done mesh with its descriptors (idempotent by sha256)."""
    from service.storage import repository as repo
    from service.storage.db import ensure_schema, session_scope

    ensure_schema()
    with open(dataset_dir / "labels.csv", newline="") as handle:
        rows = [(str(dataset_dir / r["file"]), r["class"]) for r in csv.DictReader(handle)]
    started = time.perf_counter()
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    with ProcessPoolExecutor(processes) as pool:
        computed = list(pool.map(_compute, rows, chunksize=8))
    with session_scope() as session:
        target = repo.get_or_create_dataset(session, dataset)
        stored = 0
        for name, label, data, n_v, n_f, area, descriptors in computed:
            try:
                mesh = repo.add_mesh(session, target, data, name=name, fmt=name.rsplit(".", 1)[-1], label=label,
                                     n_vertices=n_v, n_faces=n_f, area=area)
            except repo.DuplicateMeshError:
                continue
            repo.save_descriptors(session, mesh.id, descriptors)
            repo.set_mesh_status(session, mesh.id, "done")
            stored += 1
    print(json.dumps({"dataset": dataset, "stored": stored, "files": len(rows),
                      "seconds": round(time.perf_counter() - started, 1)}))


def _dataset_mesh_ids(session, base: str, dataset: str) -> list[int]:
    items = session.get(f"{base}/api/v1/datasets", timeout=30).json()["items"]
    match = [d for d in items if d["name"] == dataset]
    if not match:
        raise SystemExit(f"no dataset named {dataset!r} on {base}")
    ids, page = [], 1
    while True:
        body = session.get(f"{base}/api/v1/datasets/{match[0]['id']}/meshes",
                           params={"status": "done", "per_page": 500, "page": page}, timeout=30).json()
        ids += [m["id"] for m in body["items"]]
        if page * body["per_page"] >= body["total"]:
            return ids
        page += 1


def run(base: str, dataset: str, threads: int, seconds: float, k: int, weights: str, seed_value: int) -> dict:
    """Closed-loop load: each thread sends the next request as soon as the previous one answered."""
    import requests

    base = base.rstrip("/")
    with requests.Session() as probe:
        ids = _dataset_mesh_ids(probe, base, dataset)
    latencies: list[list[float]] = [[] for _ in range(threads)]
    errors = [0] * threads
    stop_at = time.perf_counter() + seconds

    def worker(slot: int) -> None:
        rng = random.Random(seed_value + slot)
        with requests.Session() as session:
            while time.perf_counter() < stop_at:
                mesh_id = rng.choice(ids)
                t0 = time.perf_counter()
                try:
                    response = session.get(f"{base}/api/v1/meshes/{mesh_id}/neighbors",
                                           params={"k": k, "weights": weights}, timeout=30)
                    ok = response.status_code == 200 and len(response.json()["neighbors"]) == min(k, len(ids) - 1)
                except requests.RequestException:
                    ok = False
                latencies[slot].append(time.perf_counter() - t0)
                errors[slot] += 0 if ok else 1

    started = time.perf_counter()
    pool = [threading.Thread(target=worker, args=(i,)) for i in range(threads)]
    for thread in pool:
        thread.start()
    for thread in pool:
        thread.join()
    elapsed = time.perf_counter() - started
    all_ms = np.concatenate([np.asarray(x) for x in latencies]) * 1000.0
    p50, p90, p99 = np.percentile(all_ms, [50, 90, 99])
    return {
        "url": base, "dataset": dataset, "collection": len(ids), "threads": threads, "seconds": round(elapsed, 2),
        "k": k, "weights": weights, "requests": int(all_ms.size), "errors": int(sum(errors)),
        "throughput_rps": round(all_ms.size / elapsed, 1),
        "latency_ms": {"p50": round(p50, 2), "p90": round(p90, 2), "p99": round(p99, 2),
                       "max": round(float(all_ms.max()), 2)},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    s = sub.add_parser("seed", help="store a labelled dataset with its descriptors")
    s.add_argument("dataset_dir", type=Path)
    s.add_argument("--dataset", default="shrec600")
    s.add_argument("--processes", type=int, default=os.cpu_count() or 1)
    r = sub.add_parser("run", help="load the neighbours endpoint")
    r.add_argument("--url", default="http://127.0.0.1:8000")
    r.add_argument("--dataset", default="shrec600")
    r.add_argument("--threads", type=int, default=8)
    r.add_argument("--seconds", type=float, default=20.0)
    r.add_argument("--k", type=int, default=10)
    r.add_argument("--weights", default="uniform")
    r.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.command == "seed":
        seed(args.dataset_dir, args.dataset, args.processes)
    else:
        print(json.dumps(run(args.url, args.dataset, args.threads, args.seconds, args.k, args.weights, args.seed)))


if __name__ == "__main__":
    main()
