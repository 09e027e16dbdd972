"""Coarse scale groups: retrieval with only the short, mid or long third of the scales (and all of them)."""

from __future__ import annotations

import numpy as np

GROUP_NAMES = ("short", "mid", "long")


def scale_groups(S: int) -> dict[str, np.ndarray]:
    """Scale indices of each group: thirds of 0..S-1, the larger ones first (S = 32: 0-10, 11-21, 22-31)."""
    if S < 3:
        raise ValueError(f"scale groups need at least 3 scales, got {S}")
    return dict(zip(GROUP_NAMES, np.array_split(np.arange(S), 3), strict=False))
