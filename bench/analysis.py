"""Benchmark of the analysis suite and of evaluate(): time, CPU time and peak memory; naive baseline alongside.

Run: OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/analysis.py [--sizes 2000 10000 20000] [--out PATH]

Synthetic descriptors with class structure (20 shapes per class, unit-norm (N, 64)). Baseline = the naive way
in the same run: the full distance matrix, a stable argsort of every row, and (for the saliency) every mask
recomputed from the descriptors. Growth exponent = slope of log time against log N. The suite's stages are
timed in CPU seconds (time.process_time, what the machine's other users cannot inflate) beside wall seconds.
``before``: the suite as it was at commit 52e3b94 (full sort of every row, strided per-scale terms), measured
on this machine with the same script before the ranking kernel changed; kept for comparison, not re-run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from service.analysis import Collection, descriptor_key, run_analysis  # noqa: E402
from service.retrieval import evaluate, label_codes  # noqa: E402


def synthetic(n: int, T: int = 32, per_class: int = 20, noise: float = 1.2,
              seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    n_classes = max(2, n // per_class)
    codes = np.arange(n) % n_classes
    centres = np.abs(rng.normal(size=(n_classes, 2 * T)))
    X = np.abs(centres[codes] + noise * rng.normal(size=(n, 2 * T)) * rng.random((n, 1)))
    return X / np.linalg.norm(X, axis=1, keepdims=True), np.array([f"c{k}" for k in codes])


def naive_map(X: np.ndarray, labels: np.ndarray) -> float:
    """Full (N, N) matrix, stable argsort of every row, AP from the sorted relevance."""
    codes, _ = label_codes(labels)
    D = ((X[:, None, :] - X[None, :, :]) ** 2).sum(-1) if X.shape[0] <= 3000 else (
        (X**2).sum(1)[:, None] + (X**2).sum(1)[None, :] - 2 * X @ X.T)
    np.fill_diagonal(D, np.inf)
    order = np.argsort(D, axis=1, kind="stable")[:, :-1]
    rel = codes[order] == codes[:, None]
    hits = np.cumsum(rel, axis=1)
    n_rel = rel.sum(1)
    ap = (rel * hits / np.arange(1, rel.shape[1] + 1)).sum(1) / np.maximum(n_rel, 1)
    return float(ap[n_rel > 0].mean())


# The suite at commit 52e3b94, N = 600 (CPU seconds per stage, measured once with this script's data).
BEFORE_52E3B94 = {"commit": "52e3b94", "cpu_s": 10.75, "stages_cpu_s": {
    "terms": 0.83, "saliency": 0.91, "weighting": 0.02, "random": 0.48, "controls": 0.31, "sensitivity": 0.02,
    "interactions": 5.69, "shapley": 2.48}}


def measure(fn, repeats: int = 1) -> dict:
    """Median wall and CPU seconds of ``repeats`` plain runs, then one more run under tracemalloc for the peak
    (tracing every allocation slows NumPy-heavy code by a third, so it never touches the timed runs)."""
    walls, cpus, result = [], [], None
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        result = fn()
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    tracemalloc.start()
    fn()
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return {"wall_s": float(np.median(walls)), "cpu_s": float(np.median(cpus)), "peak_MB": peak / 2**20,
            "repeats": repeats, "result": result}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="*", default=[2000, 10000, 20000])
    ap.add_argument("--naive-max", type=int, default=10000, help="largest N for the naive evaluate baseline")
    ap.add_argument("--repeats", type=int, default=3, help="suite repetitions (medians are reported)")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "analysis.json"))
    args = ap.parse_args()
    out: dict = {"machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                             "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS")}}

    # The whole suite at 600 shapes (T = 32, 50 random trials, 3 folds, 496 interaction pairs, 200 Shapley perms).
    H, labels = synthetic(600, seed=1)
    W, _ = synthetic(600, seed=2)
    coll = Collection([f"s{i}" for i in range(600)], labels,
                      {descriptor_key("HKS"): H, descriptor_key("WKS"): W})
    stage_cpu: dict[str, float] = {}
    last = [0.0]

    def progress(stage: str, fraction: float) -> None:  # CPU time per stage (run_analysis times wall clock)
        now = time.process_time()
        stage_cpu[stage] = stage_cpu.get(stage, 0.0) + now - last[0]
        last[0] = now

    stage_runs: list[dict[str, float]] = []

    def suite_run() -> dict:
        stage_cpu.clear()
        last[0] = time.process_time()
        doc = run_analysis(coll, progress=progress)
        stage_runs.append(dict(stage_cpu))
        return doc

    suite = measure(suite_run, repeats=args.repeats)
    doc = suite.pop("result")
    suite["stages_wall_s"] = doc["timings"]
    timed = stage_runs[:-1]  # the last run is the tracemalloc one
    suite["stages_cpu_s"] = {k: float(np.median([r[k] for r in timed])) for k in timed[0]}
    suite["goal_wall_s"] = 5.0
    suite["goal_met"] = suite["wall_s"] < 5.0
    suite["WKS_mAP"] = doc["retrieval"]["WKS"]["mAP"]

    # Naive saliency baseline: every one of the 2T masks recomputed from the descriptors, full sorts.
    def naive_saliency() -> list[float]:
        full = naive_map(W, labels)
        out = []
        for i in range(32):
            Z = W.copy()
            Z[:, [i, 32 + i]] = 0
            out.append(full - naive_map(Z, labels))
        return out

    naive = measure(naive_saliency)
    fast_sal = np.array(doc["saliency"]["WKS"])
    naive["max_abs_diff_vs_suite"] = float(np.max(np.abs(fast_sal - np.array(naive.pop("result")))))
    out["suite_600"] = {"scalescope": suite, "before": BEFORE_52E3B94, "naive_saliency_only": naive,
                        "note": "the naive baseline runs only the 33 rankings of the WKS saliency; the suite "
                                "runs every statistic (thousands of rankings)"}
    print("suite 600:", json.dumps(suite), flush=True)
    print("naive saliency 600:", json.dumps(naive), flush=True)

    rows = []
    for n in args.sizes:
        X, lab = synthetic(n, seed=3)
        fast = measure(lambda: evaluate(X, lab, block_size=256).mAP)
        row = {"N": n, "scalescope": fast}
        if n <= args.naive_max:
            row["naive"] = measure(lambda: naive_map(X, lab))
            row["same_mAP"] = abs(row["naive"]["result"] - fast["result"]) < 1e-9
            row["ratio_wall"] = fast["wall_s"] / row["naive"]["wall_s"]
        rows.append(row)
        print("evaluate", n, json.dumps(row), flush=True)
    if len(rows) >= 2:
        logn = np.log([r["N"] for r in rows])
        out["evaluate_growth_exponent_wall"] = float(
            np.polyfit(logn, np.log([r["scalescope"]["wall_s"] for r in rows]), 1)[0])
        out["evaluate_growth_exponent_cpu"] = float(
            np.polyfit(logn, np.log([r["scalescope"]["cpu_s"] for r in rows]), 1)[0])
    out["evaluate"] = rows
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    print("written", args.out)


if __name__ == "__main__":
    main()
