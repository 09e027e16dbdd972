"""The researcher's way (baseline of issue 7, item 5): one plain NumPy/SciPy script, no ScaleScope import.

What a careful researcher would write to reproduce the paper's study on a labelled mesh folder:
- per mesh, in a 2-process pool: load with trimesh, cotangent Laplacian + lumped mass, SciPy's default
  shift-invert ``eigsh(L, k=151, M=M, sigma=-0.01)`` (what pyFM does), then every descriptor set of the
  sensitivity grid (HKS/WKS, K in {50, 100, 150}, T in {16, 32, 64}), each computed on its own;
- the statistics with every mask recomputed from the descriptors and a full ``argsort`` of every row of a full
  distance matrix: baselines (HKS, WKS, HKS+WKS), ablation saliency of HKS and WKS (T masks each), saliency-
  weighted WKS, 50 random weightings, 3 class-balanced folds (saliency on each fold's complement), the 18-set
  sensitivity table, all T (T - 1) / 2 pairwise interactions and 200-permutation Shapley values.
Formulas are the paper's defaults (HKS c = 4 pi^2, WKS sigma = 7 (e_max - e_min) / T), so mAP must match.

    OPENBLAS_NUM_THREADS=1 python bench/baseline_script.py DATASET_DIR --out results.json [--processes 2]
"""

from __future__ import annotations

import argparse
import csv
import json
import time
from multiprocessing import Pool
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import trimesh
from scipy.sparse.linalg import eigsh

GRID = [(K, T) for K in (50, 100, 150) for T in (16, 32, 64)]
K_MAX = 150


def laplacian(v: np.ndarray, f: np.ndarray) -> tuple[sp.csc_matrix, sp.csc_matrix]:
    """Cotangent stiffness (n, n) and lumped mass (diagonal, a third of each incident triangle's area)."""
    n = len(v)
    L = sp.csc_matrix((n, n))
    for a, b, c in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):  # the angle at corner a faces edge (b, c)
        e1, e2 = v[f[:, b]] - v[f[:, a]], v[f[:, c]] - v[f[:, a]]
        cot = (e1 * e2).sum(1) / np.linalg.norm(np.cross(e1, e2), axis=1)
        L = L + sp.csc_matrix((-0.5 * cot, (f[:, b], f[:, c])), shape=(n, n))
    L = L + L.T
    L = L - sp.diags(np.asarray(L.sum(axis=1)).ravel())
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    mass = np.bincount(f.ravel(), weights=np.repeat(area / 3.0, 3), minlength=n)
    return L.tocsc(), sp.diags(mass).tocsc()


def hks(evals, evecs, T):
    t = np.geomspace(4 * np.pi**2 / evals[-1], 4 * np.pi**2 / evals[0], T)
    return (evecs**2) @ np.exp(-np.outer(evals, t))


def wks(evals, evecs, T):
    e = np.linspace(np.log(evals[0]), np.log(evals[-1]), T)
    sigma = 7 * (e[-1] - e[0]) / T
    g = np.exp(-((e[None, :] - np.log(evals)[:, None]) ** 2) / (2 * sigma**2))
    return (evecs**2) @ g / g.sum(axis=0)


def pooled(d):
    g = np.concatenate([d.mean(0), d.max(0)])
    return g / np.linalg.norm(g)


def one_mesh(path: str) -> dict:
    t0 = time.perf_counter()
    mesh = trimesh.load(path, process=False)
    v, f = np.asarray(mesh.vertices, float), np.asarray(mesh.faces, int)
    L, M = laplacian(v, f)
    evals, evecs = eigsh(L, k=K_MAX + 1, M=M, sigma=-0.01)
    order = np.argsort(evals)
    evals, evecs = evals[order][1:], evecs[:, order][:, 1:]  # drop the constant mode
    t1 = time.perf_counter()
    desc = {}
    for K, T in GRID:
        desc[f"HKS/K{K}/T{T}"] = pooled(hks(evals[:K], evecs[:, :K], T))
        desc[f"WKS/K{K}/T{T}"] = pooled(wks(evals[:K], evecs[:, :K], T))
    return {"desc": desc, "eigen_s": t1 - t0, "descriptors_s": time.perf_counter() - t1}


def mean_ap(X: np.ndarray, labels: np.ndarray) -> float:
    """Full distance matrix, full stable argsort of every row, AP of every query."""
    D = ((X[:, None, :] - X[None, :, :]) ** 2).sum(-1)
    np.fill_diagonal(D, np.inf)
    order = np.argsort(D, axis=1, kind="stable")[:, :-1]
    rel = labels[order] == labels[:, None]
    prec = np.cumsum(rel, 1) / np.arange(1, rel.shape[1] + 1)
    n_rel = rel.sum(1)
    ap = (prec * rel).sum(1) / np.maximum(n_rel, 1)
    return float(ap[n_rel > 0].mean())


