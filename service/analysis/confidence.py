"""Bootstrap confidence for every number the claims rest on: the ``confidence`` section of results.json.

Resampling unit (defined once, here): the *queries*, drawn with replacement *within their class* (every class
keeps its number of queries); the gallery stays the whole collection, so the per-query vectors of the analysis
(``per_query``, see notes/per_query.md) are reused and nothing is re-ranked. Replicate b of a mean over queries
is ``sum_x W[b, x] v(x) / sum_x W[b, x] [v(x) scored]`` with W (n_boot, N) the multinomial counts of the
resample, so every resampled mean of every vector is one GEMM ``W @ V.T`` (plus one for the scored indicator of
each distinct NaN pattern). W is drawn once per analysis and reused for every vector and every class mean.

Class pairs (the overlap correlations and the confusion quartile ratio) are not independent (pairs share
classes): they are resampled by drawing *classes* with replacement and taking all pairs of distinct classes of
the draw.

Intervals are percentile 95% intervals. Paired differences carry a two-sided bootstrap p-value: the fraction of
replicates on the other side of zero from the estimate, doubled, floored at 1 / n_boot, capped at 1. Per-scale
significance of the saliency uses Holm's step-down over the S scales of each descriptor.

The random stream is ``numpy.random.default_rng([seed, 14])`` (distinct from the random-weight control, which
uses ``default_rng(seed)``): first the query counts class by class (codes ascending, one
``integers(0, n_c, size=(n_boot, n_c))`` draw each: member j of the draw is the class's j-th query in dataset
order), then the class draws of the overlap (``integers(0, C, size=(n_boot, C))``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
from scipy import stats

from service.analysis.groups import group_slices
from service.descriptors import KINDS
from service.errors import AnalysisError
from service.floats import finite_or_none

DEFAULT_N_BOOT = 1000
LEVEL = 0.95
ALPHA = 0.05  # Holm's family-wise level over the S scales
STREAM = 14  # second entropy word of the bootstrap's random stream
W_ROWS = 64  # replicates per float64 slice of the count matrix (W_ROWS x N x 8 bytes: 26 MB at N = 50,000)

# Claim-quantity constants (the rules in service/report/claims.py quote them).
SHORT_CLOSE_TO_FULL = 0.05  # "short dominates": short-only mAP >= full mAP - this
PRIMARY = "WKS"
WEIGHTED = "WKS saliency-weighted"
CONCAT = "HKS+WKS"
DESCRIPTORS = KINDS  # the paper's pair: the claims compare HKS with WKS
METRICS = ("AP", "P@5", "Top-1")
RESULT_METRIC = {"AP": "mAP", "P@5": "P@5", "Top-1": "Top-1"}


def bootstrap_rng(seed: int) -> np.random.Generator:
    """The bootstrap's random stream for an analysis seed."""
    return np.random.default_rng([int(seed), STREAM])


