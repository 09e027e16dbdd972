"""The whole analysis suite at N = 2,000 / 10,000 / 20,000 on real Celery workers, and its memory at 50,000 (issue 12).

Per N: a synthetic collection (20 shapes per class, D = 64, S = 32 scales in the pooled layout, class-structured
unit-norm rows, seeded) is written as an .npz and imported with ``scalescope descriptors import`` into a
PostgreSQL database of its own; then for 1 and 2 worker processes (``celery worker -c W``) one analysis
(``--descriptor SYNTH``, every section, interactions and Shapley exact up to the default ``--exact-budget``) is
run through the normal job (the analysis task runs on a worker and fans its blocks out to the others).
``--compare-local N ...`` runs each of those sizes (not part of the table or its fit) twice per worker count:
blocks dispatched to the workers (``SCALESCOPE_DISTRIBUTED_MIN_SHAPES=0``, as in the table) and every block in the
analysis task's own process (the setting above N): what the setting's default rests on.

Recorded per run: wall seconds (dispatch to done), CPU seconds of the worker processes (/proc of the pool
processes, read before they stop), peak RSS of every worker process (VmHWM of the pool children and the main
process), which sections were estimated, the load average before and after (the machine is shared). Then the
growth exponent (slope of log wall / log CPU against log N, per worker count) and the times extrapolated to
50,000, and the memory: a linear fit of the peak RSS of the analysis task's process in N ("modelled") and
``--memory-probe N`` (default 50,000; none: skip), the *measured* peak of one process that runs the suite's
reduction, assembly, confidence section, report and JSON encoding at that N -- everything the analysis task does
besides waiting -- with one real block of every task kind (the heaviest block a worker computes) and the real
full ranking (first-tier confusion) of every query; the other per-query vectors are stand-ins (the full AP), so
its statistics are not the point, its memory is.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/analysis_scale.py [--sizes 2000 10000 20000]
        [--workers 1 2] [--compare-local 600 2000] [--memory-probe 50000] [--out bench/results/analysis_scale.json]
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
LOCAL = 10**9  # SCALESCOPE_DISTRIBUTED_MIN_SHAPES for "every block in the analysis task's process"
PG_ADMIN = os.environ.get("SCALESCOPE_BENCH_PG", "postgresql+psycopg://postgres@127.0.0.1:5432/postgres")


def load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def synthetic_arrays(n: int, *, D: int = 64, per_class: int = 20, seed: int = 0) -> tuple[np.ndarray, np.ndarray,
                                                                                          np.ndarray]:
    """Names, labels and X (n, D): noisy copies of a class centre, unit norm (no scales: the pooled layout)."""
    rng = np.random.default_rng(seed)
    n_classes = n // per_class
    codes = np.arange(n) % n_classes
    centres = np.abs(rng.normal(size=(n_classes, D)))
    X = np.abs(centres[codes] + 1.2 * rng.normal(size=(n, D)) * rng.random((n, 1)))
    X /= np.linalg.norm(X, axis=1, keepdims=True)
    return np.array([f"s{i:06d}" for i in range(n)]), np.array([f"c{k:05d}" for k in codes]), X


def synthetic_npz(n: int, path: Path) -> None:
    names, labels, X = synthetic_arrays(n)
    np.savez(path, names=names, labels=labels, X=X)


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


def _clear_peak() -> None:
    """Reset this process' VmHWM (Linux: clear_refs 5), so that each phase's peak is its own."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        pass


class ProbeRunner:
    """Blocks for the memory probe: the first task of every kind computed for real; of the others only the full
    ranking (AP, P@5, Top-1, PR, first-tier confusion) of the primary's round-1 blocks; every other per-query row
    is a stand-in (the full AP of those queries), so the reduction, assembly and report see real shapes."""

    def __init__(self):
        self.kinds: dict = {}
        self.full_ap = None
        self.block_peak_mib = 0.0

    def run(self, problem, tasks, stage, progress=None):
        from service.analysis.engine import compute_block
        from service.retrieval import DEFAULT_RECALL_LEVELS

        if self.full_ap is None:
            self.full_ap = np.full(problem.n, 0.5)
        out = []
        for task in tasks:
            kinds = tuple(sorted({next(k for k in ("full", "drop", "keep", "weights", "perm", "zero", "gemm")
                                       if k in v) for v in task["variants"]}))
            key = (stage, task["descriptor"], kinds, len(task["variants"]), task.get("members") is None)
            if key not in self.kinds:
                self.kinds[key] = 1
                before = _vmhwm_kib(os.getpid())
                res = compute_block(problem, task)
                self.block_peak_mib = max(self.block_peak_mib, max(before, _vmhwm_kib(os.getpid())) / 1024)
            else:
                full = [v for v in task["variants"] if "full" in v and task.get("members") is None]
                res = compute_block(problem, {**task, "variants": full}) if full else \
                    {"rows": np.asarray(task["rows"]), "ap": {}, "p5": {}, "top1": {}, "pr": {}, "tier": None}
            rows = np.asarray(task["rows"])
            for name, vec in res["ap"].items():
                if name.endswith("/full") and task.get("members") is None:
                    self.full_ap[rows] = vec
            stand = self.full_ap[rows]
            for v in task["variants"]:
                names = [f"{v['name']}/{j}" for j in range(int(v["upto"]))] if "perm" in v else [v["name"]]
                for r in names:
                    res["ap"].setdefault(r, stand)
                    if v.get("metrics"):
                        res["p5"].setdefault(r, stand)
                        res["top1"].setdefault(r, stand)
                    if v.get("pr"):
                        res["pr"].setdefault(r, np.repeat(stand[:, None], DEFAULT_RECALL_LEVELS.size, axis=1))
            out.append(res)
        return iter(out)


