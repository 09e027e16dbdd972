"""Bootstrap confidence for every number the claims rest on: the ``confidence`` section of results.json.

Queries are resampled within their class (:mod:`service.analysis.resampling`: one count matrix W, drawn once per
analysis); the gallery stays the whole collection, so the per-query vectors of the analysis (``per_query``, the
table "The per-query vectors" of docs/ARCHITECTURE.md) are reused and nothing is re-ranked.

Class pairs (the overlap correlations and the confusion quartile ratio) are not independent (pairs share
classes): they are resampled by drawing *classes* with replacement and taking all pairs of distinct classes of
the draw.

Intervals are percentile 95% intervals. Paired differences carry a two-sided bootstrap p-value; per-scale
significance of the saliency uses Holm's step-down over the S scales of each descriptor. The claims' quantities
are declared with the claims (:mod:`service.analysis.claims_table`).

The random stream is ``numpy.random.default_rng([seed, 14])`` (distinct from the random-weight control, which
uses ``default_rng(seed)``): first the query counts class by class (codes ascending, one
``integers(0, n_c, size=(n_boot, n_c))`` draw each: member j of the draw is the class's j-th query in dataset
order), then the class draws of the overlap (``integers(0, C, size=(n_boot, C))``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from service.analysis.claims_table import (
    CONCAT,
    DESCRIPTORS,
    PRIMARY,
    WEIGHTED,
    ClaimInputs,
    Sensitivity,
    ap,
    claim_quantities,
)
from service.analysis.groups import group_slices
from service.analysis.request import DEFAULT_N_BOOT
from service.analysis.resampling import (
    ALPHA,
    LEVEL,
    STREAM,
    W_ROWS,
    MeanTable,
    Resampler,
    bootstrap_p,
    bootstrap_rng,
    holm,
    interval_doc,
    percentile_interval,
    quiet,
    sign_changes,
)
from service.errors import AnalysisError
from service.floats import finite_or_none

__all__ = ["DEFAULT_N_BOOT", "W_ROWS", "Resampler", "bootstrap_p", "bootstrap_rng", "confidence_section", "holm",
           "percentile_interval", "sign_changes"]

METRICS = ("AP", "P@5", "Top-1")
RESULT_METRIC = {"AP": "mAP", "P@5": "P@5", "Top-1": "Top-1"}


def confidence_section(per_query: Mapping[str, np.ndarray], codes: np.ndarray, results: Mapping[str, Any], *,
                       n_boot: int = DEFAULT_N_BOOT, seed: int = 0, pairs: Any = None) -> dict[str, Any]:
    """The ``confidence`` section from the per-query vectors (docs/ARCHITECTURE.md), class codes (N,) and the
    results document (only its ``retrieval``/``saliency`` names, ``overlap.pairs`` and ``sensitivity`` rows).
    ``pairs``: the overlap's :class:`service.analysis.overlap.PairArrays` (every class pair; the suite passes
    them, so that the document may list a subset).

    Keys: ``retrieval.<name>.<metric>`` {lo, hi}; ``saliency.<desc>`` {lo [S], hi [S], p [S]};
    ``saliency_significance.<desc>`` (Holm over the S scales); ``differences.<name>`` {estimate, lo, hi, p};
    ``overlap`` {spearman, pearson, quartile_ratio} from class resampling; ``sensitivity`` intervals of every
    Table 1 delta; ``quantities.<claim id>`` {estimate, lo, hi} (the deciding quantity of each claim of
    :mod:`service.analysis.claims_table`); ``method`` (how it was resampled) and ``seconds``.
    """
    started = time.perf_counter()
    codes = np.asarray(codes)
    rng = bootstrap_rng(seed)
    rs = Resampler(codes, n_boot, rng)
    for key, v in per_query.items():
        if np.shape(v) != (codes.size,):
            raise AnalysisError(f"per_query[{key!r}] has shape {np.shape(v)}, expected ({codes.size},)")
    tab = MeanTable()
    retrieval_names = _add_retrieval(tab, per_query, results)
    S_of = _add_saliency(tab, per_query, results)
    _add_others(tab, per_query)
    classes = _class_sets(per_query, rs)
    _add_hard(tab, per_query, codes, classes)
    tab.run(rs)

    out: dict[str, Any] = {"method": _method(rs, seed, classes)}
    out["retrieval"] = _retrieval_intervals(tab, retrieval_names)
    sal_est, sal_boot = _saliency_curves(tab, S_of)
    out["saliency"], out["saliency_significance"] = _saliency_intervals(sal_est, sal_boot)
    out["differences"] = _differences(tab, S_of)
    out["sensitivity"], sensitivity = _sensitivity(tab, per_query, results, S_of)
    t_overlap = time.perf_counter()
    out["overlap"] = _overlap_intervals(results, rng, rs.n_boot, pairs, rs.classes.size)
    out["seconds_overlap"] = time.perf_counter() - t_overlap
    out["quantities"] = claim_quantities(ClaimInputs(
        means=tab, S_of=S_of, sal_est=sal_est, sal_boot=sal_boot, sensitivity=sensitivity, rs=rs, codes=codes,
        per_query=per_query, class_map=classes.class_map, osc_hard=classes.osc_hard, easy=classes.easy,
        overlap=out["overlap"]))
    out["seconds"] = time.perf_counter() - started
    return out


# ---- the vectors whose means are resampled ----------------------------------------------------------------------
def _add_retrieval(tab: MeanTable, per_query: Mapping[str, np.ndarray], results: Mapping[str, Any]) -> list[str]:
    """Every metric of every retrieval entry with per-query vectors; returns those entries' names."""
    names = [n for n in (results.get("retrieval") or {}) if ap(n) in per_query]
    for name in names:
        for metric in METRICS:
            key = f"retrieval/{name}/{metric}"
            if key in per_query:
                tab.add(key, per_query[key])
    return names


