"""Coarse scale groups: retrieval with only the short, mid or long third of the scales (and all of them)."""

from __future__ import annotations

import numpy as np

from service.analysis.terms import ScaleTerms

GROUP_NAMES = ("short", "mid", "long")


def scale_groups(T: int) -> dict[str, np.ndarray]:
    """Scale indices of each group: thirds of 0..T-1, the larger ones first (T = 32: 0-10, 11-21, 22-31)."""
    if T < 3:
        raise ValueError(f"scale groups need T >= 3, got {T}")
    return dict(zip(GROUP_NAMES, np.array_split(np.arange(T), 3)))


def group_metrics(terms: ScaleTerms, per_query: dict[str, np.ndarray] | None = None
                  ) -> dict[str, dict[str, float | None]]:
    """{short, mid, long, full} -> {mAP, P@5, Top-1} using only the scales of each group.

    ``per_query``: if given, receives each group's per-query AP (N,) under its group name (for the bootstrap)."""
    out = {}
    for name, idx in scale_groups(terms.T).items():
        out[name], ap = terms.metrics(terms.only(idx))
        if per_query is not None:
            per_query[name] = np.where(terms.scored, ap, np.nan)
    out["full"] = terms.metrics(terms.full)[0]
    return out