def probe_child(n: int) -> dict:
    """The memory probe in this (fresh) process: peak RSS per phase, MiB (see the module doc)."""
    import json as _json

    from service.analysis.collection import Collection
    from service.analysis.suite import run_suite
    from service.report import write_report

    phases: dict[str, float] = {"start": _vmhwm_kib(os.getpid()) / 1024}
    runner = ProbeRunner()
    t0 = time.perf_counter()
    names, labels, X = synthetic_arrays(n)
    coll = Collection(list(names), labels, {"SYNTH": X})
    _clear_peak()
    res = run_suite(coll, descriptors=["SYNTH"], runner=runner)
    phases["suite (blocks, reduction, assembly, confidence)"] = _vmhwm_kib(os.getpid()) / 1024
    doc = res.doc
    del res
    _clear_peak()
    with tempfile.TemporaryDirectory(prefix="scalescope-probe-") as tmp:
        write_report(doc, tmp)
    phases["report (markdown and figures)"] = _vmhwm_kib(os.getpid()) / 1024
    _clear_peak()
    text = _json.dumps(doc).encode()  # what the database write serialises
    phases["results JSON encoding"] = _vmhwm_kib(os.getpid()) / 1024
    sizes = {k: len(_json.dumps(v)) for k, v in doc.items()}
    overlap = doc.get("overlap") or {}
    return {"N": n, "peak_rss_mib": round(max(phases.values()), 1),
            "phase_peak_rss_mib": {k: round(v, 1) for k, v in phases.items()},
            "heaviest_block_peak_rss_mib": round(runner.block_peak_mib, 1),
            "results_json_mb": round(len(text) / 1e6, 2),
            "largest_sections_mb": {k: round(v / 1e6, 2) for k, v in sorted(sizes.items(), key=lambda kv: -kv[1])[:5]},
            "overlap_pairs_listed": len(overlap.get("pairs") or []), "overlap_n_pairs": overlap.get("n_pairs"),
            "estimated": sorted(doc.get("estimates") or {}), "wall_s": round(time.perf_counter() - t0, 1),
            "cpu_s": round(time.process_time(), 1)}


def memory_probe(n: int, env: dict) -> dict:
    """Run :func:`probe_child` in a fresh process (its own VmHWM) and return its document."""
    load_before = load()
    res = subprocess.run([sys.executable, __file__, "--probe-child", str(n)], env=env, cwd=ROOT,
                         capture_output=True, text=True)
    if res.returncode:
        return {"N": n, "error": (res.stdout + res.stderr)[-3000:]}
    return {**json.loads(res.stdout.strip().splitlines()[-1]), "load_before": load_before, "load_after": load()}


