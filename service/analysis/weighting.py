"""Saliency-weighted retrieval and the hard-5 classes.

d_w(x, y) = sum_i w_i D_i(x, y) with w = max(s, 0) / sum max(s, 0) from the WKS saliency. Hard-5 = the five
classes with the lowest unweighted WKS per-class mAP (ties by class name); hard-5 mAP = the mean AP of their
scored queries.
"""

from __future__ import annotations

import numpy as np

from service.retrieval import per_class_map


def hardest_classes(ap: np.ndarray, labels: np.ndarray, n: int = 5) -> list[str]:
    """The ``n`` classes with the lowest mean AP (N,) (classes never scored are skipped)."""
    per_class = {c: v for c, v in per_class_map(ap, labels).items() if v is not None}
    return sorted(per_class, key=lambda c: (per_class[c], c))[:n]


def subset_map(ap: np.ndarray, labels: np.ndarray, classes: list[str]) -> float | None:
    """Mean AP of the scored queries (finite entries of ``ap`` (..., N)) whose label is in ``classes``."""
    members = np.isin(labels, classes) & np.all(np.isfinite(ap.reshape(-1, ap.shape[-1])), axis=0)
    if not np.any(members):
        return None
    return float(ap[..., members].mean())


def stack_subset_map(ap: np.ndarray, labels: np.ndarray, classes: list[str]) -> np.ndarray:
    """Hard-class mAP of each row of a stack of per-query APs (S, N) -> (S,)."""
    members = np.isin(labels, classes) & np.all(np.isfinite(ap), axis=0)
    return ap[:, members].mean(axis=1) if np.any(members) else np.full(ap.shape[0], np.nan)
