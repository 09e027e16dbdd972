"""The neighbours core in-process at 1M x 64, this checkout against a baseline commit, alternated (issue 27).

For each data shape of ``bench/neighbors.py`` (clustered, smooth, isotropic, real) one index file is written to
``--work`` (reused across runs: building it takes ~20 s a shape); then worker processes, alternately of the
baseline (``git archive <commit> service`` into ``--work``) and of this checkout, attach it and time, per weights
kind (uniform, a saliency vector), ``--queries`` stored queries (k + 1 = 11, as a mesh request asks) through
``RankingPasses._rank`` (the request's core, no HTTP, no database) with ``--threads`` threads, after 8 untimed
queries (the filter's fall-back rate settles; the int8 code pass's kernels, loaded in the background on first
use, are waited for), and one single-threaded float32 GEMV ``X32 @ q`` over the whole
matrix per query (the floor). Wall and CPU (process time: all threads) per query; the answers of both codes are
compared query by query, and this checkout's against a float64 brute force on 3 queries per kind.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/neighbors_core.py --shapes isotropic,real,clustered,smooth \\
        --baseline 59681b3 --out bench/results/neighbors_core_1m.json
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
D, K, N = 64, 10, 1_000_000


def load() -> float:
    return round(os.getloadavg()[0], 2)


def saliency_wd() -> np.ndarray:
    """The benchmark's saliency weights per dimension (``bench/neighbors.py``'s stored analysis)."""
    sal = np.random.default_rng(2).uniform(-0.01, 0.05, D // 2)
    w = np.maximum(sal, 0) / np.maximum(sal, 0).sum()
    return np.concatenate([w, w])


def index_file(shape: str, work: Path) -> Path:
    """The shape's 1M-row index file in ``work`` (written once, with this checkout's file format)."""
    path = work / f"{shape}.idx"
    if path.exists():
        return path
    sys.path.insert(0, str(ROOT / "bench"))
    sys.path.insert(0, str(ROOT))
    import neighbors as bench

    from service import neighbors as nn

    X32 = bench.make_shape(shape, N, work)
    tmp = path.with_suffix(".tmp")
    nn.create_file(tmp, D, N, 1, 0)
    m = nn.SharedMatrix(tmp)
    for s in range(0, N, 100_000):
        e = min(N, s + 100_000)
        m.write_rows(s, np.arange(s + 1, e + 1), np.arange(s + 1, e + 1), np.arange(s, e), X32[s:e].astype(np.float64))
    m.header[nn.H_N] = N
    m.close()
    tmp.rename(path)
    return path


def worker(args) -> None:
    """One code's timings on one index file (JSON on stdout); run with PYTHONPATH = that code's root."""
    from service import neighbors as nn

    path = Path(args.idx)
    m = nn.SharedMatrix(path)
    n = m.n
    index = nn.NeighborIndex(path.parent / f"idx-{os.getpid()}", 1 << 40, batch_threads=args.threads)
    entry = nn.Attached(m, (0, "BENCH"))
    X32 = m.X32[:n]
    rng = np.random.default_rng(args.seed)
    out = {"root": os.environ.get("PYTHONPATH", ""), "threads": args.threads}
    for kind, wd in (("uniform", np.ones(D)), ("saliency", saliency_wd())):
        wd, _ = nn.normalised_weights(wd)
        for qi in rng.integers(0, n, 8):  # untimed: projection file, norms, fall-back rate
            index._rank(entry, n, m.read_rows64(np.array([qi])), wd, K + 1, True)  # noqa: SLF001
        codes = getattr(nn.passes, "kernel", None)  # the int8 code pass's kernels load in the background
        if codes is not None:
            codes(wait=True)
        wall, cpu, gemv, gemv_cpu, answers = [], [], [], [], []
        skipped0, coded0 = index.filter_skipped, getattr(index, "coded", 0)
        for qi in rng.integers(0, n, args.queries):
            q = m.read_rows64(np.array([qi]))
            t, c = time.perf_counter(), time.process_time()
            rows, _ = index._rank(entry, n, q, wd, K + 1, True)  # noqa: SLF001 - a reused weight vector's core
            wall.append(time.perf_counter() - t), cpu.append(time.process_time() - c)
            answers.append([int(r) for r in rows[0]])
            q32 = q[0].astype(np.float32)
            t, c = time.perf_counter(), time.process_time()
            X32 @ q32
            gemv.append(time.perf_counter() - t), gemv_cpu.append(time.process_time() - c)
        ms = lambda v, p: round(float(np.percentile(v, p)) * 1e3, 2)  # noqa: E731
        out[kind] = {"wall_p50_ms": ms(wall, 50), "wall_p99_ms": ms(wall, 99), "cpu_p50_ms": ms(cpu, 50),
                     "gemv_wall_p50_ms": ms(gemv, 50), "gemv_cpu_p50_ms": ms(gemv_cpu, 50),
                     # the slowest queries' wall beside their own CPU: more work, or waiting for a core?
                     "slowest_at_wall_cpu_ms": [[int(i), round(wall[i] * 1e3, 1), round(cpu[i] * 1e3, 1)]
                                                for i in np.argsort(wall)[::-1][:3]],
                     "filter_skipped": index.filter_skipped - skipped0,
                     "coded": getattr(index, "coded", 0) - coded0, "answers": answers}
    out["load_1m"] = load()
    entry.close()
    print(json.dumps(out))


def run_worker(root: Path, idx: Path, args, threads: int) -> dict:
    env = {**os.environ, "PYTHONPATH": str(root), "OPENBLAS_NUM_THREADS": "1"}
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--idx", str(idx), "--queries",
           str(args.queries), "--threads", str(threads), "--seed", str(args.seed)]
    done = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True, cwd="/")
    return json.loads(done.stdout.strip().splitlines()[-1])


def brute_check(idx: Path, answers: dict) -> int:
    """This checkout's answers against a float64 brute force over the whole matrix; returns queries checked."""
    sys.path.insert(0, str(ROOT))
    from service import neighbors as nn

    m = nn.SharedMatrix(idx)
    n = m.n
    X64 = m.read_rows64(np.arange(n))
    checked = 0
    for kind, wd in (("uniform", np.ones(D)), ("saliency", saliency_wd())):
        for ans in answers[kind]["answers"][:3]:
            q = X64[ans[0]:ans[0] + 1]
            rows, _ = nn.brute_force(q, X64, m.positions[:n], wd, K + 1)
            assert [int(r) for r in rows[0]] == ans, (kind, ans, rows[0])
            checked += 1
    m.close()
    return checked


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shapes", default="isotropic,real,clustered,smooth")
    parser.add_argument("--baseline", default="59681b3")
    parser.add_argument("--queries", type=int, default=30)
    parser.add_argument("--rounds", type=int, default=2, help="alternations of baseline and new per shape")
    parser.add_argument("--threads", default="2,1", help="batch threads per request, comma-separated")
    parser.add_argument("--work", default="/tmp/scalescope-nn-core")
    parser.add_argument("--out", default=str(ROOT / "bench/results/neighbors_core_1m.json"))
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--worker", action="store_true")
    parser.add_argument("--idx")
    args = parser.parse_args()
    if args.worker:
        return worker(args)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    sys.path.insert(0, str(ROOT / "bench"))
    import faultkit

    base = faultkit.commit_tree(args.baseline, work / f"base-{args.baseline}", "service")
    results = {"command": " ".join(sys.argv), "baseline": args.baseline,
               "head": subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                                      text=True).stdout.strip(), "load_start": load(), "shapes": {}}
    for shape in args.shapes.split(","):
        idx = index_file(shape, work)
        rows = {}
        for threads in (int(t) for t in args.threads.split(",")):
            runs = {"baseline": [], "new": []}
            for _ in range(args.rounds):
                runs["baseline"].append(run_worker(base, idx, args, threads))
                runs["new"].append(run_worker(ROOT, idx, args, threads))
            same = all(b[k]["answers"] == nw[k]["answers"] for b, nw in zip(runs["baseline"], runs["new"],
                                                                             strict=True) for k in ("uniform",
                                                                                                     "saliency"))
            summary = {"answers_equal_baseline": same,
                       "new_slowest_at_wall_cpu_ms": {k: runs["new"][0][k].get("slowest_at_wall_cpu_ms")
                                                   for k in ("uniform", "saliency")},
                       "brute_force_checked": brute_check(idx, runs["new"][0]) if threads == 2 else 0}
            for code, rs in runs.items():
                for kind in ("uniform", "saliency"):
                    med = lambda key: round(float(np.median([r[kind][key] for r in rs])), 2)  # noqa: B023,E731
                    summary[f"{code}_{kind}"] = {key: med(key) for key in (
                        "wall_p50_ms", "wall_p99_ms", "cpu_p50_ms", "gemv_wall_p50_ms", "gemv_cpu_p50_ms",
                        "filter_skipped", "coded")}
                summary[f"{code}_load"] = [r["load_1m"] for r in rs]
            rows[f"threads_{threads}"] = summary
            print(shape, threads, json.dumps(summary), flush=True)
        results["shapes"][shape] = rows
        Path(args.out).write_text(json.dumps(results, indent=1) + "\n")
    results["load_end"] = load()
    Path(args.out).write_text(json.dumps(results, indent=1) + "\n")
    print(args.out)


if __name__ == "__main__":
    main()
