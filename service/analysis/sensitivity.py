"""Sensitivity: mAP change of HKS and WKS against (K = 100, T = 32) over the (K, T) grid of the paper."""

from __future__ import annotations

from typing import Any

from service.analysis.collection import Collection, descriptor_key
from service.descriptors import KINDS, SENSITIVITY_GRID
from service.retrieval import evaluate


def sensitivity(collection: Collection, *, K: int = 100, T: int = 32, hks_c: str = "4pi2",
                grid: list[tuple[int, int]] = SENSITIVITY_GRID, per_query: dict[str, Any] | None = None
                ) -> tuple[list[dict[str, Any]], list[str]]:
    """[{K, T, HKS_delta, WKS_delta}] for every grid point with descriptors present, and the notes on skips.

    ``per_query``: if given, receives the per-query AP (N,) of every evaluated set as "<kind>/K<K>/T<T>"."""
    notes: list[str] = []
    cache: dict[str, float] = {}

    def mAP(kind: str, k: int, t: int) -> float | None:
        key = descriptor_key(kind, k, t, hks_c)
        if key not in collection.descriptors:
            return None
        if key not in cache:
            res = evaluate(collection.descriptors[key], collection.labels)
            cache[key] = res.mAP
            if per_query is not None:
                per_query[f"{kind}/K{k}/T{t}"] = res.ap
        return cache[key]

    base = {kind: mAP(kind, K, T) for kind in KINDS}
    rows, missing = [], []
    for k, t in grid:
        row: dict[str, Any] = {"K": k, "T": t}
        for kind in KINDS:
            value = mAP(kind, k, t)
            if value is None:
                missing.append(descriptor_key(kind, k, t, hks_c))
            row[f"{kind}_delta"] = (value - base[kind]) if value is not None and base[kind] is not None else None
        if row["HKS_delta"] is not None or row["WKS_delta"] is not None:
            rows.append(row)
    if missing:
        notes.append(f"sensitivity: {len(missing)} of {2 * len(grid)} grid descriptor sets are not in the "
                     f"collection and were skipped: {', '.join(missing)}")
    return rows, notes
