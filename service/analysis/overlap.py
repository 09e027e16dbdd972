"""Failure diagnosis: cross-class confusion against the distance between class-mean descriptors.

confusion(A, B) = 1/2 [mean over A's queries of the fraction of their first tier (the |A| - 1 nearest shapes)
that lies in B  +  the same from B to A]; distance(A, B) = L2 distance between the class-mean descriptors, each
mean renormalised to unit norm.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy import stats


def confusion_matrix(tier_counts: np.ndarray, codes: np.ndarray, n_classes: int) -> np.ndarray:
    """Directed first-tier confusion (C, C): row A = mean over A's scored queries of the class histogram of their
    |A| - 1 nearest shapes, divided by |A| - 1. ``tier_counts`` (k, 3) [query class, retrieved class, count]
    summed over every query (the engine's ``tier`` output, :func:`service.analysis.engine.first_tier_counts`)."""
    out = np.zeros((n_classes, n_classes))
    sizes = np.bincount(codes, minlength=n_classes)
    tier = sizes - 1  # |A| - 1 of each class
    if tier_counts.size == 0 or tier.max(initial=0) <= 0:
        return out
    counts = np.zeros((n_classes, n_classes), dtype=np.int64)
    np.add.at(counts, (tier_counts[:, 0], tier_counts[:, 1]), tier_counts[:, 2])
    n_queries = np.where(tier > 0, sizes, 0)  # every query of a class with another member is scored
    tier_sum = (n_queries * tier).astype(np.float64)
    # Integer counts first, one division per class: equal counts give bit-equal rates (ties stay ties).
    per_query_tier = np.where(n_queries > 0, tier_sum / np.maximum(n_queries, 1), 1.0)
    return counts / (np.maximum(n_queries, 1) * per_query_tier)[:, None]


def class_mean_distances(X: np.ndarray, codes: np.ndarray, n_classes: int) -> np.ndarray:
    """(C, C) L2 distances between class-mean descriptors, each mean renormalised to unit norm."""
    sums = np.zeros((n_classes, X.shape[1]))
    np.add.at(sums, codes, X)
    means = sums / np.bincount(codes, minlength=n_classes)[:, None]
    means /= np.linalg.norm(means, axis=1, keepdims=True)
    # Row blocks of the (C, C, D) differences (1,000 classes x 64 dims would be 512 MB at once); the same
    # element-wise arithmetic, so the same bits.
    sq = np.empty((n_classes, n_classes))
    step = max(1, (16 << 20) // (8 * max(1, n_classes * X.shape[1])))
    for a in range(0, n_classes, step):
        sq[a:a + step] = np.square(means[a:a + step, None, :] - means[None, :, :]).sum(axis=2)
    return np.sqrt(sq)


def _corr(fn: Any, x: np.ndarray, y: np.ndarray, name: str) -> dict[str, float | None]:
    if x.size < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:  # undefined for constant inputs
        return {name: None, "p": None}
    res = fn(x, y)
    stat, p = float(res[0]), float(res[1])
    return {name: stat if np.isfinite(stat) else None, "p": p if np.isfinite(p) else None}


def overlap(tier_counts: np.ndarray, X: np.ndarray, codes: np.ndarray, classes: np.ndarray, *, n_top: int = 10
            ) -> dict[str, Any]:
    """The results.json ``overlap`` document, plus ``pairs`` (every class pair, for the scatter)."""
    C = classes.shape[0]
    directed = confusion_matrix(tier_counts, codes, C)
    sym = 0.5 * (directed + directed.T)
    dist = class_mean_distances(X, codes, C)
    a, b = np.triu_indices(C, k=1)
    conf, d = sym[a, b], dist[a, b]
    n_pairs = int(a.size)
    quarter = max(1, n_pairs // 4)
    by_distance = np.argsort(d, kind="stable")
    by_confusion = np.lexsort((np.arange(n_pairs), -conf))[: min(n_top, n_pairs)]
    pair = lambda k: {"a": str(classes[a[k]]), "b": str(classes[b[k]]), "confusion": float(conf[k]),  # noqa: E731
                      "distance": float(d[k])}
    return {
        "n_pairs": n_pairs,
        "pearson": _corr(stats.pearsonr, -d, conf, "r"),
        "spearman": _corr(stats.spearmanr, -d, conf, "rho"),
        "top_quartile_confusion": float(conf[by_distance[:quarter]].mean()) if n_pairs else None,
        "bottom_quartile_confusion": float(conf[by_distance[-quarter:]].mean()) if n_pairs else None,
        "top_pairs": [pair(k) for k in by_confusion],
        "pairs": [pair(k) for k in range(n_pairs)],
    }
