"""One neighbours request's CPU beside the search, this checkout against a baseline commit, alternated (issue 27).

A 50,000-shape clustered set (``bench/neighbors.py``'s rows) is imported once into a PostgreSQL database kept
across runs (``--db``); worker processes, alternately of the baseline (``git archive <commit>`` into ``--work``)
and of this checkout, each create the app and send ``--requests`` ``GET /meshes/{id}/neighbors`` (k = 10, random
stored shapes) through Flask's test client after 20 untimed ones: CPU and wall per request, and the search's own
CPU (``RankingPasses._rank``) measured on a second pass of the same count, so the difference is what the request
costs beside the search (routing, parsing, auth, the SQL, the JSON).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/neighbors_request.py --baseline 59681b3 \\
        --out bench/results/neighbors_request.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def worker(args) -> None:
    sys.path.insert(0, str(Path(args.root)))
    url = f"postgresql://postgres@127.0.0.1:5432/{args.db}"
    os.environ.update({"DATABASE_URL": url, "CELERY_BROKER_URL": "redis://127.0.0.1:6379/15",
                       "SCALESCOPE_NEIGHBORS_CACHE_DIR": str(Path(args.work) / f"index-{os.getpid()}"),
                       "SCALESCOPE_READ_RATE_PER_MINUTE": str(10**9), "SCALESCOPE_LOG_LEVEL": "WARNING"})
    from sqlalchemy import select

    from api import create_app
    from service.config import Settings
    from service.neighbors import passes
    from service.storage.db import session_scope
    from service.storage.models import Analysis, Dataset, Mesh

    with session_scope(Settings(database_url=url)) as session:
        ds = session.scalar(select(Dataset).where(Dataset.name == "bench")).id
        ids = np.array(session.scalars(select(Mesh.id).where(Mesh.dataset_id == ds)).all())
        analysis_id = session.scalar(select(Analysis.id).where(Analysis.dataset_id == ds))
    client = create_app().test_client()
    rng = np.random.default_rng(0)
    weights = f"saliency:{analysis_id}" if args.weights == "saliency" else "uniform"

    def one() -> None:
        r = client.get(f"/api/v1/meshes/{int(rng.choice(ids))}/neighbors?descriptor=BENCH&k=10&weights={weights}")
        assert r.status_code == 200, r.data[:300]

    for _ in range(20):
        one()
    c, t = time.process_time(), time.perf_counter()
    for _ in range(args.requests):
        one()
    cpu, wall = (time.process_time() - c) / args.requests, (time.perf_counter() - t) / args.requests
    core = []
    rank = passes.RankingPasses._rank

    def timed(self, *a, **k):
        c0 = time.process_time()
        try:
            return rank(self, *a, **k)
        finally:
            core.append(time.process_time() - c0)

    passes.RankingPasses._rank = timed
    for _ in range(args.requests):
        one()
    import service

    print(json.dumps({"service": str(Path(service.__file__).parent), "cpu_ms": round(cpu * 1e3, 3),
                      "wall_ms": round(wall * 1e3, 3),
                      "search_cpu_ms": round(float(np.mean(core)) * 1e3, 3),
                      "beside_search_cpu_ms": round((cpu - float(np.mean(core))) * 1e3, 3),
                      "load_1m": round(os.getloadavg()[0], 2)}))


def setup(db: str, work: Path) -> None:
    """The database of the run: made and imported once with this checkout (kept across runs)."""
    sys.path.insert(0, str(ROOT / "bench"))
    import neighbors as bench
    import psycopg

    from service.config import Settings

    with psycopg.connect(bench.PG_ADMIN, autocommit=True) as conn:
        if conn.execute("SELECT 1 FROM pg_database WHERE datname = %s", (db,)).fetchone():
            return
    from service.storage.db import upgrade

    url = f"postgresql://postgres@127.0.0.1:5432/{db}"
    settings = Settings(database_url=url)
    bench.admin(f"CREATE DATABASE {db}")
    try:
        upgrade(settings)
        env = {**os.environ, "DATABASE_URL": url, "OPENBLAS_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
        bench.import_through_cli(50_000, "clustered", work, env)
        bench.stored_state(settings)
    except BaseException:
        bench.admin(f"DROP DATABASE {db} WITH (FORCE)")
        raise


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--baseline", default="59681b3")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--requests", type=int, default=300)
    parser.add_argument("--db", default="scalescope_bench_nn_request")
    parser.add_argument("--work", default="/tmp/scalescope-nn-request")
    parser.add_argument("--out", default=str(ROOT / "bench/results/neighbors_request.json"))
    parser.add_argument("--worker", action="store_true")
    parser.add_argument("--root")
    parser.add_argument("--weights", default="uniform")
    args = parser.parse_args()
    if args.worker:
        return worker(args)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    sys.path.insert(0, str(ROOT / "bench"))
    import faultkit

    base = faultkit.commit_tree(args.baseline, work / f"base-{args.baseline}")
    setup(args.db, work)
    out = {"command": " ".join(sys.argv), "baseline": args.baseline, "load_start": round(os.getloadavg()[0], 2)}
    for weights in ("uniform", "saliency"):
        runs: dict[str, list] = {"baseline": [], "new": []}
        for _ in range(args.rounds):
            for code, root in (("baseline", base), ("new", ROOT)):
                cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--root", str(root), "--db",
                       args.db, "--work", str(work), "--requests", str(args.requests), "--weights", weights]
                done = subprocess.run(cmd, check=True, capture_output=True, text=True, cwd="/",
                                      env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})
                runs[code].append(json.loads(done.stdout.strip().splitlines()[-1]))
                print(weights, code, runs[code][-1], flush=True)
        out[weights] = {code: {**{key: round(float(np.median([r[key] for r in rs])), 3) for key in rs[0]
                                  if key != "service"},
                               "runs": rs} for code, rs in runs.items()}
    out["load_end"] = round(os.getloadavg()[0], 2)
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(args.out)


if __name__ == "__main__":
    main()
