"""Class spectral fingerprints F_c(i): the mean per-query saliency s_i(x) over the queries x of class c."""

from __future__ import annotations

import numpy as np


def fingerprints(per_query: np.ndarray, codes: np.ndarray, classes: np.ndarray) -> dict[str, list[float] | None]:
    """per_query (T, N) saliency (NaN for unscored queries) -> {class: T floats}, None for a class never scored."""
    ok = np.all(np.isfinite(per_query), axis=0)  # a query is scored for every scale or none
    n_classes = classes.shape[0]
    counts = np.bincount(codes[ok], minlength=n_classes)
    sums = np.zeros((n_classes, per_query.shape[0]))
    np.add.at(sums, codes[ok], per_query[:, ok].T)
    return {str(c): (list(map(float, sums[k] / counts[k])) if counts[k] else None) for k, c in enumerate(classes)}