def _add_saliency(tab: MeanTable, per_query: Mapping[str, np.ndarray], results: Mapping[str, Any]
                  ) -> dict[str, int]:
    """The per-query saliency of every scale (full AP - AP with the scale masked) as ``sal/<desc>/<i>``;
    returns the number of scales of each descriptor with a saliency curve."""
    S_of: dict[str, int] = {}
    for d in results.get("saliency") or {}:
        if ap(d) not in per_query or f"masked/{d}/0" not in per_query:
            continue
        S_of[d] = S = len(results["saliency"][d])
        full = np.asarray(per_query[ap(d)], dtype=float)
        for i in range(S):
            tab.add(f"sal/{d}/{i}", full - np.asarray(per_query[f"masked/{d}/{i}"], dtype=float))
    return S_of


def _add_others(tab: MeanTable, per_query: Mapping[str, np.ndarray]) -> None:
    """Scale groups, cross-fold, held-out and sensitivity vectors as they are; the mean of the random trials."""
    for key in per_query:
        if key.startswith("group/") or key in ("cross_fold", "held_out") or key.startswith("sensitivity/"):
            tab.add(key, per_query[key])
    random_keys = sorted((k for k in per_query if k.startswith("random/")), key=lambda k: int(k.split("/")[1]))
    if random_keys:
        with quiet():
            tab.add("random_mean", np.nanmean(np.stack([per_query[k] for k in random_keys]), axis=0))


@dataclass(frozen=True)
class _Classes:
    hard: np.ndarray  # the suite's hard-5 (fewer if there are fewer classes)
    osc_hard: np.ndarray  # hardest vs easiest for the fingerprint contrast: disjoint sets of k each
    easy: np.ndarray
    class_map: np.ndarray | None  # (C,) per-class mean AP of the primary


