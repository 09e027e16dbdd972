"""Benchmark of the leave-one-out ranking kernel: evaluate(X, labels) before and after, in the same run.

The baseline is service/retrieval.py at a git commit (default 01ac27a, the key-packing survivor kernel that
block_metrics was introduced on), loaded from ``git show`` into a temporary module; the new one is the working
tree's. For each N: the synthetic collection of bench/analysis.py (20 shapes per class, D = 64), a warm-up call
of each (numba compiles or loads its cache), then ``--repeats`` alternating runs (old first on even runs, new
first on odd ones), wall (perf_counter) and CPU (process_time) seconds with the load average beside each run.
The figures are compared exactly (per-query AP, P@5, Top-1, the PR curve, the three means), and the new
ranking against a brute-force float64 reference (np.lexsort by (direct distance, index)) on sampled queries.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/ranking.py            # N = 2,000 / 10,000 / 20,000, 3 runs
    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/ranking.py --sizes 2000 --repeats 1 --out /tmp/r.json
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from analysis import synthetic  # noqa: E402  (the collection of the first-round evaluate figures)

from service import retrieval as new  # noqa: E402


def load_baseline(commit: str):
    """service/retrieval.py at ``commit`` as a module of its own."""
    src = subprocess.run(["git", "-C", str(ROOT), "show", f"{commit}:service/retrieval.py"], check=True,
                         capture_output=True, text=True).stdout
    path = Path(tempfile.mkdtemp()) / f"retrieval_{commit}.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location(f"retrieval_{commit}", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def load() -> float:
    return os.getloadavg()[0]


def timed(fn):
    la = load()
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, {"wall_s": time.perf_counter() - w, "cpu_s": time.process_time() - c, "load_1min": la}


def compare(a, b) -> dict:
    """Exact comparison of two RetrievalResults."""
    out = {}
    for key in ("ap", "p5", "top1_hits", "precision"):
        x, y = getattr(a, key), getattr(b, key)
        same = np.array_equal(x, y, equal_nan=True)
        diff = np.abs(x - y)
        out[key] = {"identical": bool(same),
                    "max_abs_diff": float(np.nanmax(diff)) if np.any(np.isfinite(diff)) else 0.0,
                    "n_different": int(np.sum(~((x == y) | (np.isnan(x) & np.isnan(y)))))}
    out["means_identical"] = bool(a.mAP == b.mAP and a.p_at_5 == b.p_at_5 and a.top1 == b.top1)
    return out


def reference_check(X: np.ndarray, labels: np.ndarray, res, n_sample: int, seed: int = 0) -> dict:
    """AP / P@5 / Top-1 of sampled queries from np.lexsort by (direct distance, index), against ``res``."""
    codes, _ = new.label_codes(labels)
    rng = np.random.default_rng(seed)
    n = X.shape[0]
    queries = np.sort(rng.choice(n, min(n_sample, n), replace=False))
    idx = np.arange(n)
    bad = 0
    for q in queries:
        d = np.zeros(n)
        for k in range(X.shape[1]):  # the direct distance, summed in order like the kernel
            t = X[q, k] - X[:, k]
            d += t * t
        order = np.lexsort((idx, d))
        order = order[order != q]
        rel = codes[order] == codes[q]
        ranks = np.flatnonzero(rel) + 1
        total = 0.0
        for k, r in enumerate(ranks, 1):
            total += k / int(r)
        ap = total / ranks.size if ranks.size else np.nan
        ok = (ap == res.ap[q] or (np.isnan(ap) and np.isnan(res.ap[q]))) and \
            (rel[:5].sum() / 5 == res.p5[q] or np.isnan(ap)) and (float(rel[0]) == res.top1_hits[q] or np.isnan(ap))
        bad += not ok
    return {"n_queries": int(queries.size), "n_mismatch": int(bad)}


def stacked(old, V: int, Q: int, N: int, repeats: int) -> dict:
    """block_metrics of a (V, Q, N) stack of per-scale-weighted distances (the analysis engine's call), old vs new."""
    X, lab = synthetic(N, seed=3)
    codes, _ = new.label_codes(lab)
    rows = np.arange(Q)
    w = np.random.default_rng(1).random((V, X.shape[1] // 2))
    D = np.stack([new.squared_distances(X[rows], X, wv) for wv in w])  # (V, Q, N), not timed
    levels = new.DEFAULT_RECALL_LEVELS
    new.block_metrics(D[:1, :8], codes, rows[:8], recall_levels=levels)  # compile / load the cache
    variants = {"old": lambda: old.block_metrics(D, codes, rows, recall_levels=levels, non_negative=True),
                "new": lambda: new.block_metrics(D, codes, rows, recall_levels=levels, non_negative=True)}
    runs = {k: [] for k in variants}
    res = {}
    for rep in range(repeats):
        for name in (list(variants) if rep % 2 == 0 else list(variants)[::-1]):
            res[name], t = timed(variants[name])
            runs[name].append(t)
            print("stack", V, Q, N, rep, name, json.dumps({k: round(v, 3) for k, v in t.items()}), flush=True)
    med = {k: {m: float(np.median([r[m] for r in v])) for m in ("wall_s", "cpu_s")} for k, v in runs.items()}
    same = {f: bool(np.array_equal(getattr(res["new"], f), getattr(res["old"], f), equal_nan=True))
            for f in ("ap", "p5", "top1", "pr")}
    print("stack median", json.dumps(med), "identical", same, flush=True)
    return {"V": V, "Q": Q, "N": N, "runs": runs, "median": med,
            "ratio_new_over_old": {m: med["new"][m] / med["old"][m] for m in ("wall_s", "cpu_s")},
            "figures_identical": same}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[2000, 10000, 20000])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--baseline", default="01ac27a", help="git commit of the baseline service/retrieval.py")
    ap.add_argument("--reference-queries", type=int, default=300, help="queries checked against np.lexsort")
    ap.add_argument("--float64-prefilter", action="store_true",
                    help="also time the new kernel with a float64 pre-filtering product")
    ap.add_argument("--stack", type=int, nargs=3, default=[8, 256, 20000], metavar=("V", "Q", "N"),
                    help="block_metrics on a stack (V, Q, N) of weighted-distance variants (0 0 0: skip)")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "ranking.json")
    args = ap.parse_args()

    old = load_baseline(args.baseline)
    uptime = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    print(uptime, flush=True)
    try:
        from threadpoolctl import threadpool_info
        blas = [{k: i.get(k) for k in ("internal_api", "version", "num_threads", "architecture")}
                for i in threadpool_info()]
    except Exception:  # pragma: no cover - informational only
        blas = None
    out = {
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__,
                    "blas": blas, "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS"),
                    "uptime_start": uptime},
        "baseline": f"service/retrieval.py at {args.baseline}", "repeats": args.repeats, "sizes": [],
    }

    def new64(X, lab):
        saved = new._PREFILTER_DTYPE
        new._PREFILTER_DTYPE = np.float64
        try:
            return new.evaluate(X, lab)
        finally:
            new._PREFILTER_DTYPE = saved

    for n in args.sizes:
        X, lab = synthetic(n, seed=3)
        new.evaluate(X[:64], lab[:64])  # numba: compile or load the cache outside the timings
        variants = {"old": lambda: old.evaluate(X, lab), "new": lambda: new.evaluate(X, lab)}
        if args.float64_prefilter:
            variants["new_float64_prefilter"] = lambda: new64(X, lab)
        runs = {k: [] for k in variants}
        results = {}
        for rep in range(args.repeats):
            names = list(variants) if rep % 2 == 0 else list(variants)[::-1]
            for name in names:
                res, t = timed(variants[name])
                t["order"] = names.index(name)
                runs[name].append(t)
                results[name] = res
                print(n, rep, name, json.dumps({k: round(v, 3) for k, v in t.items()}), flush=True)
        med = {k: {m: float(np.median([r[m] for r in v])) for m in ("wall_s", "cpu_s")} for k, v in runs.items()}
        row = {
            "n": n, "runs": runs, "median": med,
            "ratio_new_over_old": {m: med["new"][m] / med["old"][m] for m in ("wall_s", "cpu_s")},
            "figures_new_vs_old": compare(results["new"], results["old"]),
            "reference_lexsort": reference_check(X, lab, results["new"], args.reference_queries),
            "mAP": results["new"].mAP,
        }
        if args.float64_prefilter:
            row["figures_float64_prefilter_vs_new"] = compare(results["new_float64_prefilter"], results["new"])
        out["sizes"].append(row)
        print(n, "median", json.dumps(med), "ratio", json.dumps(row["ratio_new_over_old"]),
              "identical", all(v["identical"] for k, v in row["figures_new_vs_old"].items() if isinstance(v, dict)),
              "reference", row["reference_lexsort"], flush=True)
    V, Q, N = args.stack
    if V:
        out["block_metrics_stacked"] = stacked(old, V, Q, N, args.repeats)
    out["machine"]["uptime_end"] = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    print(out["machine"]["uptime_end"], flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1) + "\n")
    print("wrote", args.out)


if __name__ == "__main__":
    main()
