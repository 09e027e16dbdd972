"""The whole analysis suite at N = 2,000 / 10,000 / 20,000 on real Celery workers (issue 12).

Per N: a synthetic collection (20 shapes per class, D = 64, S = 32 scales in the pooled layout, class-structured
unit-norm rows, seeded) is written as an .npz and imported with ``scalescope descriptors import`` into a
PostgreSQL database of its own; then for 1 and 2 worker processes (``celery worker -c W``) one analysis
(``--descriptor SYNTH``, every section, interactions and Shapley exact up to the default ``--exact-budget``) is
run through the normal job (the analysis task runs on a worker and fans its blocks out to the others).

Recorded per run: wall seconds (dispatch to done), CPU seconds of the worker processes (getrusage of the
stopped worker's process tree), peak RSS of every worker process (VmHWM of the pool children and the main
process, read before they stop), which sections were estimated, the load average before and after (``uptime``:
the machine is shared). Then the growth exponent (slope of log wall / log CPU against log N over the
2-worker runs) and the time extrapolated to 50,000.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/analysis_scale.py [--sizes 2000 10000 20000]
        [--workers 1 2] [--out bench/results/analysis_scale.json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.faultkit import all_queues  # noqa: E402 - after the checkout is on sys.path

REDIS_URL = os.environ.get("SCALESCOPE_BENCH_REDIS")  # default: a private redis-server started here
PG_ADMIN = os.environ.get("SCALESCOPE_BENCH_PG", "postgresql+psycopg://postgres@127.0.0.1:5432/postgres")


def load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def synthetic_npz(n: int, path: Path, *, D: int = 64, per_class: int = 20, seed: int = 0) -> None:
    """Names, labels and X (n, D): noisy copies of a class centre, unit norm (no scales: the pooled layout)."""
    rng = np.random.default_rng(seed)
    n_classes = n // per_class
    codes = np.arange(n) % n_classes
    centres = np.abs(rng.normal(size=(n_classes, D)))
    X = np.abs(centres[codes] + 1.2 * rng.normal(size=(n, D)) * rng.random((n, 1)))
    X /= np.linalg.norm(X, axis=1, keepdims=True)
    np.savez(path, names=np.array([f"s{i:06d}" for i in range(n)]), labels=np.array([f"c{k:05d}" for k in codes]),
             X=X)


def _vmhwm_kib(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def _tree(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True).stdout.split()
    kids = [int(p) for p in out]
    return kids + [g for k in kids for g in _tree(k)]


def _cpu_of(pids: list[int]) -> float:
    total = 0.0
    tick = os.sysconf("SC_CLK_TCK")
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / tick  # utime + stime
        except OSError:
            pass
    return total


class Worker:
    def __init__(self, env: dict, queue: str, concurrency: int, log_path: Path):
        self._log = open(log_path, "wb")
        self.log_path = log_path
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "celery", "-A", "workers.celery_app", "worker", "--pool", "prefork",
             "-c", str(concurrency), "-Q", all_queues(queue), "--loglevel", "WARNING", "--without-gossip",
             "--without-mingle",
             "--without-heartbeat", "-n", f"bench{uuid.uuid4().hex[:6]}@%h"],
            cwd=ROOT, env=env, stdout=self._log, stderr=subprocess.STDOUT, start_new_session=True)
        deadline = time.monotonic() + 120
        while len(_tree(self.proc.pid)) < concurrency:
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"celery worker did not start:\n{log_path.read_text()[-3000:]}")
            time.sleep(0.5)
        time.sleep(2)

    def stats(self) -> dict:
        kids = _tree(self.proc.pid)
        return {"peak_rss_mib_per_pool_process": [round(_vmhwm_kib(p) / 1024, 1) for p in kids],
                "peak_rss_mib_main_process": round(_vmhwm_kib(self.proc.pid) / 1024, 1),
                "cpu_s_pool_processes": round(_cpu_of(kids), 1)}

    def stop(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10)
        self._log.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="*", default=[2000, 10000, 20000])
    parser.add_argument("--workers", type=int, nargs="*", default=[1, 2])
    parser.add_argument("--skip", nargs="*", default=[], help="N:W pairs not to run (e.g. 20000:1)")
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "analysis_scale.json"))
    args = parser.parse_args()

    from sqlalchemy import create_engine, text

    # A private Redis: kombu's Redis transport restores EVERY unacknowledged message of a database once ANY
    # consumer's visibility timeout has passed, so a shared database (other test sessions with a 19 s timeout)
    # would redeliver this run's long tasks while they run.
    redis_proc = None
    global REDIS_URL
    if not REDIS_URL:
        import socket

        with socket.socket() as sock:
            sock.bind(("127.0.0.1", 0))
            port = sock.getsockname()[1]
        redis_proc = subprocess.Popen(["redis-server", "--port", str(port), "--save", "", "--appendonly", "no",
                                       "--bind", "127.0.0.1"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(1)
        REDIS_URL = f"redis://127.0.0.1:{port}/0"
    db_name = f"scalescope_bench_{uuid.uuid4().hex[:6]}"
    admin = create_engine(PG_ADMIN, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{db_name}"'))
    db_url = PG_ADMIN.rsplit("/", 1)[0] + "/" + db_name
    queue = f"scalescope-bench-{uuid.uuid4().hex[:8]}"
    tmp = Path(tempfile.mkdtemp(prefix="scalescope-bench-scale-"))
    env = {**os.environ, "CELERY_BROKER_URL": REDIS_URL, "SCALESCOPE_CELERY_QUEUE": queue, "DATABASE_URL": db_url,
           "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "SCALESCOPE_TASK_TIME_LIMIT": "14400",
           "SCALESCOPE_DISTRIBUTED_MIN_SHAPES": "0",
           "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    env.pop("CELERY_RESULT_BACKEND", None)
    os.environ.update({k: env[k] for k in ("CELERY_BROKER_URL", "SCALESCOPE_CELERY_QUEUE", "DATABASE_URL",
                                           "SCALESCOPE_TASK_TIME_LIMIT")})
    from service.config import get_settings
    from service.storage import repository as repo
    from service.storage.db import session_scope, upgrade
    from service.storage.models import Analysis
    from workers.tasks import analysis_parameters, run_analysis_task

    settings = get_settings()
    upgrade(settings)
    doc = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version()},
           "setup": "synthetic, 20 shapes per class, D = 64, S = 32 (pooled layout), imported with `scalescope "
                    "descriptors import` into PostgreSQL; analysis --descriptor SYNTH through the Celery job",
           "runs": []}
    out = Path(args.out)
    try:
        for n in args.sizes:
            path = tmp / f"synth-{n}.npz"
            synthetic_npz(n, path)
            t0 = time.perf_counter()
            res = subprocess.run([str(Path(sys.executable).parent / "scalescope"), "descriptors", "import",
                                  f"synth{n}", str(path), "--name", "SYNTH"], env=env, cwd=ROOT,
                                 capture_output=True, text=True)
            if res.returncode:
                raise RuntimeError(res.stdout + res.stderr)
            import_s = time.perf_counter() - t0
            for w in args.workers:
                if f"{n}:{w}" in args.skip:
                    continue
                worker = Worker(env, queue, w, tmp / f"worker-{n}-{w}.log")
                try:
                    with session_scope(settings) as session:
                        aid = repo.create_analysis(session, repo.require_dataset(session, f"synth{n}"),
                                                   analysis_parameters(descriptors=["SYNTH"])).id
                    load_before, started = load(), time.perf_counter()
                    print(f"N={n} workers={w}: analysis {aid}, load {load_before}", flush=True)
                    run_analysis_task.apply_async(args=(aid,))
                    while True:
                        with session_scope(settings) as session:
                            a = session.get(Analysis, aid)
                            status, error = a.status, a.error
                        if status in ("done", "failed"):
                            break
                        time.sleep(2)
                    wall = time.perf_counter() - started
                    stats = worker.stats()
                finally:
                    worker.stop()
                with session_scope(settings) as session:
                    a = session.get(Analysis, aid)
                    results = a.results or {}
                    timings = a.timings or {}
                row = {"N": n, "workers": w, "status": status, "error": error, "wall_s": round(wall, 1),
                       "cpu_s_workers": stats["cpu_s_pool_processes"], **stats,
                       "run_analysis_s": round(timings.get("run_analysis_seconds", float("nan")), 1),
                       "import_s": round(import_s, 1), "estimated": sorted(results.get("estimates") or {}),
                       "estimates_n_queries": {k: v.get("n_queries") for k, v in
                                               (results.get("estimates") or {}).items()},
                       "mAP": ((results.get("retrieval") or {}).get("SYNTH") or {}).get("mAP"),
                       "load_before": load_before, "load_after": load()}
                doc["runs"].append(row)
                print(json.dumps(row), flush=True)
                out.write_text(json.dumps(doc, indent=2) + "\n")
        two = sorted((r["N"], r["wall_s"], r["cpu_s_workers"]) for r in doc["runs"]
                     if r["workers"] == max(args.workers) and r["status"] == "done")
        if len(two) >= 2:
            logn = np.log([t[0] for t in two])
            fit_w = np.polyfit(logn, np.log([t[1] for t in two]), 1)
            fit_c = np.polyfit(logn, np.log([t[2] for t in two]), 1)
            doc["fit"] = {"workers": max(args.workers), "wall_exponent": round(float(fit_w[0]), 2),
                          "cpu_exponent": round(float(fit_c[0]), 2),
                          "extrapolated_wall_s_at_50000": round(float(math.exp(np.polyval(fit_w, math.log(5e4)))), 0),
                          "note": "the exponent mixes the exact regime (small N) and the budgeted one (interactions "
                                  "and Shapley sampled): past the budget both grow like N^2 x sample"}
        speed = {}
        for n in args.sizes:
            by = {r["workers"]: r["wall_s"] for r in doc["runs"] if r["N"] == n and r["status"] == "done"}
            if 1 in by and 2 in by:
                speed[str(n)] = round(by[1] / by[2], 2)
        doc["speedup_1_to_2_workers"] = speed
        out.write_text(json.dumps(doc, indent=2) + "\n")
    finally:
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{db_name}" WITH (FORCE)'))
        import redis

        redis.Redis.from_url(REDIS_URL).delete(queue)
        if redis_proc is not None:
            redis_proc.terminate()
            redis_proc.wait(10)


if __name__ == "__main__":
    main()