def _class_sets(per_query: Mapping[str, np.ndarray], rs: Resampler) -> _Classes:
    """The hard-5 (and easy-5) classes: the lowest (highest) per-class mean AP of the primary, ties by code --
    the suite's rule (ties by class name; codes are the sorted class names)."""
    primary_ap = per_query.get(ap(PRIMARY))
    empty = np.empty(0, dtype=int)
    if primary_ap is None:
        return _Classes(empty, empty, empty, None)
    with quiet():
        class_map = np.array([np.nanmean(primary_ap[m]) if np.any(np.isfinite(primary_ap[m])) else np.nan
                              for m in rs.members])
    ok = np.flatnonzero(np.isfinite(class_map))
    order = ok[np.lexsort((ok, class_map[ok]))]
    k = min(5, order.size // 2)
    return _Classes(rs.classes[order[:5]], rs.classes[order[:k]], rs.classes[order[::-1][:k]], class_map)


def _add_hard(tab: MeanTable, per_query: Mapping[str, np.ndarray], codes: np.ndarray, classes: _Classes) -> None:
    """The hard-5 restrictions (NaN outside the hard classes) of the weighted, primary, cross-fold and random APs."""
    if classes.class_map is None:
        return
    in_hard = np.isin(codes, classes.hard)
    for key in (ap(WEIGHTED), ap(PRIMARY), "cross_fold"):
        if key in per_query:
            tab.add(f"hard/{key}", np.where(in_hard, per_query[key], np.nan))
    if "random_mean" in tab:
        tab.add("hard/random_mean", np.where(in_hard, tab.row("random_mean"), np.nan))


def _method(rs: Resampler, seed: int, classes: _Classes) -> dict[str, Any]:
    return {"n_boot": rs.n_boot, "seed": int(seed), "level": LEVEL, "interval": "percentile",
            "unit": "queries resampled with replacement within their class (class sizes kept); gallery fixed",
            "overlap_unit": "classes resampled with replacement; all pairs of distinct drawn classes",
            "stream": f"numpy.random.default_rng([seed, {STREAM}])", "hard_classes": [int(c) for c in classes.hard],
            "oscillation_hard_classes": [int(c) for c in classes.osc_hard],
            "easy_classes": [int(c) for c in classes.easy]}


# ---- the phases of the section ----------------------------------------------------------------------------------
def _retrieval_intervals(tab: MeanTable, names: list[str]) -> dict[str, Any]:
    retrieval: dict[str, Any] = {}
    for name in names:
        retrieval[name] = {}
        for metric in METRICS:
            key = f"retrieval/{name}/{metric}"
            if key in tab:
                lo, hi = percentile_interval(tab.boot[key])
                retrieval[name][RESULT_METRIC[metric]] = {"lo": finite_or_none(lo), "hi": finite_or_none(hi)}
    return retrieval


def _saliency_curves(tab: MeanTable, S_of: Mapping[str, int]
                     ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """The saliency curve (S,) of each descriptor and its replicates (n_boot, S)."""
    est = {d: np.array([tab.est[f"sal/{d}/{i}"] for i in range(S)]) for d, S in S_of.items()}
    boot = {d: np.stack([tab.boot[f"sal/{d}/{i}"] for i in range(S)], axis=1) for d, S in S_of.items()}
    return est, boot


def _saliency_intervals(sal_est: Mapping[str, np.ndarray], sal_boot: Mapping[str, np.ndarray]
                        ) -> tuple[dict[str, Any], dict[str, Any]]:
    """Per-scale intervals and p-values of each curve, and Holm's significance over its S scales."""
    saliency: dict[str, Any] = {}
    significance: dict[str, Any] = {}
    for d, est in sal_est.items():
        boot, S = sal_boot[d], est.size
        lo, hi = percentile_interval(boot)
        p = np.array([bootstrap_p(float(est[i]), boot[:, i]) or 1.0 for i in range(S)])
        rejected, adjusted = holm(p)
        saliency[d] = {"lo": [finite_or_none(x) for x in lo], "hi": [finite_or_none(x) for x in hi], "p": p.tolist()}
        significance[d] = {"alpha": ALPHA, "correction": "holm", "n_scales": S,
                           "above": int(np.sum(rejected & (est > 0))), "below": int(np.sum(rejected & (est < 0))),
                           "p_holm": adjusted.tolist()}
    return saliency, significance


Formula = Callable[[Mapping[str, Any]], Any]


def _difference_formulas(S_of: Mapping[str, int]) -> list[tuple[str, Formula]]:
    """The paired differences of the section: (name, formula of the means)."""
    A = ap
    out: list[tuple[str, Formula]] = [
        ("WKS-HKS", lambda m: m[A("WKS")] - m[A("HKS")]),
        ("HKS+WKS-WKS", lambda m: m[A(CONCAT)] - m[A("WKS")]),
        ("weighted-unweighted", lambda m: m[A(WEIGHTED)] - m[A(PRIMARY)]),
        ("hard5_gain", lambda m: m[f"hard/{A(WEIGHTED)}"] - m[f"hard/{A(PRIMARY)}"]),
        ("crossfold-weighted", lambda m: m["cross_fold"] - m[A(WEIGHTED)]),
        ("crossfold-weighted hard5", lambda m: m["hard/cross_fold"] - m[f"hard/{A(WEIGHTED)}"]),
        ("random-unweighted", lambda m: m["random_mean"] - m[A(PRIMARY)]),
        ("random-weighted", lambda m: m["random_mean"] - m[A(WEIGHTED)]),
        ("weighted-short_only", lambda m: m[A(WEIGHTED)] - m[f"group/{PRIMARY}/short"]),
        ("held_out-unweighted", lambda m: m["held_out"] - m[A(PRIMARY)]),
    ]
    for d in DESCRIPTORS:
        for g in ("short", "mid", "long"):
            out.append((f"{d} {g}-full", lambda m, d=d, g=g: m[f"group/{d}/{g}"] - m[A(d)]))
        out.append((f"{d} short-mid", lambda m, d=d: m[f"group/{d}/short"] - m[f"group/{d}/mid"]))
        out.append((f"{d} short-long", lambda m, d=d: m[f"group/{d}/short"] - m[f"group/{d}/long"]))
        out.append((f"{d} mid-long", lambda m, d=d: m[f"group/{d}/mid"] - m[f"group/{d}/long"]))
    for d, S in S_of.items():
        sl = group_slices(S)
        for g in ("short", "mid", "long"):
            idx = range(S)[sl[g]]
            out.append((f"{d} mean saliency {g}",
                        lambda m, d=d, idx=idx: sum(m[f"sal/{d}/{i}"] for i in idx) / len(idx)))
    return out


def _differences(tab: MeanTable, S_of: Mapping[str, int]) -> dict[str, Any]:
    """{estimate, lo, hi, p} of every paired difference whose vectors the analysis has."""
    diffs: dict[str, Any] = {}
    for name, fn in _difference_formulas(S_of):
        try:
            e, b = tab.both(fn)
        except KeyError:
            continue
        diffs[name] = interval_doc(e, np.asarray(b), with_p=True)
    return diffs


def _sensitivity_base_K(results: Mapping[str, Any], S: int) -> int | None:
    for row in results.get("sensitivity") or []:
        if row.get("T") == S and row.get("WKS_delta") == 0 and row.get("HKS_delta") in (0, None):
            return int(row["K"])
    return None


def _sensitivity(tab: MeanTable, per_query: Mapping[str, np.ndarray], results: Mapping[str, Any],
                 S_of: Mapping[str, int]) -> tuple[list[dict[str, Any]], Sensitivity | None]:
    """Intervals of the Table 1 deltas against the analysis' own descriptors (one row per (K, T) cell), and the
    grid with its base cell (None when the results have none)."""
    S_main = S_of.get(PRIMARY) or next(iter(S_of.values()), None)
    base_K = _sensitivity_base_K(results, S_main) if S_main else None
    sens_keys = [k for k in per_query if k.startswith("sensitivity/")]
    grid = sorted({(int(k.split("/")[2][1:]), int(k.split("/")[3][1:])) for k in sens_keys})
    rows = []
    for K, T in grid:
        row: dict[str, Any] = {"K": K, "T": T}
        for kind in DESCRIPTORS:
            key = f"sensitivity/{kind}/K{K}/T{T}"
            if key in tab and ap(kind) in tab:
                row[kind] = interval_doc(*tab.both(lambda m, key=key, kind=kind: m[key] - m[ap(kind)]))
        rows.append(row)
    grid_of = Sensitivity(base_K, S_main, grid) if base_K is not None and S_main else None
    return rows, grid_of


# ---- overlap: class resampling ----------------------------------------------------------------------------------
class _WeightedRanks:
    """Average ranks (1-based, ties averaged) each value would get in the multiset where value k appears
    weights[k] times -- the ranks scipy.stats.rankdata gives the expanded list, without expanding it. The sort
    is done once; each weighting costs one bincount and one cumsum."""

    def __init__(self, values: np.ndarray):
        uniq, self.inverse = np.unique(values, return_inverse=True)
        self.n = uniq.size

    def __call__(self, weights: np.ndarray) -> np.ndarray:
        counts = np.bincount(self.inverse, weights=weights, minlength=self.n)
        below = np.cumsum(counts) - counts
        return (below + (counts + 1) / 2)[self.inverse]


def _weighted_pearson(x: np.ndarray, y: np.ndarray, w: np.ndarray) -> float:
    """Pearson r of the multiset where (x_k, y_k) appears w_k times (raw moments: six dot products)."""
    total = w.sum()
    wx = w * x
    sx, xx, xy = wx.sum(), float(wx @ x), float(wx @ y)
    del wx  # (three P-long temporaries at a time, not four: P = 3.1 M class pairs at 2,500 classes)
    wy = w * y
    sy, yy = wy.sum(), float(wy @ y)
    cov = xy - sx * sy / total
    vx, vy = xx - sx * sx / total, yy - sy * sy / total
    den = math.sqrt(vx * vy) if vx > 0 and vy > 0 else 0.0
    return cov / den if den > 0 else float("nan")


OVERLAP_PAIR_REPLICATES = 1e8  # work bound of the class resampling: n_boot is lowered to keep P * n_boot below it


def _listed_pairs(results: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """(a, b, distance, confusion, C) from the document's ``overlap.pairs`` (class index: sorted class names)."""
    overlap = results.get("overlap") or {}
    pairs = overlap.get("pairs") or []
    if overlap.get("pairs_listed", len(pairs)) < overlap.get("pairs_total", len(pairs)):
        raise AnalysisError("overlap.pairs lists a subset of the class pairs: the confidence of the overlap needs "
                            "all of them (pass the pair arrays)")
    names = sorted({p["a"] for p in pairs} | {p["b"] for p in pairs})
    index = {n: k for k, n in enumerate(names)}
    a = np.array([index[p["a"]] for p in pairs])
    b = np.array([index[p["b"]] for p in pairs])
    dist = np.array([float(p["distance"]) for p in pairs])
    conf = np.array([float(p["confusion"]) for p in pairs])
    return a, b, dist, conf, len(names)


def _overlap_intervals(results: Mapping[str, Any], rng: np.random.Generator, n_boot: int, pairs: Any = None,
                       n_classes: int = 0) -> dict[str, Any]:
    """Spearman / Pearson of (-distance, confusion) and the closest/farthest-quartile confusion ratio, with
    intervals from resampling classes (all pairs of distinct drawn classes).

    A draw of C classes in which class a appears c_a times holds the pair (a, b) exactly c_a c_b times, so every
    replicate is a weighting of the original P pairs (weights c_a c_b): O(P) per replicate instead of building
    the drawn pairs, with the same statistics as the expanded list (ties averaged in the ranks). ``pairs``: the
    :class:`service.analysis.overlap.PairArrays` of all C = ``n_classes`` classes (codes = sorted class names),
    else they are read from the document's ``overlap.pairs`` (which must list every pair). With very many
    classes (P n_boot > 1e8, e.g. 1,000 classes) the class resampling uses max(200, 1e8 / P) replicates (stated
    as ``n_boot`` of the section); the draws are taken from the stream all the same."""
    if pairs is None:
        a, b, dist, conf, C = _listed_pairs(results)
    else:
        a, b, dist, conf, C = pairs.a, pairs.b, pairs.distance, pairs.confusion, int(n_classes)
    if C < 3:
        return {}
    ok = np.isfinite(dist) & np.isfinite(conf) & (a != b)
    if not ok.all():  # (no copy of P-long arrays when every pair is usable, as the suite's always are)
        a, b, dist, conf = a[ok], b[ok], dist[ok], conf[ok]
    del ok
    by_distance = np.argsort(dist, kind="stable")
    a, b, dist, conf = a[by_distance], b[by_distance], dist[by_distance], conf[by_distance]  # closest first
    del by_distance
    x = -dist
    rank_y = _WeightedRanks(conf)
    if np.all(np.diff(dist) > 0):  # no tied distances: x = -dist is strictly decreasing, its ranks need no sort
        def rank_x(w: np.ndarray) -> np.ndarray:
            return w.sum() - np.cumsum(w) + (w + 1) / 2
    else:
        rank_x = _WeightedRanks(x)

    def stats_of(w: np.ndarray) -> tuple[float, float, float]:
        total = int(round(w.sum()))
        if total < 3:  # (one distinct pair: correlations undefined below, the ratio is 1)
            return np.nan, np.nan, np.nan
        spearman = _weighted_pearson(rank_x(w), rank_y(w), w)
        pearson = _weighted_pearson(x, conf, w)
        quarter = max(1, total // 4)
        cum = np.cumsum(w)
        near = np.clip(quarter - (cum - w), 0, w)  # how many copies of each pair fall in the closest quarter
        far = np.clip(quarter - (total - cum), 0, w)  # ... in the farthest quarter
        top, bottom = float(near @ conf) / quarter, float(far @ conf) / quarter
        ratio = top / bottom if bottom > 0 else (np.inf if top > 0 else np.nan)
        return spearman, pearson, ratio

    est = stats_of(np.ones(a.size))
    draws = rng.integers(0, C, size=(n_boot, C))
    used = int(min(n_boot, max(200, OVERLAP_PAIR_REPLICATES // max(1, a.size))))
    boot = np.empty((used, 3))
    for k, draw in enumerate(draws[:used]):
        c = np.bincount(draw, minlength=C).astype(np.float64)
        boot[k] = stats_of(c[a] * c[b])
    out = {"n_classes": C, "n_pairs": int(a.size), "n_boot": used, "unit": "classes"}
    for k, key in enumerate(("spearman", "pearson")):
        out[key] = interval_doc(est[k], boot[:, k])
    # replicates can be infinite (no confusion among the farthest pairs): order statistics, no interpolation
    lo, hi = percentile_interval(boot[:, 2], method="inverted_cdf")
    out["quartile_ratio"] = {"estimate": _ratio(est[2]), "lo": _ratio(lo), "hi": _ratio(hi)}
    return out


def _ratio(x: float) -> float | str | None:
    x = float(x)
    if math.isnan(x):
        return None
    return "inf" if math.isinf(x) else x

