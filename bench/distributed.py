"""Distributed analysis benchmark (issue 7, item 4): the saliency stage (1 + T rankings) of a 10,000-shape
synthetic collection in query blocks over 1 and then 2 Celery worker processes, against the same blocks in
this process.

Real Celery workers (``celery -A workers.celery_app worker --include workers.blocks``) on Redis database 15 with
a queue of their own (only this run's keys are deleted, never the whole database). Per-query APs of every run
must equal the in-process ones. Worker CPU seconds come from getrusage(RUSAGE_CHILDREN) around each worker's
life (includes its ~2 s start-up); wall seconds are those of the group, from dispatch to the last block.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/distributed.py [--n 10000] [--T 32] [--repeats 1] [--quick]
        [--out PATH]
"""

from __future__ import annotations

import argparse
import os
import resource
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
sys.path.insert(0, str(ROOT / "bench"))

from analysis import synthetic  # noqa: E402  (bench/analysis.py: class-structured unit descriptors)

from service.cli.bench import write_result  # noqa: E402

REDIS_URL = os.environ.get("SCALESCOPE_BENCH_REDIS", "redis://127.0.0.1:6379/15")


def children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


class Worker:
    """One ``celery worker -c N`` subprocess in its own process group, stopped with SIGTERM (warm shutdown)."""

    def __init__(self, env: dict, queue: str, concurrency: int, log_path: Path):
        self.log_path = log_path
        self._log = open(log_path, "wb")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "celery", "-A", "workers.celery_app", "worker", "--include", "workers.blocks",
             "--pool", "prefork", "-c", str(concurrency), "-Q", queue, "--loglevel", "INFO", "--without-gossip",
             "--without-mingle", "--without-heartbeat", "-n", f"bench{uuid.uuid4().hex[:6]}@%h"],
            cwd=ROOT, env=env, stdout=self._log, stderr=subprocess.STDOUT, start_new_session=True)
        deadline = time.monotonic() + 90
        while b" ready." not in log_path.read_bytes():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"celery worker did not start:\n{log_path.read_text()[-3000:]}")
            time.sleep(0.2)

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
    parser.add_argument("--n", type=int, default=10_000)
    parser.add_argument("--T", type=int, default=32)
    parser.add_argument("--block-size", type=int, default=500)
    parser.add_argument("--workers", type=int, nargs="*", default=[1, 2])
    parser.add_argument("--repeats", type=int, default=1, help="alternating runs per worker count (medians)")
    parser.add_argument("--quick", action="store_true", help="N = 2000, T = 8 (a smoke run)")
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "distributed.json"))
    args = parser.parse_args()
    if args.quick:
        args.n, args.T, args.block_size = 2000, 8, 250

    queue = f"scalescope-bench-{uuid.uuid4().hex[:8]}"
    tmp = Path(tempfile.mkdtemp(prefix="scalescope-bench-dist-"))
    env = {**os.environ, "CELERY_BROKER_URL": REDIS_URL, "SCALESCOPE_CELERY_QUEUE": queue,
           "DATABASE_URL": f"sqlite:///{tmp / 'unused.db'}", "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1",
           "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    env.pop("CELERY_RESULT_BACKEND", None)
    # This process publishes: same broker and queue as the workers (set before the Celery app is configured).
    os.environ.update({k: env[k] for k in ("CELERY_BROKER_URL", "SCALESCOPE_CELERY_QUEUE", "DATABASE_URL")})
    from service.config import get_settings
    from workers.blocks import evaluate_distributed, evaluate_in_process, saliency_variants

    settings = get_settings()
    X, labels = synthetic(args.n, T=args.T, seed=3)
    variants = saliency_variants(args.T)
    print(f"N={args.n} T={args.T}: {len(variants)} rankings in blocks of {args.block_size}", flush=True)

    cpu0 = time.process_time()
    local = evaluate_in_process(X, labels, variants, block_size=args.block_size)
    runs = {"in_process": {"wall_s": local.seconds, "cpu_s": time.process_time() - cpu0,
                           "n_blocks": local.n_blocks}}
    print(f"in-process: {local.seconds:.1f} s wall", flush=True)
    walls: dict[int, list[float]] = {}
    try:
        for rep, n_workers in ((r, w) for r in range(args.repeats) for w in args.workers):
            before = children_cpu()
            worker = Worker(env, queue, n_workers, tmp / f"worker-{n_workers}.log")
            try:
                cpu0 = time.process_time()
                result = evaluate_distributed(X, labels, variants, settings=settings, block_size=args.block_size,
                                              help_locally=False, timeout=1800)
                caller_cpu = time.process_time() - cpu0
            finally:
                worker.stop()
            diff = float(np.nanmax(np.abs(result.ap - local.ap)))
            walls.setdefault(n_workers, []).append(result.seconds)
            runs[f"workers_{n_workers}" + (f"_rep{rep}" if rep else "")] = {
                "wall_s": result.seconds, "caller_cpu_s": caller_cpu,
                "worker_cpu_s_incl_startup": children_cpu() - before, "n_blocks": result.n_blocks,
                "cores_used (worker CPU / wall)": (children_cpu() - before) / result.seconds,
                "blocks_by_process": result.computed_by, "max_abs_ap_diff_vs_in_process": diff,
                "same_nan_pattern": bool(np.array_equal(np.isnan(result.ap), np.isnan(local.ap)))}
            print(f"{n_workers} worker process(es): {result.seconds:.1f} s wall, max AP diff {diff:.1e}, "
                  f"blocks {result.computed_by}", flush=True)
    finally:
        import redis

        redis.Redis.from_url(REDIS_URL).delete(queue)  # only our queue: others may use this database

    import statistics

    med = {w: statistics.median(v) for w, v in walls.items()}
    speedup = med[1] / med[2] if 1 in med and 2 in med else None
    summary = {"N": args.n, "T": args.T, "rankings": len(variants), "block_size": args.block_size,
               "speedup_1_to_2_workers": speedup,
               "median_wall_s_by_workers": med, "repeats": args.repeats,
               "overhead_1_worker_vs_in_process": (med[1] / local.seconds
                                                   if 1 in med else None),
               "WKS_like_mAP_full": float(local.mAP[0]),
               "saliency_max_abs": float(np.max(np.abs(local.saliency)))}
    print("summary", summary)
    path = write_result(args.out, {"benchmark": "distributed", "summary": summary, "runs": runs,
                                   "broker": REDIS_URL})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