def summarise(doc: dict, workers: list[int]) -> None:
    """Growth exponents and 50,000-shape extrapolations (per worker count), speed-ups, the memory model."""
    fits = {}
    for w in sorted(set(workers)):
        pts = sorted((r["N"], r["wall_s"], r["cpu_s_workers"]) for r in doc["runs"]
                     if r["workers"] == w and r["status"] == "done" and r["purpose"] == "table")
        if len({p[0] for p in pts}) < 2:
            continue
        logn = np.log([p[0] for p in pts])
        fit_w = np.polyfit(logn, np.log([p[1] for p in pts]), 1)
        fit_c = np.polyfit(logn, np.log([p[2] for p in pts]), 1)
        fits[str(w)] = {"sizes": [p[0] for p in pts], "wall_exponent": round(float(fit_w[0]), 2),
                        "cpu_exponent": round(float(fit_c[0]), 2),
                        "extrapolated_wall_s_at_50000": round(float(math.exp(np.polyval(fit_w, math.log(5e4))))),
                        "extrapolated_cpu_s_at_50000": round(float(math.exp(np.polyval(fit_c, math.log(5e4)))))}
    if fits:
        doc["fit"] = {**fits, "note": "log-log least squares over the sizes run; the exponent mixes the exact "
                                      "regime (small N) and the budgeted one (interactions and Shapley sampled "
                                      "at a fixed cost): past the budget the suite grows like N^2"}
    speed = {}
    for n in sorted({r["N"] for r in doc["runs"] if r["purpose"] == "table"}):
        by = {r["workers"]: r["wall_s"] for r in doc["runs"] if r["N"] == n and r["status"] == "done"
              and r["purpose"] == "table"}
        if 1 in by and 2 in by:
            speed[str(n)] = round(by[1] / by[2], 2)
    doc["speedup_1_to_2_workers"] = speed
    compare = {}
    for r in doc["runs"]:
        if r["purpose"] == "compare-local" and r["status"] == "done":
            mode = "dispatched" if r["distributed"] else "in the analysis task's process"
            compare.setdefault(f"N={r['N']} workers={r['workers']}", {})[mode] = {
                k: r[k] for k in ("wall_s", "cpu_s_workers", "run_analysis_s")}
    if compare:
        doc["local_vs_dispatched"] = compare
    pts = sorted((r["N"], max(r["peak_rss_mib_per_pool_process"] or [0])) for r in doc["runs"]
                 if r["status"] == "done" and r["purpose"] == "table")
    if len({p[0] for p in pts}) >= 2:
        a1, a0 = np.polyfit([p[0] for p in pts], [p[1] for p in pts], 1)
        doc["memory_model"] = {"peak_rss_mib_analysis_process": f"{a0:.0f} + {a1 * 1000:.2f} N/1000",
                               "modelled_peak_rss_mib_at_50000": round(float(a0 + a1 * 5e4)),
                               "note": "linear fit of the largest pool-process peak (the analysis task's process) "
                                       "over the table's runs (meaningful from 2,000 shapes on, where a block's "
                                       "working set has reached its constant bound); memory_probe measures it"}



def _arguments() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="*", default=[2000, 10000, 20000])
    parser.add_argument("--workers", type=int, nargs="*", default=[1, 2])
    parser.add_argument("--skip", nargs="*", default=[], help="N:W pairs not to run (e.g. 20000:1)")
    parser.add_argument("--compare-local", type=int, nargs="*", default=[600, 2000],
                        help="sizes run both dispatched and with every block in the analysis task's process")
    parser.add_argument("--memory-probe", type=int, nargs="*", default=[50000],
                        help="sizes of the in-process memory probe (none: skip it)")
    parser.add_argument("--probe-child", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "analysis_scale.json"))
    return parser.parse_args()


