"""Controls for saliency weighting: random weights, cross-fold weights, and the held-out protocol.

- Random: ``n_random`` weight vectors drawn uniform on [0, 1)^S with ``numpy.random.default_rng(seed)``, each
  normalised to sum 1; mean and sample std (ddof = 1) of mAP and hard-5 mAP.
- Folds: fold f = the shapes whose index within their class (dataset order) is f mod n_folds. A fold's saliency
  comes from leave-one-out retrieval inside the fold only.
- Cross-fold (the paper): each fold's weights applied to the full set; mean over folds.
- Held-out (beyond the paper): fold f's weights scored only by queries outside f retrieving among shapes outside
  f, next to the unweighted figures of the same protocol, so no shape both sets and scores the weights.

Every function here reduces per-query AP vectors computed by the engine (:mod:`.engine`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from service.analysis.saliency import mean_ap
from service.analysis.weighting import stack_subset_map, subset_map
from service.floats import finite_or_none


def random_weights(S: int, n: int, seed: int) -> np.ndarray:
    """(n, S) non-negative weights, rows summing to 1, deterministic in ``seed``."""
    W = np.random.default_rng(seed).uniform(0.0, 1.0, size=(n, S))
    return W / W.sum(axis=1, keepdims=True)


def random_control(ap: np.ndarray, scored: np.ndarray, labels: np.ndarray, hard5: list[str], seed: int
                   ) -> dict[str, Any]:
    """mAP and hard-5 mAP statistics of ``ap`` (n, N): the per-query AP under each random weighting."""
    n = ap.shape[0]
    maps = mean_ap(ap, scored)
    hard = stack_subset_map(ap, labels, hard5)
    ddof = 1 if n > 1 else 0
    return {"n": int(n), "seed": int(seed), "mAP_mean": float(maps.mean()), "mAP_std": float(maps.std(ddof=ddof)),
            "hard5_mean": float(np.nanmean(hard)), "hard5_std": float(np.nanstd(hard, ddof=ddof))}


def cross_fold(ap: np.ndarray, scored: np.ndarray, labels: np.ndarray, hard5: list[str]) -> dict[str, Any]:
    """Each fold's weights applied to the full set (``ap`` (F, N)): mean mAP and hard-5 mAP, and each fold's."""
    maps = mean_ap(ap, scored)
    hard = stack_subset_map(ap, labels, hard5)
    return {"mAP": float(maps.mean()), "hard5_mAP": float(np.nanmean(hard)),
            "per_fold": [{"mAP": float(m), "hard5_mAP": float(h)} for m, h in zip(maps, hard, strict=False)]}


def held_out(per_fold: list[tuple[np.ndarray, np.ndarray, np.ndarray]], labels: np.ndarray, hard5: list[str]
             ) -> dict[str, Any]:
    """``per_fold[f]`` = (outside (n_f,) global indices, unweighted AP (n_f,), weighted AP (n_f,)), AP inside
    the collection of the shapes outside f. Means over folds."""
    rows = []
    for f, (outside, ap_u, ap_w) in enumerate(per_fold):
        ap = np.stack([ap_u, ap_w])
        scored = np.isfinite(ap_u)
        maps = mean_ap(ap, scored)
        hard = stack_subset_map(ap, labels[outside], hard5)
        rows.append({"fold": f, "n_shapes": int(outside.size), "unweighted_mAP": float(maps[0]),
                     "mAP": float(maps[1]), "unweighted_hard5_mAP": finite_or_none(hard[0]),
                     "hard5_mAP": finite_or_none(hard[1])})
    mean = lambda k: finite_or_none(np.nanmean([r[k] if r[k] is not None else np.nan for r in rows]))  # noqa: E731
    return {"mAP": mean("mAP"), "hard5_mAP": mean("hard5_mAP"), "unweighted_mAP": mean("unweighted_mAP"),
            "unweighted_hard5_mAP": mean("unweighted_hard5_mAP"),
            "gain": finite_or_none(np.mean([r["mAP"] - r["unweighted_mAP"] for r in rows])), "per_fold": rows}




__all__ = ["cross_fold", "held_out", "random_control", "random_weights", "subset_map"]
