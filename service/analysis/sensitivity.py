"""Sensitivity: mAP change of HKS and WKS against (K = 100, T = 32) over the (K, T) grid of the paper."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from service.analysis.collection import Collection, descriptor_key
from service.descriptors import KINDS, SENSITIVITY_GRID
from service.retrieval import evaluate


def sensitivity_table(mean_ap: Callable[[str], float | None], *, K: int = 100, T: int = 32, hks_c: str = "4pi2",
                      grid: list[tuple[int, int]] = SENSITIVITY_GRID) -> tuple[list[dict[str, Any]], list[str]]:
    """[{K, T, HKS_delta, WKS_delta}] for every grid point with descriptors present, and the notes on skips.

    ``mean_ap(key)`` is the mAP of the descriptor set ``key`` (:func:`descriptor_key`), None when it is absent;
    each delta is against (K, T) of the same kind."""
    base = {kind: mean_ap(descriptor_key(kind, K, T, hks_c)) for kind in KINDS}
    rows, missing, notes = [], [], []
    for k, t in grid:
        row: dict[str, Any] = {"K": k, "T": t}
        for kind in KINDS:
            value = mean_ap(descriptor_key(kind, k, t, hks_c))
            if value is None:
                missing.append(descriptor_key(kind, k, t, hks_c))
            row[f"{kind}_delta"] = (value - base[kind]) if value is not None and base[kind] is not None else None
        if row["HKS_delta"] is not None or row["WKS_delta"] is not None:
            rows.append(row)
    if missing:
        notes.append(f"sensitivity: {len(missing)} of {2 * len(grid)} grid descriptor sets are not in the "
                     f"collection and were skipped: {', '.join(missing)}")
    return rows, notes


def sensitivity(collection: Collection, *, K: int = 100, T: int = 32, hks_c: str = "4pi2",
                grid: list[tuple[int, int]] = SENSITIVITY_GRID) -> tuple[list[dict[str, Any]], list[str]]:
    """:func:`sensitivity_table` of a collection, each set ranked by :func:`service.retrieval.evaluate`."""

    def mean_ap(key: str) -> float | None:
        return evaluate(collection.descriptors[key], collection.labels).mAP if key in collection.descriptors else None

    return sensitivity_table(mean_ap, K=K, T=T, hks_c=hks_c, grid=grid)