def _private_redis() -> subprocess.Popen | None:
    """Start a private redis-server unless SCALESCOPE_BENCH_REDIS names one (sets REDIS_URL); its process or None.

    Private because kombu's Redis transport restores EVERY unacknowledged message of a database once ANY
    consumer's visibility timeout has passed, so a shared database (other test sessions with a 19 s timeout)
    would redeliver this run's long tasks while they run."""
    global REDIS_URL
    if REDIS_URL:
        return None
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    redis_proc = subprocess.Popen(["redis-server", "--port", str(port), "--save", "", "--appendonly", "no",
                                   "--bind", "127.0.0.1"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(1)
    REDIS_URL = f"redis://127.0.0.1:{port}/0"
    return redis_proc


def _environment(db_url: str, queue: str) -> dict:
    """The workers' environment (also set in this process: the settings and the task dispatch read it)."""
    env = {**os.environ, "CELERY_BROKER_URL": REDIS_URL, "SCALESCOPE_CELERY_QUEUE": queue, "DATABASE_URL": db_url,
           "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "SCALESCOPE_TASK_TIME_LIMIT": "14400",
           "SCALESCOPE_DISTRIBUTED_MIN_SHAPES": "0",
           "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    env.pop("CELERY_RESULT_BACKEND", None)
    os.environ.update({k: env[k] for k in ("CELERY_BROKER_URL", "SCALESCOPE_CELERY_QUEUE", "DATABASE_URL",
                                           "SCALESCOPE_TASK_TIME_LIMIT")})
    return env


def _import_set(n: int, tmp: Path, env: dict) -> float:
    """Write the synthetic collection of ``n`` shapes and import it as dataset ``synth<n>``; seconds taken."""
    path = tmp / f"synth-{n}.npz"
    synthetic_npz(n, path)
    t0 = time.perf_counter()
    res = subprocess.run([str(Path(sys.executable).parent / "scalescope"), "descriptors", "import",
                          f"synth{n}", str(path), "--name", "SYNTH"], env=env, cwd=ROOT,
                         capture_output=True, text=True)
    if res.returncode:
        raise RuntimeError(res.stdout + res.stderr)
    return time.perf_counter() - t0


def _run_analysis(settings, n: int, worker: Worker, label: str) -> tuple[int, str, str | None, float, dict, list]:
    """One analysis of ``synth<n>`` through the job, on ``worker`` (stopped at the end):
    (id, status, error, wall seconds, worker stats, load average before)."""
    from service.storage import repository as repo
    from service.storage.db import session_scope
    from service.storage.models import Analysis
    from service.usecases import analysis_parameters
    from workers.tasks import run_analysis_task

    try:
        with session_scope(settings) as session:
            aid = repo.create_analysis(session, repo.require_dataset(session, f"synth{n}"),
                                       analysis_parameters(descriptors=["SYNTH"])).id
        load_before, started = load(), time.perf_counter()
        print(f"{label}: analysis {aid}, load {load_before}", flush=True)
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
    return aid, status, error, wall, stats, load_before


def _row(settings, n: int, w: int, purpose: str, min_shapes: int, import_s: float, env: dict, queue: str,
         tmp: Path) -> dict:
    """The measured row of one analysis (N, workers, dispatch setting)."""
    from service.storage.db import session_scope
    from service.storage.models import Analysis

    worker = Worker({**env, "SCALESCOPE_DISTRIBUTED_MIN_SHAPES": str(min_shapes)}, queue, w,
                    tmp / f"worker-{n}-{w}-{min_shapes}.log")
    aid, status, error, wall, stats, load_before = _run_analysis(settings, n, worker,
                                                                 f"N={n} workers={w} min_shapes={min_shapes}")
    with session_scope(settings) as session:
        a = session.get(Analysis, aid)
        results = a.results or {}
        timings = a.timings or {}
    return {"N": n, "workers": w, "purpose": purpose, "distributed_min_shapes": min_shapes,
            "distributed": n >= min_shapes,
            "status": status, "error": error, "wall_s": round(wall, 1),
            "cpu_s_workers": stats["cpu_s_pool_processes"], **stats,
            "run_analysis_s": round(timings.get("run_analysis_seconds", float("nan")), 1),
            "import_s": round(import_s, 1), "estimated": sorted(results.get("estimates") or {}),
            "estimates_n_queries": {k: v.get("n_queries") for k, v in (results.get("estimates") or {}).items()},
            "mAP": ((results.get("retrieval") or {}).get("SYNTH") or {}).get("mAP"),
            "load_before": load_before, "load_after": load()}


def main() -> None:
    args = _arguments()
    if args.probe_child:
        print(json.dumps(probe_child(args.probe_child)), flush=True)
        return

    from sqlalchemy import create_engine, text

    redis_proc = _private_redis()
    db_name = f"scalescope_bench_{uuid.uuid4().hex[:6]}"
    admin = create_engine(PG_ADMIN, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{db_name}"'))
    queue = f"scalescope-bench-{uuid.uuid4().hex[:8]}"
    tmp = Path(tempfile.mkdtemp(prefix="scalescope-bench-scale-"))
    env = _environment(PG_ADMIN.rsplit("/", 1)[0] + "/" + db_name, queue)
    from service.config import get_settings
    from service.storage.db import upgrade

    settings = get_settings()
    upgrade(settings)
    doc = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version()},
           "setup": "synthetic, 20 shapes per class, D = 64, S = 32 (pooled layout), imported with `scalescope "
                    "descriptors import` into PostgreSQL; analysis --descriptor SYNTH through the Celery job",
           "runs": []}
    out = Path(args.out)
    try:
        plan = [(n, "table", [0]) for n in args.sizes] + [(n, "compare-local", [0, LOCAL]) for n in args.compare_local]
        for n, purpose, min_values in plan:
            import_s = _import_set(n, tmp, env)
            for w, min_shapes in [(w, m) for w in args.workers for m in min_values]:
                if f"{n}:{w}" in args.skip:
                    continue
                row = _row(settings, n, w, purpose, min_shapes, import_s, env, queue, tmp)
                doc["runs"].append(row)
                print(json.dumps(row), flush=True)
                out.write_text(json.dumps(doc, indent=2) + "\n")
        summarise(doc, args.workers)
        out.write_text(json.dumps(doc, indent=2) + "\n")
        for n in args.memory_probe:
            print(f"memory probe N={n}, load {load()}", flush=True)
            doc.setdefault("memory_probe", []).append(memory_probe(n, env))
            print(json.dumps(doc["memory_probe"][-1]), flush=True)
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
