"""Pairwise masking interactions: I_ij = drop(i, j) - drop(i) - drop(j), drop = mAP_full - mAP_masked.

drop(i, j) masks scales i and j together: D_full - D_i - D_j. All T (T - 1) / 2 pairs are ranked as stacks of
distance matrices. I_ij > 0: the two scales are redundant substitutes (masking both hurts more than the sum);
I_ij < 0: they overlap (either one alone carries the information). The diagonal is 0 by definition.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from service.analysis.terms import ScaleTerms


def interactions(terms: ScaleTerms, map_full: float, map_masked: np.ndarray, *, n_top: int = 10,
                 progress: Callable[[float], None] | None = None) -> dict[str, Any]:
    """T x T interaction matrix and pair drops of one descriptor (``map_masked`` (T,) from the saliency)."""
    T = terms.T
    I, J = np.triu_indices(T, k=1)
    pair_map = np.empty(I.size)
    step = 8
    buf = np.empty((step, terms.N, terms.N))  # reused: fresh 23 MB stacks cost more in page faults than the sums
    single_masked = np.empty((terms.N, terms.N))
    for start in range(0, I.size, step):
        D = buf[: min(step, I.size - start)]
        for k, (i, j) in enumerate(zip(I[start:start + step], J[start:start + step])):
            if start + k == 0 or i != I[start + k - 1]:  # pairs come grouped by i: D_full - D_i once per i
                np.subtract(terms.full, terms.terms[i], out=single_masked)
            np.subtract(single_masked, terms.terms[j], out=D[k])  # (D_full - D_i) - D_j
        pair_map[start:start + step] = terms.mean_ap(terms.ap(D))
        if progress is not None:
            progress(min(1.0, (start + step) / I.size))
    single = map_full - np.asarray(map_masked)
    drop = np.diag(single)
    drop[I, J] = drop[J, I] = map_full - pair_map
    inter = np.zeros((T, T))
    inter[I, J] = inter[J, I] = drop[I, J] - single[I] - single[J]
    order = np.lexsort((np.arange(I.size), -np.abs(inter[I, J])))[:n_top]
    return {
        "n_pairs": int(I.size),
        "matrix": inter.tolist(),
        "pair_drop": drop.tolist(),
        "strongest": [{"i": int(I[k]), "j": int(J[k]), "interaction": float(inter[I[k], J[k]])} for k in order],
        "definition": "I_ij = drop(i,j) - drop(i) - drop(j), drop = mAP_full - mAP with the scales masked; "
                      "pair_drop holds drop(i,j) off the diagonal and drop(i) on it",
    }
