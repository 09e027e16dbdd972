"""Ablation saliency: s_i = mAP_full - mAP_mask_i, and per query s_i(x) = AP_full(x) - AP_mask_i(x).

mask_i zeroes dimensions i and T + i of every descriptor (no renormalisation), which removes exactly the term
D_i from the squared distances: D_mask_i = D_full - D_i (fast path, see :mod:`.terms`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.analysis.terms import ScaleTerms


@dataclass
class Saliency:
    """Global saliency (T,), per-query saliency (T, N) (NaN for unscored queries) and the APs behind them."""

    global_: np.ndarray
    per_query: np.ndarray
    ap_full: np.ndarray  # (N,)
    ap_masked: np.ndarray  # (T, N)
    map_full: float
    map_masked: np.ndarray  # (T,)
    n_unscored: int


def saliency(terms: ScaleTerms) -> Saliency:
    """Saliency of every scale of one descriptor (T rankings of D_full - D_i, evaluated as one stack)."""
    ap_full = terms.ap(terms.full)
    ap_masked = np.empty((terms.T, terms.N))
    step = 8
    buf = np.empty((min(step, terms.T), terms.N, terms.N))  # reused stack of D_full - D_i
    for start in range(0, terms.T, step):
        D = buf[: min(step, terms.T - start)]
        np.subtract(terms.full[None, :, :], terms.terms[start:start + step], out=D)
        ap_masked[start:start + step] = terms.ap(D)
    map_full = float(terms.mean_ap(ap_full))
    map_masked = terms.mean_ap(ap_masked)
    return Saliency(
        global_=map_full - map_masked,
        per_query=ap_full[None, :] - ap_masked,
        ap_full=ap_full,
        ap_masked=ap_masked,
        map_full=map_full,
        map_masked=map_masked,
        n_unscored=int((~terms.scored).sum()),
    )


def saliency_weights(s: np.ndarray) -> np.ndarray:
    """w_i = max(s_i, 0) / sum_j max(s_j, 0) (T,); uniform 1/T when no scale has positive saliency."""
    pos = np.maximum(np.asarray(s, dtype=np.float64), 0.0)
    total = pos.sum()
    return pos / total if total > 0 else np.full(pos.shape, 1.0 / pos.shape[0])
