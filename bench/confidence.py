"""Benchmark of the bootstrap (service.analysis.confidence): confidence_section on per-query vectors at N shapes.

Run: OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/confidence.py [--sizes 600 20000] [--n-boot 1000] [--out PATH]

Input: the per-query vectors a SHREC-like analysis produces (notes/per_query.md): 4 retrieval methods x 3
metrics, 2 x 32 masked, 2 x 3 groups, 50 random trials, cross-fold, held-out, 18 sensitivity sets = 152
vectors of N queries (20 per class), plus the class pairs of the overlap. Synthetic values (no ranking: the
bootstrap never ranks). Baseline, same run: the plain way -- for each replicate, index the resampled queries
and take the nan-mean of every vector (fancy indexing, no GEMM); at the largest N it runs on n_boot / 10
replicates and is scaled by 10 (linear in n_boot), stated in the output.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from service.analysis.confidence import Resampler, bootstrap_rng, confidence_section  # noqa: E402


def inputs(n: int, per_class: int = 20, seed: int = 0):
    rng = np.random.default_rng(seed)
    C = max(2, n // per_class)
    codes = np.arange(n) % C
    base = rng.beta(4, 2, n)
    pq = {}
    names = ("HKS", "WKS", "HKS+WKS", "WKS saliency-weighted")
    for name in names:
        for metric in ("AP", "P@5", "Top-1"):
            pq[f"retrieval/{name}/{metric}"] = np.clip(base + rng.normal(0, 0.05, n), 0, 1)
    for d in ("HKS", "WKS"):
        for i in range(32):
            pq[f"masked/{d}/{i}"] = np.clip(base + rng.normal(0, 0.02, n), 0, 1)
        for g in ("short", "mid", "long"):
            pq[f"group/{d}/{g}"] = np.clip(base + rng.normal(-0.05, 0.05, n), 0, 1)
    for j in range(50):
        pq[f"random/{j}"] = np.clip(base + rng.normal(0, 0.03, n), 0, 1)
    pq["cross_fold"] = pq["retrieval/WKS saliency-weighted/AP"] + rng.normal(0, 0.01, n)
    pq["held_out"] = np.where(rng.random(n) < 0.9, pq["cross_fold"], np.nan)
    sens = []
    for K in (50, 100, 150):
        for T in (16, 32, 64):
            for kind in ("HKS", "WKS"):
                pq[f"sensitivity/{kind}/K{K}/T{T}"] = np.clip(base + rng.normal(0, 0.05, n), 0, 1)
            sens.append({"K": K, "T": T, "HKS_delta": 0.0 if (K, T) == (100, 32) else 0.01,
                         "WKS_delta": 0.0 if (K, T) == (100, 32) else 0.02})
    classes = [f"c{k}" for k in range(C)]
    a, b = np.triu_indices(C, 1)
    d = rng.uniform(0.02, 0.5, a.size)
    pairs = [{"a": classes[i], "b": classes[j], "distance": float(x), "confusion": float(max(0, 0.4 - x))}
             for i, j, x in zip(a, b, d, strict=False)]
    results = {"retrieval": {n: {} for n in names}, "saliency": {"HKS": [0.0] * 32, "WKS": [0.0] * 32},
               "overlap": {"pairs": pairs}, "sensitivity": sens}
    return pq, codes, results


def plain(pq: dict, codes: np.ndarray, n_boot: int, seed: int) -> float:
    """The plain bootstrap of every vector's mean: resampled indices per replicate, nan-mean of each vector."""
    V = np.stack(list(pq.values()))
    rng = bootstrap_rng(seed)
    members = [np.flatnonzero(codes == c) for c in np.unique(codes)]
    draws = [rng.integers(0, m.size, size=(n_boot, m.size)) for m in members]
    out = np.empty((n_boot, V.shape[0]))
    for b in range(n_boot):
        idx = np.concatenate([m[d[b]] for m, d in zip(members, draws, strict=False)])
        out[b] = np.nanmean(V[:, idx], axis=1)
    return float(out.sum())


def timed(fn):
    w, c = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - w, time.process_time() - c


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[600, 20000])
    parser.add_argument("--per-class", type=int, default=20, help="shapes per class (20: SHREC-like)")
    parser.add_argument("--n-boot", type=int, default=1000)
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "confidence.json"))
    args = parser.parse_args()
    rows = []
    for n in args.sizes:
        pq, codes, results = inputs(n, per_class=args.per_class)
        load = os.getloadavg()[0]
        wall, cpu = timed(lambda: confidence_section(pq, codes, results, n_boot=args.n_boot, seed=0))
        doc = confidence_section(pq, codes, results, n_boot=args.n_boot, seed=0)
        w_only, c_only = timed(lambda: Resampler(codes, args.n_boot, bootstrap_rng(0)))
        scale = 10 if n > 5000 else 1
        bw, bc = timed(lambda: plain(pq, codes, args.n_boot // scale, 0))
        row = {"n_shapes": n, "per_class": args.per_class, "n_classes": int(codes.max() + 1), "n_vectors": len(pq),
               "n_boot": args.n_boot,
               "load_1min_before": load, "confidence_section_wall_s": wall, "confidence_section_cpu_s": cpu,
               "draw_W_wall_s": w_only, "overlap_part_wall_s": doc["seconds_overlap"],
               "overlap_n_boot": doc["overlap"].get("n_boot"), "overlap_pairs": doc["overlap"].get("n_pairs"),
               "W_MB": 8 * args.n_boot * n / 1e6,
               "baseline_plain_wall_s": bw * scale, "baseline_plain_cpu_s": bc * scale,
               "baseline_scaled_from_n_boot": args.n_boot // scale,
               "ratio_wall": wall / (bw * scale), "ratio_cpu": cpu / (bc * scale),
               "claim_quantities": len(doc["quantities"])}
        rows.append(row)
        print(json.dumps(row))
    machine = {"platform": platform.platform(), "python": platform.python_version(), "numpy": np.__version__,
               "cpus": os.cpu_count(), "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS")}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"machine": machine, "rows": rows}, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
