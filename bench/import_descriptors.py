"""Import rate of a 1,000,000 x 64 descriptor matrix into PostgreSQL (issue 11: >= 20,000 rows/s, memory a small
multiple of the file).

Generates a seeded synthetic .npz in a temporary folder (never committed): N shapes in classes of 20, X (N, 64)
float32 = class centre + noise, no ``scales`` (the pooled default: S = 32). Then, on a PostgreSQL database created
for the run and dropped after it:

- ScaleScope: ``scalescope descriptors import`` in a child process (the CLI code path: file checks, COPY of the
  descriptor-only shapes and the binary COPY of the vectors), timed with its wall time, CPU time and peak RSS
  (``getrusage`` of the child) and the CPU time of its PostgreSQL backend (/proc, the server's share, which the
  load of a shared machine cannot inflate the way it inflates wall time); then ``load_descriptor_set_matrix``
  of the whole set (the analysis loader).
- Baseline, same run and database: the same rows through SQLAlchemy ``executemany`` INSERTs in batches (the
  generic path the SQLite backend uses) on the first ``--baseline-rows`` rows.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/import_descriptors.py            # 1,000,000 x 64
    .venv/bin/python bench/import_descriptors.py --rows 20000 --out /tmp/x.json    # smoke run

Writes bench/results/import_descriptors.json (with the machine and the load average before and after).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.faultkit import create_database, drop_database  # noqa: E402

PER_CLASS = 20


def make_file(path: Path, rows: int, dims: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    n_classes = -(-rows // PER_CLASS)
    centres = rng.standard_normal((n_classes, dims)).astype(np.float32)
    labels = np.arange(rows) // PER_CLASS
    X = centres[labels] + np.float32(0.3) * rng.standard_normal((rows, dims), dtype=np.float32)
    np.savez(path, names=np.char.add("shape-", np.arange(rows).astype(str)),
             labels=np.char.add("class-", labels.astype(str)), X=X)


def load() -> float:
    return os.getloadavg()[0]


class BackendCpu(threading.Thread):
    """CPU seconds of the PostgreSQL backends serving ``database`` (the import's own server-side work), sampled
    from /proc every 0.2 s while they live (the last < 0.2 s of each is missed; checkpointer and WAL writer,
    shared with other users of the server, are not counted)."""

    def __init__(self, url: str, database: str):
        super().__init__(daemon=True)
        from sqlalchemy import create_engine

        self.engine = create_engine(url)
        self.database = database
        self.cpu: dict[int, float] = {}
        self.stop = threading.Event()

    def run(self) -> None:
        from sqlalchemy import text

        tick = os.sysconf("SC_CLK_TCK")
        with self.engine.connect() as conn:
            while not self.stop.is_set():
                pids = conn.execute(text("SELECT pid FROM pg_stat_activity WHERE datname = :d AND pid <> "
                                         "pg_backend_pid()"), {"d": self.database}).scalars().all()
                conn.commit()
                for pid in pids:
                    try:
                        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
                    except OSError:
                        continue
                    self.cpu[pid] = (int(fields[11]) + int(fields[12])) / tick
                time.sleep(0.2)
        self.engine.dispose()

    def total(self) -> float:
        self.stop.set()
        self.join()
        return sum(self.cpu.values())


def run_cli(url: str, path: Path, dataset: str, database: str) -> dict:
    env = {**os.environ, "DATABASE_URL": url, "OPENBLAS_NUM_THREADS": "1"}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    server = BackendCpu(url, database)
    server.start()
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", "from cli import main; main()", "descriptors", "import",
                           dataset, str(path), "--name", "BENCH", "--no-progress"], cwd=ROOT, env=env,
                          capture_output=True, text=True)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    server_cpu = server.total()
    if proc.returncode:
        raise SystemExit(f"import failed:\n{proc.stderr}")
    client_cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    return {"wall_s": wall, "cpu_s": client_cpu, "server_cpu_s": server_cpu,
            "rows_per_cpu_s_client_plus_server": None, "peak_rss_bytes": after.ru_maxrss * 1024,
            "load_1min_at_end": load(), "summary": proc.stdout.strip()}


def run_baseline(url: str, path: Path, rows: int) -> dict:
    """The same descriptor-only shapes and vectors through SQLAlchemy executemany INSERTs (batches of 5,000)."""
    from sqlalchemy import insert, select

    from service.config import Settings
    from service.storage import repository as repo
    from service.storage.db import session_scope
    from service.storage.models import Descriptor, DescriptorSet, Mesh, utcnow

    with np.load(path) as f:
        names, labels, X = f["names"][:rows].tolist(), f["labels"][:rows].tolist(), f["X"][:rows].astype("<f8")
    settings = Settings(database_url=url)
    start, cpu = time.perf_counter(), time.process_time()
    with session_scope(settings) as session:
        ds = repo.get_or_create_dataset(session, "baseline")
        now = utcnow()
        for lo in range(0, rows, 5000):
            session.execute(insert(Mesh), [
                {"dataset_id": ds.id, "name": names[i], "label": labels[i], "status": "done", "position": i,
                 "attempts": 0, "created_at": now, "updated_at": now} for i in range(lo, min(rows, lo + 5000))])
        ids = session.scalars(select(Mesh.id).where(Mesh.dataset_id == ds.id).order_by(Mesh.position)).all()
        for lo in range(0, rows, 5000):
            session.execute(insert(Descriptor), [
                {"mesh_id": ids[i], "kind": "import", "key": "BASE", "vector": X[i].tobytes()}
                for i in range(lo, min(rows, lo + 5000))])
        session.add(DescriptorSet(dataset_id=ds.id, name="BASE", source="import", n_shapes=rows, n_dims=X.shape[1],
                                  n_scales=X.shape[1] // 2, scales=list(range(X.shape[1] // 2)) * 2))
    return {"rows": rows, "wall_s": time.perf_counter() - start, "cpu_s": time.process_time() - cpu}


def run_loader(url: str, dataset: str) -> dict:
    from service.config import Settings
    from service.storage import repository as repo
    from service.storage.db import session_scope

    start, cpu = time.perf_counter(), time.process_time()
    with session_scope(Settings(database_url=url)) as session:
        matrix = repo.load_descriptor_set_matrix(session, repo.require_dataset(session, dataset).id, "BENCH")
    return {"wall_s": time.perf_counter() - start, "cpu_s": time.process_time() - cpu,
            "shape": list(matrix.X.shape), "n_scales": int(matrix.scales.max()) + 1}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=1_000_000)
    parser.add_argument("--dims", type=int, default=64)
    parser.add_argument("--baseline-rows", type=int, default=50_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "import_descriptors.json")
    args = parser.parse_args()

    database = f"scalescope_bench_import_{os.getpid()}"
    url = create_database(database, drop_first=True)
    from service.config import Settings
    from service.storage.db import upgrade

    upgrade(Settings(database_url=url))
    load_before = load()
    try:
        with tempfile.TemporaryDirectory(prefix="scalescope-import-") as tmp:
            path = Path(tmp) / "descriptors.npz"
            start = time.perf_counter()
            make_file(path, args.rows, args.dims, args.seed)
            generate_s = time.perf_counter() - start
            file_bytes = path.stat().st_size
            print(f"file: {args.rows} x {args.dims} float32, {file_bytes / 1e6:.0f} MB ({generate_s:.1f} s)",
                  flush=True)
            cli = run_cli(url, path, "bench", database)
            cli["rows_per_s"] = args.rows / cli["wall_s"]
            cli["rows_per_cpu_s_client_plus_server"] = args.rows / (cli["cpu_s"] + cli["server_cpu_s"])
            print(f"scalescope descriptors import: {cli['wall_s']:.1f} s wall, {cli['cpu_s']:.1f} s CPU client + "
                  f"{cli['server_cpu_s']:.1f} s CPU PostgreSQL backend "
                  f"({cli['rows_per_cpu_s_client_plus_server']:,.0f} rows per CPU second), "
                  f"{cli['rows_per_s']:,.0f} rows/s, peak RSS {cli['peak_rss_bytes'] / 1e6:.0f} MB "
                  f"({cli['peak_rss_bytes'] / file_bytes:.2f} x file)\n  {cli['summary']}", flush=True)
            server = BackendCpu(url, database)
            server.start()
            time.sleep(0.5)  # the poller's first sample
            loader = run_loader(url, "bench")
            loader["server_cpu_s"] = server.total()
            print(f"load_descriptor_set_matrix: {loader['wall_s']:.1f} s wall, {loader['cpu_s']:.1f} s CPU client + "
                  f"{loader['server_cpu_s']:.1f} s CPU PostgreSQL backend, {loader['shape']}", flush=True)
            baseline = run_baseline(url, path, min(args.baseline_rows, args.rows))
            baseline["rows_per_s"] = baseline["rows"] / baseline["wall_s"]
            print(f"baseline executemany: {baseline['rows']} rows in {baseline['wall_s']:.1f} s "
                  f"({baseline['rows_per_s']:,.0f} rows/s, CPU {baseline['cpu_s']:.1f} s; the CLI figure includes "
                  "reading and checking the file)", flush=True)
    finally:
        drop_database(database)
    result = {
        "benchmark": "import_descriptors",
        "machine": {"platform": platform.platform(), "python": platform.python_version(),
                    "cpus": os.cpu_count(), "numpy": np.__version__, "load_1min_before": load_before,
                    "load_1min_after": load()},
        "rows": args.rows, "dims": args.dims, "dtype": "float32", "per_class": PER_CLASS,
        "n_scales": args.dims // 2, "file_bytes": file_bytes, "seed": args.seed,
        "scalescope_cli": {**cli, "peak_rss_over_file": cli["peak_rss_bytes"] / file_bytes},
        "loader": loader,
        "baseline_executemany": baseline,
        "ratio_rows_per_s_cli_over_baseline": cli["rows_per_s"] / baseline["rows_per_s"],
        "goal": {"rows_per_s": 20_000, "met": cli["rows_per_s"] >= 20_000},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"ratio (rows/s) CLI / executemany baseline: {result['ratio_rows_per_s_cli_over_baseline']:.2f}; "
          f"wrote {args.out}")


if __name__ == "__main__":
    main()