class Resampler:
    """Within-class query resampling as a count matrix W (n_boot, N), drawn once.

    ``codes`` (N,) int class codes. W holds the counts in the smallest unsigned type that holds the largest class
    (uint8 up to 255 members: n_boot N bytes, 50 MB at N = 50,000, n_boot = 1000); the products run on float64
    slices of :data:`W_ROWS` replicates (``W_ROWS`` x N x 8 bytes), never on a float64 copy of all of W.
    """

    def __init__(self, codes: np.ndarray, n_boot: int, rng: np.random.Generator):
        codes = np.asarray(codes)
        if codes.ndim != 1 or codes.size == 0:
            raise AnalysisError(f"codes must be a non-empty 1-D array, got shape {codes.shape}")
        if not isinstance(n_boot, (int, np.integer)) or n_boot < 10:
            raise AnalysisError(f"n_boot must be an integer >= 10, got {n_boot!r}")
        self.codes, self.n_boot, self.N = codes, int(n_boot), codes.size
        self.classes = np.unique(codes)
        self.members = [np.flatnonzero(codes == c) for c in self.classes]
        largest = max(m.size for m in self.members)
        W = np.zeros((self.n_boot, self.N), dtype=np.min_scalar_type(largest))
        rows = np.arange(self.n_boot)[:, None]
        for members in self.members:
            n_c = members.size
            draw = rng.integers(0, n_c, size=(self.n_boot, n_c))
            # counts of each member in each replicate (one bincount), into the class's columns of W
            flat = (rows * n_c + draw).ravel()
            W[:, members] = np.bincount(flat, minlength=self.n_boot * n_c).reshape(self.n_boot, n_c)
        self.W = W

    def _product(self, M: np.ndarray) -> np.ndarray:
        """W @ M (N, K) float64 -> (n_boot, K), on float64 slices of the replicates.

        Every slice has at least W_ROWS rows (the remainder joins the last one): BLAS then computes each output
        element in the same order as one product over all of W (a slice of a few rows may take another path)."""
        bounds = list(range(0, self.n_boot, W_ROWS))[: max(1, self.n_boot // W_ROWS)] + [self.n_boot]
        out = np.empty((self.n_boot, M.shape[1]))
        for lo, hi in zip(bounds[:-1], bounds[1:], strict=False):
            out[lo:hi] = self.W[lo:hi].astype(np.float64) @ M
        return out

    def means(self, V: np.ndarray, *, overwrite: bool = False) -> np.ndarray:
        """Resampled means over the scored (finite) queries of each row of V (M, N) -> (n_boot, M).

        NaN entries are unscored queries: they get weight 0 (indicator weights), so a replicate averages the
        scored queries it drew. A replicate that drew no scored query is NaN. ``overwrite``: V (float64) may be
        zeroed in place at its NaNs (no (M, N) copy)."""
        V = np.atleast_2d(np.asarray(V, dtype=np.float64))
        finite = np.isfinite(V)
        if overwrite:
            V[~finite] = 0.0
        else:
            V = np.where(finite, V, 0.0)
        num = self._product(V.T)  # (B, M)
        patterns, inverse = np.unique(finite, axis=0, return_inverse=True)  # few distinct NaN patterns
        den = self._product(patterns.T.astype(np.float64))[:, np.ravel(inverse)]
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)

    def class_means(self, V: np.ndarray, classes: np.ndarray) -> np.ndarray:
        """Resampled per-class means (n_boot, k, M) of the rows of V (M, N) for the class codes ``classes`` (k,)."""
        V = np.atleast_2d(np.asarray(V, dtype=np.float64))
        finite = np.isfinite(V)
        out = np.full((self.n_boot, len(classes), V.shape[0]), np.nan)
        index = {int(c): k for k, c in enumerate(self.classes)}
        for j, c in enumerate(classes):
            m = self.members[index[int(c)]]
            Wc = self.W[:, m].astype(np.float64)
            num = Wc @ np.where(finite[:, m], V[:, m], 0.0).T
            den = Wc @ finite[:, m].T.astype(np.float64)
            with np.errstate(invalid="ignore", divide="ignore"):
                out[:, j, :] = np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)
        return out


# ---- small statistics ---------------------------------------------------------------------------------------------
def percentile_interval(boot: np.ndarray, level: float = LEVEL, *, method: str = "linear") -> tuple[Any, Any]:
    """Percentile interval over axis 0 of replicates (B, ...) (NaN replicates ignored) -> (lo, hi)."""
    tail = 100 * (1 - level) / 2
    with np.errstate(invalid="ignore"):
        if np.all(np.isnan(boot)):
            shape = boot.shape[1:]
            return np.full(shape, np.nan), np.full(shape, np.nan)
        lo, hi = np.nanpercentile(boot, [tail, 100 - tail], axis=0, method=method)
    return lo, hi


def bootstrap_p(estimate: float, boot: np.ndarray) -> float | None:
    """Two-sided bootstrap p of ``estimate`` against 0: twice the fraction of replicates on the other side of zero
    (zero itself counts as the other side), floored at 1 / n_boot and capped at 1."""
    b = boot[np.isfinite(boot)]
    if not np.isfinite(estimate) or b.size == 0:
        return None
    if estimate == 0:
        return 1.0
    other = np.mean(b <= 0) if estimate > 0 else np.mean(b >= 0)
    return float(min(1.0, max(2.0 * other, 1.0 / b.size)))