def drop(X, scales, T):
    Z = X.copy()
    for i in scales:
        Z[:, i] = 0
        Z[:, T + i] = 0
    return Z


def weighted(X, w, T):
    return X * np.sqrt(np.concatenate([w, w]))[None, :]


def saliency(X, labels, T):
    full = mean_ap(X, labels)
    return np.array([full - mean_ap(drop(X, [i], T), labels) for i in range(T)]), full


def analysis(H, W, labels, folds, rng, T=32) -> tuple[dict, dict]:
    res, times = {}, {}
    t = time.perf_counter()
    both = np.concatenate([H, W], 1) / np.sqrt(2)
    res["mAP"] = {"HKS": mean_ap(H, labels), "WKS": mean_ap(W, labels), "HKS+WKS": mean_ap(both, labels)}
    res["saliency_HKS"], _ = saliency(H, labels, T)
    s, full = saliency(W, labels, T)
    res["saliency_WKS"] = s
    w = np.maximum(s, 0) / np.maximum(s, 0).sum()
    res["mAP"]["WKS weighted"] = mean_ap(weighted(W, w, T), labels)
    times["baselines_saliency"] = time.perf_counter() - t
    t = time.perf_counter()
    res["random"] = [mean_ap(weighted(W, rng.dirichlet(np.ones(T)), T), labels) for _ in range(50)]
    for k in range(3):
        train = folds != k
        s_k, _ = saliency(W[train], labels[train], T)
        w_k = np.maximum(s_k, 0) / max(np.maximum(s_k, 0).sum(), 1e-300)
        res[f"fold{k}"] = mean_ap(weighted(W[~train], w_k, T), labels[~train])
    times["controls"] = time.perf_counter() - t
    t = time.perf_counter()
    inter = {}
    for i in range(T):
        for j in range(i + 1, T):
            inter[(i, j)] = full - mean_ap(drop(W, [i, j], T), labels) - s[i] - s[j]
    res["n_interactions"] = len(inter)
    times["interactions"] = time.perf_counter() - t
    t = time.perf_counter()
    phi = np.zeros(T)
    for _ in range(200):
        perm = rng.permutation(T)
        prev, kept = 0.0, []
        for i in perm:
            kept.append(i)
            cur = mean_ap(drop(W, [j for j in range(T) if j not in kept], T), labels)
            phi[i] += cur - prev
            prev = cur
    res["shapley"] = phi / 200
    times["shapley"] = time.perf_counter() - t
    return res, times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset_dir", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--processes", type=int, default=2)
    args = ap.parse_args()
    started = time.perf_counter()
    with open(args.dataset_dir / "labels.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    paths = [str(args.dataset_dir / r["file"]) for r in rows]
    labels = np.array([r["class"] for r in rows])
    with Pool(args.processes) as pool:
        meshes = pool.map(one_mesh, paths)
    t_meshes = time.perf_counter() - started
    t = time.perf_counter()
    sets = {key: np.stack([m["desc"][key] for m in meshes]) for key in meshes[0]["desc"]}
    sensitivity = {key: mean_ap(X, labels) for key, X in sets.items()}
    t_sens = time.perf_counter() - t
    within = np.zeros(len(labels), int)
    for c in np.unique(labels):
        within[labels == c] = np.arange((labels == c).sum())
    res, times = analysis(sets["HKS/K100/T32"], sets["WKS/K100/T32"], labels, within % 3, np.random.default_rng(0))
    times = {"meshes_wall_s": t_meshes,
             "eigen_s_sum_over_processes": sum(m["eigen_s"] for m in meshes),
             "descriptors_s_sum_over_processes": sum(m["descriptors_s"] for m in meshes),
             "sensitivity_s": t_sens, **{f"{k}_s": v for k, v in times.items()},
             "analysis_wall_s": time.perf_counter() - t, "total_wall_s": time.perf_counter() - started}
    out = {"mAP": res["mAP"], "sensitivity_mAP": sensitivity, "saliency_WKS": res["saliency_WKS"].tolist(),
           "n_shapes": len(labels), "timings": times}
    args.out.write_text(json.dumps(out, indent=2))
    print(json.dumps({"mAP": res["mAP"], "total_wall_s": times["total_wall_s"]}))


if __name__ == "__main__":
    main()
