"""results["quality"]: which analysed shapes carry mesh defects, what repair did, and whether the flagged shapes
are retrieved differently from the clean ones (mean AP of each group, and a bootstrap interval of the difference).

The per-query APs are the primary descriptor's leave-one-out APs (``service.retrieval.evaluate``, the same ranking
as the suite's ``retrieval`` section). The interval resamples queries within their class (the ``confidence``
section's :class:`~service.analysis.confidence.Resampler`, seeded from the analysis' seed), so every replicate
keeps the class mix; each replicate's flagged and clean means are over the flagged / clean queries it drew.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from service.analysis.confidence import Resampler, percentile_interval

QUALITY_STREAM = 24  # second entropy word of this bootstrap's stream: not the confidence section's replicates


def shape_flags(quality_rows: Sequence[Mapping[str, Any] | None]) -> list[list[str]]:
    """The sorted defect flags of each shape (``[]`` when clean or never measured)."""
    return [sorted((q or {}).get("flags") or []) for q in quality_rows]


def retrieval_split(ap: np.ndarray, flagged: np.ndarray, codes: np.ndarray, *, seed: int,
                    n_boot: int) -> dict[str, Any]:
    """Mean AP of the flagged and of the clean queries (``ap`` (N,), NaN = not scored; ``flagged`` (N,) bool;
    ``codes`` (N,) class codes) and the flagged - clean difference with a 95 % within-class bootstrap interval
    (``lo``/``hi`` None when either group is empty or ``n_boot`` < 10)."""
    ap = np.asarray(ap, dtype=np.float64)
    flagged = np.asarray(flagged, dtype=bool)
    scored = np.isfinite(ap)
    groups = {}
    for name, members in (("flagged", flagged & scored), ("clean", ~flagged & scored)):
        n = int(members.sum())
        groups[name] = {"mAP": float(ap[members].mean()) if n else None, "n": n}
    estimate = (None if groups["flagged"]["mAP"] is None or groups["clean"]["mAP"] is None
                else groups["flagged"]["mAP"] - groups["clean"]["mAP"])
    lo = hi = None
    if estimate is not None and n_boot >= 10:
        V = np.vstack([np.where(flagged, ap, np.nan), np.where(~flagged, ap, np.nan)])
        rng = np.random.default_rng([int(seed), QUALITY_STREAM])
        boot = Resampler(np.asarray(codes), int(n_boot), rng).means(V)  # (n_boot, 2)
        low, high = percentile_interval(boot[:, 0] - boot[:, 1])
        lo, hi = (None if not np.isfinite(low) else float(low)), (None if not np.isfinite(high) else float(high))
    return {**groups, "difference": {"estimate": estimate, "lo": lo, "hi": hi}}


def changed(repair_log: Mapping[str, Any] | None) -> bool:
    """Whether a repair log records any change (a step with a non-zero ``changed``)."""
    return bool(repair_log) and any(step.get("changed") for step in repair_log.get("steps", []))


def quality_section(names: Sequence[str], quality_rows: Sequence[Mapping[str, Any] | None],
                    repair_logs: Sequence[Mapping[str, Any] | None], laplacians: Sequence[str], *,
                    primary: str, ap: np.ndarray, codes: np.ndarray, seed: int, n_boot: int) -> dict[str, Any]:
    """The ``quality`` document of an analysis over N shapes (every argument in collection order):
    ``n_shapes``, ``n_flagged``, ``counts`` {flag: shapes}, ``shapes`` {name: flags} (flagged ones only),
    ``repaired`` {name: repair log} (shapes whose geometry repair changed, their spectrum is of the repaired
    mesh; a policy that found nothing to do leaves the shape out), ``laplacian``
    {cotan, robust}, ``retrieval`` (see :func:`retrieval_split`, for the ``primary`` descriptor)."""
    flags = shape_flags(quality_rows)
    counts: dict[str, int] = {}
    for shape in flags:
        for flag in shape:
            counts[flag] = counts.get(flag, 0) + 1
    laplacian = {"cotan": 0, "robust": 0}
    for name in laplacians:
        laplacian[name] = laplacian.get(name, 0) + 1
    flagged = np.array([bool(f) for f in flags], dtype=bool)
    split = retrieval_split(ap, flagged, codes, seed=seed, n_boot=n_boot)
    return {
        "n_shapes": len(names),
        "n_flagged": int(flagged.sum()),
        "counts": dict(sorted(counts.items())),
        "shapes": {name: f for name, f in zip(names, flags, strict=True) if f},
        "repaired": {name: dict(log) for name, log in zip(names, repair_logs, strict=True) if changed(log)},
        "laplacian": laplacian,
        "retrieval": {"descriptor": primary, **split},
    }
