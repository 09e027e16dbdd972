"""Pairwise masking interactions: I_ij = drop(i, j) - drop(i) - drop(j), drop = mAP_full - mAP_masked.

drop(i, j) masks scales i and j together: D_full - D_i - D_j (the engine's ``drop`` variant [i, j]), one ranking
per pair, S (S - 1) / 2 pairs. I_ij > 0: the two scales are redundant substitutes (masking both hurts more than
the sum); I_ij < 0: they overlap (either one alone carries the information). The diagonal is 0 by definition.

Exact over every query up to the cost budget; above it the pair drops are estimated on a seeded uniform sample
of the scored queries (against the whole gallery) by the difference estimator mean_q [AP_full(q) - AP_ij(q)],
with its standard error (finite-population corrected); the single drops stay exact.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def pairs(S: int) -> tuple[np.ndarray, np.ndarray]:
    """(I, J) of every pair i < j, grouped by i."""
    return np.triu_indices(S, k=1)


def interactions(pair_ap: np.ndarray, ap_full: np.ndarray, rows: np.ndarray, map_full: float,
                 map_masked: np.ndarray, *, n_scored_total: int, n_top: int = 10) -> tuple[dict[str, Any], dict | None]:
    """The results document of one descriptor and, when ``rows`` is a sample, its estimates entry.

    ``pair_ap`` (n_pairs, n) per-query AP of each pair mask over the queries ``rows`` (n,) (every scored query
    when exact), ``ap_full`` (N,), ``map_masked`` (S,) from the saliency.
    """
    S = np.asarray(map_masked).shape[0]
    I, J = pairs(S)
    sampled = rows.size < n_scored_total
    if sampled:
        diff = ap_full[rows][None, :] - pair_ap  # (n_pairs, n): per-query drop
        pair_drop = diff.mean(axis=1)
        fpc = np.sqrt(max(0.0, 1.0 - rows.size / n_scored_total))
        se = diff.std(axis=1, ddof=1) / np.sqrt(rows.size) * fpc if rows.size > 1 else np.full(I.size, np.nan)
    else:
        pair_drop = map_full - pair_ap.mean(axis=1)
        se = None
    single = map_full - np.asarray(map_masked)
    drop = np.diag(single)
    drop[I, J] = drop[J, I] = pair_drop
    inter = np.zeros((S, S))
    inter[I, J] = inter[J, I] = drop[I, J] - single[I] - single[J]
    order = np.lexsort((np.arange(I.size), -np.abs(inter[I, J])))[:n_top]
    doc = {
        "n_pairs": int(I.size),
        "matrix": inter.tolist(),
        "pair_drop": drop.tolist(),
        "strongest": [{"i": int(I[k]), "j": int(J[k]), "interaction": float(inter[I[k], J[k]])} for k in order],
        "definition": "I_ij = drop(i,j) - drop(i) - drop(j), drop = mAP_full - mAP with the scales masked; "
                      "pair_drop holds drop(i,j) off the diagonal and drop(i) on it",
    }
    if not sampled:
        return doc, None
    se_m = np.zeros((S, S))
    se_m[I, J] = se_m[J, I] = se
    return doc, {"n_queries": int(rows.size), "N": int(n_scored_total), "matrix": se_m.tolist(),
                 "pair_drop": se_m.tolist()}