def holm(p: np.ndarray, alpha: float = ALPHA) -> tuple[np.ndarray, np.ndarray]:
    """Holm's step-down: (rejected (S,) bool, adjusted p (S,)) for p-values (S,)."""
    p = np.asarray(p, dtype=float)
    S = p.size
    order = np.argsort(p, kind="stable")
    adjusted_sorted = np.minimum(1.0, np.maximum.accumulate((S - np.arange(S)) * p[order]))
    adjusted = np.empty(S)
    adjusted[order] = adjusted_sorted
    return adjusted <= alpha, adjusted


def _rank_rows(x: np.ndarray) -> np.ndarray:
    return stats.rankdata(x, axis=-1)


def row_pearson(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Pearson r of each row pair of x, y (..., n) -> (...); NaN where a row is constant."""
    xc = x - x.mean(axis=-1, keepdims=True)
    yc = y - y.mean(axis=-1, keepdims=True)
    den = np.sqrt((xc * xc).sum(axis=-1) * (yc * yc).sum(axis=-1))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, (xc * yc).sum(axis=-1) / np.where(den > 0, den, 1.0), np.nan)


def row_spearman(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Spearman rho (average ranks for ties) of each row pair (..., n) -> (...)."""
    return row_pearson(_rank_rows(x), _rank_rows(y))


def sign_changes(F: np.ndarray, tol: float = 1e-12) -> np.ndarray:
    """Sign changes along the last axis of F (..., S), entries with |F| <= tol skipped (they have no sign)."""
    s = np.where(np.abs(F) > tol, np.sign(F), 0.0)
    idx = np.where(s != 0, np.arange(s.shape[-1]), -1)
    last = np.maximum.accumulate(idx, axis=-1)  # index of the last signed entry at or before each position
    prev = np.concatenate([np.full(s.shape[:-1] + (1,), -1), last[..., :-1]], axis=-1)
    prev_sign = np.take_along_axis(s, np.maximum(prev, 0), axis=-1)
    change = (s != 0) & (prev >= 0) & (prev_sign != 0) & (prev_sign != s)
    return change.sum(axis=-1).astype(float)


def _interval_doc(estimate: Any, boot: np.ndarray, *, with_p: bool = False, method: str = "linear"
                  ) -> dict[str, Any]:
    lo, hi = percentile_interval(boot, method=method)
    out = {"estimate": finite_or_none(estimate), "lo": finite_or_none(lo), "hi": finite_or_none(hi)}
    if with_p:
        out["p"] = bootstrap_p(float(estimate), boot)
    return out


# ---- the section --------------------------------------------------------------------------------------------------
class _Table:
    """Named per-query vectors, their point means and resampled means, filled once."""

    def __init__(self) -> None:
        self.names: list[str] = []
        self.rows: list[np.ndarray] = []

    def add(self, name: str, v: np.ndarray) -> None:
        self.names.append(name)
        self.rows.append(np.asarray(v, dtype=np.float64))

    def run(self, rs: Resampler) -> None:
        V = np.stack(self.rows) if self.rows else np.empty((0, rs.N))
        self.rows = []  # (M, N) once, not twice, while the products run
        with np.errstate(invalid="ignore"), _quiet():
            self.est = dict(zip(self.names, np.nanmean(V, axis=1) if len(V) else [], strict=False))
        boot = rs.means(V, overwrite=True) if len(V) else np.empty((rs.n_boot, 0))
        self.boot = {n: boot[:, k] for k, n in enumerate(self.names)}

    def __contains__(self, name: str) -> bool:
        return name in self.names


class _quiet:
    """Silence numpy's 'mean of empty slice' warnings (all-NaN vectors give NaN, which we report as None)."""

    def __enter__(self):
        import warnings

        self._w = warnings.catch_warnings()
        self._w.__enter__()
        warnings.simplefilter("ignore", RuntimeWarning)

    def __exit__(self, *exc):
        self._w.__exit__(*exc)


def _sensitivity_base_K(results: Mapping[str, Any], S: int) -> int | None:
    for row in results.get("sensitivity") or []:
        if row.get("T") == S and row.get("WKS_delta") == 0 and row.get("HKS_delta") in (0, None):
            return int(row["K"])
    return None


def confidence_section(per_query: Mapping[str, np.ndarray], codes: np.ndarray, results: Mapping[str, Any], *,
                       n_boot: int = DEFAULT_N_BOOT, seed: int = 0, pairs: Any = None) -> dict[str, Any]:
    """The ``confidence`` section from the per-query vectors (notes/per_query.md), class codes (N,) and the
    results document (only its ``retrieval``/``saliency`` names, ``overlap.pairs`` and ``sensitivity`` rows).
    ``pairs``: the overlap's :class:`service.analysis.overlap.PairArrays` (every class pair; the suite passes
    them, so that the document may list a subset).

    Keys: ``retrieval.<name>.<metric>`` {lo, hi}; ``saliency.<desc>`` {lo [S], hi [S], p [S]};
    ``saliency_significance.<desc>`` (Holm over the S scales); ``differences.<name>`` {estimate, lo, hi, p};
    ``overlap`` {spearman, pearson, quartile_ratio} from class resampling; ``sensitivity`` intervals of every
    Table 1 delta; ``quantities.<claim id>`` {estimate, lo, hi} (the deciding quantity of each claim of
    :mod:`service.report.claims`); ``method`` (how it was resampled) and ``seconds``.
    """
    started = time.perf_counter()
    codes = np.asarray(codes)
    rng = bootstrap_rng(seed)
    rs = Resampler(codes, n_boot, rng)
    N = codes.size
    for key, v in per_query.items():
        if np.shape(v) != (N,):
            raise AnalysisError(f"per_query[{key!r}] has shape {np.shape(v)}, expected ({N},)")
    tab = _Table()
    retrieval_names = [n for n in (results.get("retrieval") or {}) if f"retrieval/{n}/AP" in per_query]
    for name in retrieval_names:
        for metric in METRICS:
            key = f"retrieval/{name}/{metric}"
            if key in per_query:
                tab.add(key, per_query[key])
    saliency_descs = [d for d in (results.get("saliency") or {})
                      if f"retrieval/{d}/AP" in per_query and f"masked/{d}/0" in per_query]
    S_of: dict[str, int] = {}
    for d in saliency_descs:
        S = len(results["saliency"][d])
        S_of[d] = S
        full = np.asarray(per_query[f"retrieval/{d}/AP"], dtype=float)
        for i in range(S):
            tab.add(f"sal/{d}/{i}", full - np.asarray(per_query[f"masked/{d}/{i}"], dtype=float))
    for key in per_query:
        if key.startswith("group/") or key in ("cross_fold", "held_out") or key.startswith("sensitivity/"):
            tab.add(key, per_query[key])
    random_keys = sorted((k for k in per_query if k.startswith("random/")), key=lambda k: int(k.split("/")[1]))
    if random_keys:
        with _quiet():
            tab.add("random_mean", np.nanmean(np.stack([per_query[k] for k in random_keys]), axis=0))

    # The hard-5 (and easy-5) classes: the lowest (highest) per-class mean AP of the primary, ties by code --
    # the suite's rule (ties by class name; codes are the sorted class names).
    primary_ap = per_query.get(f"retrieval/{PRIMARY}/AP")
    hard = osc_hard = easy = np.empty(0, dtype=int)
    class_map = None
    if primary_ap is not None:
        with _quiet():
            class_map = np.array([np.nanmean(primary_ap[m]) if np.any(np.isfinite(primary_ap[m])) else np.nan
                                  for m in rs.members])
        ok = np.flatnonzero(np.isfinite(class_map))
        order = ok[np.lexsort((ok, class_map[ok]))]
        hard = rs.classes[order[:5]]  # the suite's hard-5 (fewer if there are fewer classes)
        k = min(5, order.size // 2)  # hardest vs easiest for the fingerprint contrast: disjoint sets
        osc_hard, easy = rs.classes[order[:k]], rs.classes[order[::-1][:k]]
        in_hard = np.isin(codes, hard)
        for key in (f"retrieval/{WEIGHTED}/AP", f"retrieval/{PRIMARY}/AP", "cross_fold"):
            if key in per_query:
                tab.add(f"hard/{key}", np.where(in_hard, per_query[key], np.nan))
        if "random_mean" in tab:
            tab.add("hard/random_mean", np.where(in_hard, tab.rows[tab.names.index("random_mean")], np.nan))
    tab.run(rs)
    E, B = tab.est, tab.boot

    def both(fn: Callable[[Mapping[str, Any]], Any]) -> tuple[Any, Any]:
        """A derived quantity at the point estimate and on every replicate (the same formula on both)."""
        with np.errstate(invalid="ignore", divide="ignore"), _quiet():
            return fn(E), fn(B)

    out: dict[str, Any] = {"method": {
        "n_boot": rs.n_boot, "seed": int(seed), "level": LEVEL, "interval": "percentile",
        "unit": "queries resampled with replacement within their class (class sizes kept); gallery fixed",
        "overlap_unit": "classes resampled with replacement; all pairs of distinct drawn classes",
        "stream": f"numpy.random.default_rng([seed, {STREAM}])", "hard_classes": [int(c) for c in hard],
        "oscillation_hard_classes": [int(c) for c in osc_hard], "easy_classes": [int(c) for c in easy]}}

    # Retrieval intervals.
    retrieval: dict[str, Any] = {}
    for name in retrieval_names:
        retrieval[name] = {}
        for metric in METRICS:
            key = f"retrieval/{name}/{metric}"
            if key in tab:
                lo, hi = percentile_interval(B[key])
                retrieval[name][RESULT_METRIC[metric]] = {"lo": finite_or_none(lo), "hi": finite_or_none(hi)}
    out["retrieval"] = retrieval

    # Saliency intervals and Holm significance.
    saliency: dict[str, Any] = {}
    significance: dict[str, Any] = {}
    sal_est: dict[str, np.ndarray] = {}
    sal_boot: dict[str, np.ndarray] = {}
    for d in saliency_descs:
        S = S_of[d]
        est = np.array([E[f"sal/{d}/{i}"] for i in range(S)])
        boot = np.stack([B[f"sal/{d}/{i}"] for i in range(S)], axis=1)  # (B, S)
        sal_est[d], sal_boot[d] = est, boot
        lo, hi = percentile_interval(boot)
        p = np.array([bootstrap_p(float(est[i]), boot[:, i]) or 1.0 for i in range(S)])
        rejected, adjusted = holm(p)
        saliency[d] = {"lo": [finite_or_none(x) for x in lo], "hi": [finite_or_none(x) for x in hi], "p": p.tolist()}
        significance[d] = {"alpha": ALPHA, "correction": "holm", "n_scales": S,
                           "above": int(np.sum(rejected & (est > 0))), "below": int(np.sum(rejected & (est < 0))),
                           "p_holm": adjusted.tolist()}
    out["saliency"], out["saliency_significance"] = saliency, significance

    # Paired differences.
    diffs: dict[str, Any] = {}

    def diff(name: str, fn: Callable[[Mapping[str, Any]], Any]) -> None:
        try:
            e, b = both(fn)
        except KeyError:
            return
        diffs[name] = _interval_doc(e, np.asarray(b), with_p=True)

    A = lambda n: f"retrieval/{n}/AP"  # noqa: E731
    diff("WKS-HKS", lambda m: m[A("WKS")] - m[A("HKS")])
    diff("HKS+WKS-WKS", lambda m: m[A(CONCAT)] - m[A("WKS")])
    diff("weighted-unweighted", lambda m: m[A(WEIGHTED)] - m[A(PRIMARY)])
    diff("hard5_gain", lambda m: m[f"hard/{A(WEIGHTED)}"] - m[f"hard/{A(PRIMARY)}"])
    diff("crossfold-weighted", lambda m: m["cross_fold"] - m[A(WEIGHTED)])
    diff("crossfold-weighted hard5", lambda m: m["hard/cross_fold"] - m[f"hard/{A(WEIGHTED)}"])
    diff("random-unweighted", lambda m: m["random_mean"] - m[A(PRIMARY)])
    diff("random-weighted", lambda m: m["random_mean"] - m[A(WEIGHTED)])
    diff("weighted-short_only", lambda m: m[A(WEIGHTED)] - m[f"group/{PRIMARY}/short"])
    diff("held_out-unweighted", lambda m: m["held_out"] - m[A(PRIMARY)])
    for d in DESCRIPTORS:
        for g in ("short", "mid", "long"):
            diff(f"{d} {g}-full", lambda m, d=d, g=g: m[f"group/{d}/{g}"] - m[A(d)])
        diff(f"{d} short-mid", lambda m, d=d: m[f"group/{d}/short"] - m[f"group/{d}/mid"])
        diff(f"{d} short-long", lambda m, d=d: m[f"group/{d}/short"] - m[f"group/{d}/long"])
        diff(f"{d} mid-long", lambda m, d=d: m[f"group/{d}/mid"] - m[f"group/{d}/long"])
    for d in saliency_descs:
        sl = group_slices(S_of[d])
        for g in ("short", "mid", "long"):
            idx = range(S_of[d])[sl[g]]
            diff(f"{d} mean saliency {g}",
                 lambda m, d=d, idx=idx: sum(m[f"sal/{d}/{i}"] for i in idx) / len(idx))
    out["differences"] = diffs

    # Sensitivity deltas (Table 1) against the analysis' own descriptors.
    sens_rows, base_K, S_main = [], None, S_of.get(PRIMARY) or next(iter(S_of.values()), None)
    if S_main:
        base_K = _sensitivity_base_K(results, S_main)
    sens_keys = [k for k in per_query if k.startswith("sensitivity/")]
    grid = sorted({(int(k.split("/")[2][1:]), int(k.split("/")[3][1:])) for k in sens_keys})
    for K, T in grid:
        row: dict[str, Any] = {"K": K, "T": T}
        for kind in DESCRIPTORS:
            key = f"sensitivity/{kind}/K{K}/T{T}"
            if key in tab and A(kind) in tab:
                row[kind] = _interval_doc(*both(lambda m, key=key, kind=kind: m[key] - m[A(kind)]))
        sens_rows.append(row)
    out["sensitivity"] = sens_rows

    # Overlap correlations and quartile ratio from class resampling.
    t_overlap = time.perf_counter()
    out["overlap"] = _overlap_intervals(results, rng, rs.n_boot, pairs, rs.classes.size)
    out["seconds_overlap"] = time.perf_counter() - t_overlap

    # The deciding quantity of every claim.
    q: dict[str, Any] = {}

    def quantity(claim_id: str, fn: Callable[[Mapping[str, Any]], Any], **extra: Any) -> None:
        try:
            e, b = both(fn)
        except (KeyError, ValueError, IndexError):
            return
        q[claim_id] = {**_interval_doc(e, np.asarray(b, dtype=float)), **extra}

    def group_ok(d: str) -> Callable[[Mapping[str, Any]], Any]:
        return lambda m: np.minimum(np.minimum(m[f"group/{d}/short"] - m[f"group/{d}/mid"],
                                               m[f"group/{d}/short"] - m[f"group/{d}/long"]),
                                    m[f"group/{d}/short"] - m[A(d)] + SHORT_CLOSE_TO_FULL)

    quantity("short_scales_dominate", lambda m: np.minimum(group_ok("HKS")(m), group_ok("WKS")(m)))

    def long_ok(d: str) -> Callable[[Mapping[str, Any]], Any]:
        idx = range(S_of[d])[group_slices(S_of[d])["long"]]
        return lambda m: np.minimum(
            np.minimum(m[f"group/{d}/short"], m[f"group/{d}/mid"]) - m[f"group/{d}/long"],
            -sum(m[f"sal/{d}/{i}"] for i in idx) / len(idx))

    if all(d in S_of for d in DESCRIPTORS):
        quantity("long_scales_harmful", lambda m: np.minimum(long_ok("HKS")(m), long_ok("WKS")(m)))
    quantity("long_below_full", lambda m: np.minimum(m[A("HKS")] - m["group/HKS/long"],
                                                      m[A("WKS")] - m["group/WKS/long"]))
    quantity("wks_beats_hks", lambda m: m[A("WKS")] - m[A("HKS")])
    quantity("concatenation_does_not_help", lambda m: m[A(CONCAT)] - m[A("WKS")])
    quantity("weighting_helps_hard_classes", lambda m: m[f"hard/{A(WEIGHTED)}"] - m[f"hard/{A(PRIMARY)}"])
    quantity("random_weights_do_not_help", lambda m: m["random_mean"] - m[A(WEIGHTED)])
    quantity("cross_fold_matches", lambda m: m["cross_fold"] - m[A(WEIGHTED)])
    quantity("weighting_improves_overall", lambda m: m[A(WEIGHTED)] - m[A(PRIMARY)])
    quantity("weighted_beats_short_only", lambda m: m[A(WEIGHTED)] - m[f"group/{PRIMARY}/short"])
    quantity("random_below_unweighted", lambda m: m["random_mean"] - m[A(PRIMARY)])
    quantity("weighted_highest_map", lambda m: np.minimum(np.minimum(m[A(WEIGHTED)] - m[A("HKS")],
                                                                     m[A(WEIGHTED)] - m[A("WKS")]),
                                                          m[A(WEIGHTED)] - m[A(CONCAT)]))
    quantity("gain_larger_on_hard", lambda m: (m[f"hard/{A(WEIGHTED)}"] - m[f"hard/{A(PRIMARY)}"])
             - (m[A(WEIGHTED)] - m[A(PRIMARY)]))
    quantity("wks_short_beats_full", lambda m: m["group/WKS/short"] - m[A("WKS")])

    # Scale-curve shape claims (replicates of the whole saliency curves).
    if all(d in sal_est for d in DESCRIPTORS) and S_of["HKS"] == S_of["WKS"]:
        S = S_of["WKS"]
        sl = group_slices(S)
        e_rho = float(row_spearman(sal_est["HKS"], sal_est["WKS"]))
        b_rho = row_spearman(sal_boot["HKS"], sal_boot["WKS"])
        argmax_group = lambda s: np.digitize(np.argmax(s, axis=-1), [sl["mid"].start, sl["long"].start])  # noqa
        names = np.array(["short", "mid", "long"])
        e_groups = {d: str(names[int(argmax_group(sal_est[d]))]) for d in DESCRIPTORS}
        differ = float(np.mean(argmax_group(sal_boot["HKS"]) != argmax_group(sal_boot["WKS"])))
        q["distinct_hks_wks_patterns"] = {**_interval_doc(e_rho, b_rho), "argmax_group": e_groups,
                                          "argmax_groups_differ_fraction": differ}
    if "WKS" in sal_est:
        sl = group_slices(S_of["WKS"])

        def share(s: np.ndarray) -> np.ndarray:
            pos = np.maximum(s, 0.0)
            total = pos.sum(axis=-1)
            with np.errstate(invalid="ignore", divide="ignore"):
                return np.where(total > 0, pos[..., sl["short"]].sum(axis=-1) / np.where(total > 0, total, 1), np.nan)

        q["wks_low_energy"] = _interval_doc(float(share(sal_est["WKS"])), share(sal_boot["WKS"]))
    if "HKS" in sal_est:
        sl = group_slices(S_of["HKS"])
        f = lambda s: s[..., sl["short"]].mean(axis=-1) - s[..., sl["mid"]].mean(axis=-1)  # noqa: E731
        doc = _interval_doc(float(f(sal_est["HKS"])), f(sal_boot["HKS"]))
        q["hks_short_scales_strong"] = dict(doc)
        q["hks_relies_on_mid_range"] = dict(doc)  # the same quantity: the paper states both directions

    # Sensitivity claims.
    if base_K is not None and S_main:
        Ts = sorted(T for K, T in grid if K == base_K and T != S_main)

        def max_abs(kind: str) -> Callable[[Mapping[str, Any]], Any]:
            def fn(m):
                vals = [np.abs(m[f"sensitivity/{kind}/K{base_K}/T{T}"] - m[A(kind)]) for T in Ts]
                return np.max(np.stack(vals), axis=0) if vals else np.nan
            return fn

        if Ts:
            quantity("wks_more_sensitive_to_T", lambda m: max_abs("WKS")(m) - max_abs("HKS")(m), K=base_K, T=Ts)
            low, high = Ts[0], Ts[-1]
            if low < S_main:
                quantity("wks_degrades_low_T", lambda m: m[f"sensitivity/WKS/K{base_K}/T{low}"] - m[A("WKS")],
                         K=base_K, T=low)
            if high > S_main:
                quantity("wks_improves_high_T", lambda m: m[f"sensitivity/WKS/K{base_K}/T{high}"] - m[A("WKS")],
                         K=base_K, T=high)
        hks_keys = [(K, T) for K, T in grid if f"sensitivity/HKS/K{K}/T{T}" in tab]
        if hks_keys:
            quantity("hks_stable_under_K_T", lambda m: np.max(np.stack(
                [np.abs(m[f"sensitivity/HKS/K{K}/T{T}"] - m[A("HKS")]) for K, T in hks_keys]), axis=0))

    # Per-class claims (class means under the same W).
    if class_map is not None and A(WEIGHTED) in per_query:
        ok_classes = rs.classes[np.isfinite(class_map)]
        V = np.stack([per_query[A(WEIGHTED)], per_query[A(PRIMARY)]])
        cm = rs.class_means(V, ok_classes)  # (B, C, 2)
        with _quiet():
            e_cm = np.stack([[np.nanmean(v[codes == c]) for v in V] for c in ok_classes])  # (C, 2)
        gain_e, base_e = e_cm[:, 0] - e_cm[:, 1], e_cm[:, 1]
        gain_b, base_b = cm[:, :, 0] - cm[:, :, 1], cm[:, :, 1]
        if ok_classes.size >= 3:
            q["gain_concentrates_on_hard_classes"] = _interval_doc(float(row_spearman(gain_e, base_e)),
                                                                   row_spearman(gain_b, base_b))
    if easy.size and PRIMARY in sal_est:
        S = S_of[PRIMARY]
        Vs = np.stack([per_query[A(PRIMARY)] - per_query[f"masked/{PRIMARY}/{i}"] for i in range(S)])  # (S, N)
        chosen = np.concatenate([osc_hard, easy])
        fb = rs.class_means(Vs, chosen)  # (B, 2k, S)
        with _quiet():
            fe = np.stack([np.nanmean(Vs[:, codes == c], axis=1) for c in chosen])  # (2k, S)
        k = osc_hard.size

        def contrast(F: np.ndarray, stat: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
            v = stat(F)
            return v[..., :k].mean(axis=-1) - v[..., k:].mean(axis=-1)

        tv = lambda F: np.abs(np.diff(F, axis=-1)).sum(axis=-1)  # noqa: E731
        q["hard_classes_oscillate"] = {
            **_interval_doc(float(contrast(fe, sign_changes)), contrast(fb, sign_changes)),
            "total_variation": _interval_doc(float(contrast(fe, tv)), contrast(fb, tv)),
            "hard_sign_changes": sign_changes(fe[:k]).tolist(), "easy_sign_changes": sign_changes(fe[k:]).tolist()}

    # Overlap claims.
    ov = out["overlap"]
    for claim_id, key in (("similarity_predicts_confusion", "spearman"), ("similarity_pearson", "pearson"),
                          ("confusion_two_orders", "quartile_ratio")):
        if ov.get(key):
            q[claim_id] = dict(ov[key])
    out["quantities"] = q
    out["seconds"] = time.perf_counter() - started
    return out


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
        out[key] = _interval_doc(est[k], boot[:, k])
    # replicates can be infinite (no confusion among the farthest pairs): order statistics, no interpolation
    lo, hi = percentile_interval(boot[:, 2], method="inverted_cdf")
    out["quartile_ratio"] = {"estimate": _ratio(est[2]), "lo": _ratio(lo), "hi": _ratio(hi)}
    return out


def _ratio(x: float) -> float | str | None:
    x = float(x)
    if math.isnan(x):
        return None
    return "inf" if math.isinf(x) else x
