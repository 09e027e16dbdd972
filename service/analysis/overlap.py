"""Failure diagnosis: cross-class confusion against the distance between class-mean descriptors.

confusion(A, B) = 1/2 [mean over A's queries of the fraction of their first tier (the |A| - 1 nearest shapes)
that lies in B  +  the same from B to A]; distance(A, B) = L2 distance between the class-mean descriptors, each
mean renormalised to unit norm.

The C (C - 1) / 2 class pairs are held as compact arrays (:class:`PairArrays`: class indices, distance,
confusion; 3.1 M pairs = 75 MB at 2,500 classes) and every statistic (correlations, quartile means, the class
resampling of the confidence section) is computed over ALL of them. Only the ``pairs`` list of the document is
bounded: up to :data:`PAIRS_LISTED_MAX` pairs it lists every pair (the results of every collection below about
9,000 shapes at 20 per class); above it, every pair with confusion > 0 and the ``PAIRS_LISTED_MAX`` closest
pairs, in the same (a, b) order, with ``pairs_total`` / ``pairs_listed`` saying so (listing 3.1 M pairs would
be ~250 MB of JSON and ~1 GB of Python objects in the analysis task).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import stats

from service.floats import finite_or_none

# Pairs listed in ``overlap.pairs``: every pair up to this many (C <= 447 classes); beyond, the confused and
# the closest ones (module doc). ~80 bytes of JSON per listed pair.
PAIRS_LISTED_MAX = 100_000


def confusion_matrix(tier_counts: np.ndarray, codes: np.ndarray, n_classes: int) -> np.ndarray:
    """Directed first-tier confusion (C, C): row A = mean over A's scored queries of the class histogram of their
    |A| - 1 nearest shapes, divided by |A| - 1. ``tier_counts`` (k, 3) [query class, retrieved class, count]
    summed over every query (the engine's ``tier`` output, :func:`service.analysis.engine.first_tier_counts`)."""
    sizes = np.bincount(codes, minlength=n_classes)
    tier = sizes - 1  # |A| - 1 of each class
    if tier_counts.size == 0 or tier.max(initial=0) <= 0:
        return np.zeros((n_classes, n_classes))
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
    return np.sqrt(sq, out=sq)


def _corr(fn: Any, x: np.ndarray, y: np.ndarray, name: str) -> dict[str, float | None]:
    if x.size < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:  # undefined for constant inputs
        return {name: None, "p": None}
    res = fn(x, y)
    stat, p = float(res[0]), float(res[1])
    return {name: finite_or_none(stat), "p": finite_or_none(p)}


@dataclass
class PairArrays:
    """Every class pair a < b (P = C (C - 1) / 2, in ``np.triu_indices`` order): class codes ``a``, ``b`` (P,)
    int, ``distance`` and symmetric ``confusion`` (P,) float64."""

    a: np.ndarray
    b: np.ndarray
    distance: np.ndarray
    confusion: np.ndarray

    @property
    def n(self) -> int:
        return int(self.a.size)


def pair_arrays(tier_counts: np.ndarray, X: np.ndarray, codes: np.ndarray, n_classes: int) -> PairArrays:
    """Confusion and class-mean distance of every class pair, from the first-tier counts and the matrix X (N, D).

    Memory: 16 C^2 bytes of (C, C) matrices while they are built, then 12 C^2 bytes of (P,) arrays (C = 2,500
    classes: 100 MB, then 75 MB)."""
    a, b = (i.astype(np.int32) for i in np.triu_indices(n_classes, k=1))
    directed = confusion_matrix(tier_counts, codes, n_classes)
    conf = 0.5 * (directed[a, b] + directed[b, a])  # (sym = (M + M.T) / 2)[a, b], element by element
    del directed
    return PairArrays(a, b, class_mean_distances(X, codes, n_classes)[a, b], conf)


def listed_pairs(pairs: PairArrays, limit: int = PAIRS_LISTED_MAX) -> np.ndarray:
    """Indices (ascending) of the pairs the document lists: all of them up to ``limit``, else every pair with
    confusion > 0 and the ``limit`` closest ones (distance, ties by position)."""
    if pairs.n <= limit:
        return np.arange(pairs.n)
    keep = pairs.confusion > 0
    keep[np.argsort(pairs.distance, kind="stable")[:limit]] = True
    return np.flatnonzero(keep)


def overlap(tier_counts: np.ndarray, X: np.ndarray, codes: np.ndarray, classes: np.ndarray, *, n_top: int = 10,
            pairs: PairArrays | None = None, pairs_listed_max: int = PAIRS_LISTED_MAX) -> dict[str, Any]:
    """The results.json ``overlap`` document: statistics over every class pair, ``top_pairs``, and ``pairs``
    (for the scatter; all of them up to ``pairs_listed_max``, see the module doc). ``pairs``: the
    :func:`pair_arrays` of the same inputs when the caller has them already."""
    C = classes.shape[0]
    pa = pairs if pairs is not None else pair_arrays(tier_counts, X, codes, C)
    a, b, conf, d = pa.a, pa.b, pa.confusion, pa.distance
    n_pairs = pa.n
    quarter = max(1, n_pairs // 4)
    by_distance = np.argsort(d, kind="stable")
    by_confusion = np.lexsort((np.arange(n_pairs), -conf))[: min(n_top, n_pairs)]
    names = [str(c) for c in classes]  # one str per class, shared by its pairs (not one per pair)
    pair = lambda k: {"a": names[a[k]], "b": names[b[k]], "confusion": finite_or_none(conf[k]),  # noqa: E731
                      "distance": finite_or_none(d[k])}
    listed = listed_pairs(pa, pairs_listed_max)
    doc = {
        "n_pairs": n_pairs,
        "pearson": _corr(stats.pearsonr, -d, conf, "r"),
        "spearman": _corr(stats.spearmanr, -d, conf, "rho"),
        "top_quartile_confusion": float(conf[by_distance[:quarter]].mean()) if n_pairs else None,
        "bottom_quartile_confusion": float(conf[by_distance[-quarter:]].mean()) if n_pairs else None,
        "top_pairs": [pair(k) for k in by_confusion],
        "pairs": [pair(k) for k in listed],
    }
    if listed.size < n_pairs:  # what the bounded list holds, and where its scatter's quartiles begin
        doc.update({
            "pairs_total": n_pairs, "pairs_listed": int(listed.size),
            "pairs_rule": f"every pair with confusion > 0 and the {pairs_listed_max} closest pairs (of {n_pairs}); "
                          "every statistic is over all pairs",
            "closest_quartile_max_distance": float(d[by_distance[quarter - 1]]),
            "farthest_quartile_min_distance": float(d[by_distance[-quarter]]),
        })
    return doc
