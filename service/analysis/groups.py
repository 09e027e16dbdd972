"""Coarse scale groups: retrieval with only the short, mid or long third of the scales (and all of them).

The thirds are stated here once; the analysis (:func:`scale_groups`), its confidence section and the report's
claims and tables (:func:`group_slices`) all read them.
"""

from __future__ import annotations

import numpy as np

GROUP_NAMES = ("short", "mid", "long")


def group_slices(S: int) -> dict[str, slice]:
    """Index ranges of each group over S scales: thirds of 0..S-1, the larger ones first (S = 32: 0-10, 11-21,
    22-31); ValueError below 3 scales."""
    if S < 3:
        raise ValueError(f"scale groups need at least 3 scales, got {S}")
    first, second = -(-S // 3), -(-2 * S // 3)  # ceil(S / 3), ceil(2 S / 3): the remainder goes to the first ones
    return dict(zip(GROUP_NAMES, (slice(0, first), slice(first, second), slice(second, S)), strict=True))


def scale_groups(S: int) -> dict[str, np.ndarray]:
    """Scale indices (int64) of each group: :func:`group_slices` as index arrays."""
    scales = np.arange(S)
    return {name: scales[sl] for name, sl in group_slices(S).items()}
