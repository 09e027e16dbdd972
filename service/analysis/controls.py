"""Controls for saliency weighting: random weights, cross-fold weights, and the held-out protocol.

- Random: ``n_random`` weight vectors drawn uniform on [0, 1)^T with ``numpy.random.default_rng(seed)``, each
  normalised to sum 1; mean and sample std (ddof = 1) of mAP and hard-5 mAP.
- Folds: fold f = the shapes whose index within their class (dataset order) is f mod n_folds. A fold's saliency
  comes from leave-one-out retrieval inside the fold only.
- Cross-fold (the paper): each fold's weights applied to the full set; mean over folds.
- Held-out (beyond the paper): fold f's weights scored only by queries outside f retrieving among shapes outside
  f, next to the unweighted figures of the same protocol, so no shape both sets and scores the weights.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from service.analysis.saliency import saliency, saliency_weights
from service.analysis.terms import ScaleTerms
from service.analysis.weighting import stack_subset_map, subset_map


def random_weights(T: int, n: int, seed: int) -> np.ndarray:
    """(n, T) non-negative weights, rows summing to 1, deterministic in ``seed``."""
    W = np.random.default_rng(seed).uniform(0.0, 1.0, size=(n, T))
    return W / W.sum(axis=1, keepdims=True)


def random_control(terms: ScaleTerms, labels: np.ndarray, hard5: list[str], n: int, seed: int,
                   per_query: dict[str, np.ndarray] | None = None) -> dict[str, Any]:
    """mAP and hard-5 mAP under ``n`` random weightings (ranked as one stack of weighted distance matrices).

    ``per_query``: if given, receives "ap": the per-query AP (n, N) of every trial (for the bootstrap)."""
    W = random_weights(terms.T, n, seed)
    ap = np.concatenate([terms.ap(terms.weighted(W[i:i + 8]), non_negative=True) for i in range(0, n, 8)])
    if per_query is not None:
        per_query["ap"] = ap
    maps = terms.mean_ap(ap)
    hard = stack_subset_map(ap, labels, hard5)
    ddof = 1 if n > 1 else 0
    return {"n": int(n), "seed": int(seed), "mAP_mean": float(maps.mean()), "mAP_std": float(maps.std(ddof=ddof)),
            "hard5_mean": float(np.nanmean(hard)), "hard5_std": float(np.nanstd(hard, ddof=ddof))}


def fold_weights(X: np.ndarray, codes: np.ndarray, folds: np.ndarray, n_folds: int) -> tuple[list[np.ndarray], list[int]]:
    """Saliency weights (T,) of each fold (LOO inside the fold) and the number of unscored queries per fold."""
    weights, unscored = [], []
    for f in range(n_folds):
        member = folds == f
        sal = saliency(ScaleTerms(X[member], codes[member]))
        weights.append(saliency_weights(sal.global_))
        unscored.append(sal.n_unscored)
    return weights, unscored


def cross_fold(terms: ScaleTerms, labels: np.ndarray, hard5: list[str], weights: list[np.ndarray],
               per_query: dict[str, np.ndarray] | None = None) -> dict[str, Any]:
    """Each fold's weights applied to the full set: mean mAP and hard-5 mAP over folds, and each fold's.

    ``per_query``: if given, receives "ap": the per-query AP (N,) averaged over the folds (for the bootstrap)."""
    ap = terms.ap(terms.weighted(np.stack(weights)))  # (F, N)
    if per_query is not None:
        per_query["ap"] = ap.mean(axis=0)  # every fold scores the same queries: its mean is the mean over folds
    maps = terms.mean_ap(ap)
    hard = stack_subset_map(ap, labels, hard5)
    return {"mAP": float(maps.mean()), "hard5_mAP": float(np.nanmean(hard)),
            "per_fold": [{"mAP": float(m), "hard5_mAP": float(h)} for m, h in zip(maps, hard)]}


def held_out(X: np.ndarray, codes: np.ndarray, labels: np.ndarray, folds: np.ndarray, hard5: list[str],
             weights: list[np.ndarray], per_query: dict[str, np.ndarray] | None = None) -> dict[str, Any]:
    """Weights of fold f scored on the shapes outside f only (queries and gallery); means over folds.

    ``per_query``: if given, receives "ap": each query's weighted AP averaged over the folds that score it (N,),
    NaN where none does (for the bootstrap; its mean equals ``mAP`` when the folds have equal sizes)."""
    rows = []
    sums, counts = np.zeros(X.shape[0]), np.zeros(X.shape[0])
    for f, w in enumerate(weights):
        outside = folds != f
        sub = ScaleTerms(X[outside], codes[outside])
        ap = sub.ap(np.stack([sub.full, sub.weighted(w)]))  # (2, n_outside): unweighted, weighted
        ok = np.isfinite(ap[1])
        sums[np.flatnonzero(outside)[ok]] += ap[1][ok]
        counts[np.flatnonzero(outside)[ok]] += 1
        maps = sub.mean_ap(ap)
        hard = stack_subset_map(ap, labels[outside], hard5)
        rows.append({"fold": f, "n_shapes": int(outside.sum()), "unweighted_mAP": float(maps[0]),
                     "mAP": float(maps[1]), "unweighted_hard5_mAP": _f(hard[0]), "hard5_mAP": _f(hard[1])})
    if per_query is not None:
        per_query["ap"] = np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)
    mean = lambda k: _f(np.nanmean([r[k] if r[k] is not None else np.nan for r in rows]))  # noqa: E731
    return {"mAP": mean("mAP"), "hard5_mAP": mean("hard5_mAP"), "unweighted_mAP": mean("unweighted_mAP"),
            "unweighted_hard5_mAP": mean("unweighted_hard5_mAP"),
            "gain": _f(np.mean([r["mAP"] - r["unweighted_mAP"] for r in rows])), "per_fold": rows}


def _f(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


__all__ = ["cross_fold", "fold_weights", "held_out", "random_control", "random_weights", "subset_map"]
