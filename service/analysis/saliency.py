"""Ablation saliency: s_i = mAP_full - mAP_mask_i, and per query s_i(x) = AP_full(x) - AP_mask_i(x).

mask_i zeroes every dimension that belongs to scale i (no renormalisation), which removes exactly the term D_i
from the squared distances: D_mask_i = D_full - D_i (the engine's ``drop`` variant, see :mod:`.engine`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass
class Saliency:
    """Global saliency (S,), per-query saliency (S, N) (NaN for unscored queries) and the APs behind them."""

    global_: np.ndarray
    per_query: np.ndarray
    ap_full: np.ndarray  # (N,)
    ap_masked: np.ndarray  # (S, N)
    map_full: float
    map_masked: np.ndarray  # (S,)
    n_unscored: int


def mean_ap(ap: np.ndarray, scored: np.ndarray) -> np.ndarray:
    """mAP over the scored queries (last axis) of per-query AP arrays (NaN when none is scored)."""
    if not np.any(scored):
        return np.full(ap.shape[:-1], np.nan)
    return ap[..., scored].mean(axis=-1)


def saliency(ap_full: np.ndarray, ap_masked: np.ndarray, scored: np.ndarray) -> Saliency:
    """Saliency of every scale from the per-query APs of the full descriptor (N,) and of each mask (S, N)."""
    map_full = float(mean_ap(ap_full, scored))
    map_masked = mean_ap(ap_masked, scored)
    return Saliency(global_=map_full - map_masked, per_query=ap_full[None, :] - ap_masked, ap_full=ap_full,
                    ap_masked=ap_masked, map_full=map_full, map_masked=map_masked, n_unscored=int((~scored).sum()))


def saliency_weights(s: Any) -> np.ndarray:
    """The paper's saliency weighting (S,) -> (S,): w_i = max(s_i, 0) / sum_j max(s_j, 0).

    A non-finite s_i (null in results.json) counts as 0. When no scale has a positive saliency the weights are
    uniform, 1/S: every scale helps equally little, and the weighted distance is the plain one (scaled by 1/S,
    which changes no ranking). The one rule of both the analysis (its "P saliency-weighted" retrieval, with a note)
    and the API's ``weights=saliency:<analysis id>``.
    """
    values = np.asarray(s, dtype=np.float64)
    pos = np.where(np.isfinite(values), np.maximum(values, 0.0), 0.0)
    total = pos.sum()
    return pos / total if total > 0 else np.full(pos.shape, 1.0 / pos.shape[0])
