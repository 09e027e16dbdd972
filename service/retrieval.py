"""Leave-one-out retrieval over global descriptors: distances, ranking, AP/mAP, P@5, Top-1 and PR curves.

Ranking rule (binding for the whole project): gallery items are ordered by ascending squared distance, ties
broken by ascending index (a stable ranking). The query itself and items outside the gallery are never
retrieved. A query with no relevant item (same label) in its gallery has AP = NaN and is left out of every mean.

How ranking is done (:func:`block_metrics`, :func:`evaluate`): a relevant item's rank is 1 + the number of
retrievable items ordered before it, so no row is sorted. A compiled kernel (``service/_ranking_kernel.py``,
numba) makes one branch-free pass per distance row: it flags the items not farther than the row's last relevant
item (typically a fifth of a row; everything after it cannot change AP, P@k, Top-1 or the PR curve), then places
each flagged item among the ~20 sorted relevant distances (a vectorised count) and reads every rank from the
resulting histogram. The order is exact: (float64 distance, column index), no tie tolerance.

What :func:`evaluate` ranks: the direct squared distances ``sum_k (x_k - y_k)^2``, summed in order in float64.
They are a function of the two rows alone, so identical rows are exact ties (broken by index, as the rule says);
the BLAS form ``|x|^2 + |y|^2 - 2 x.y`` (:func:`squared_distances`) is not: OpenBLAS computes the product of a
pair differently depending on where it falls in the tiling, so twin rows can differ in the last bit. They are
never formed for a whole row: a float32 BLAS product with a proven error bound (:func:`_prefilter_bound`) decides
every comparison except those within the bound of a relevant item's distance, and only those few (29 per row
on average at N = 20,000, 19 of them the relevant items themselves) get their exact distance. Hence the floor of a
leave-one-out ranking: one float32 product of N^2 x D multiply-adds plus one read of it.

The key-packing primitives of :mod:`service.ranking_keys` (:func:`pack_keys`, :func:`rank_rows`, ...) are
re-exported here for their callers.

Shapes: descriptors X (N, D) with D = 2T for a single kind (scale i owns dimensions i and T + i); labels (N,);
distances (Q, N) for Q queries (rows) against N gallery columns.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from service.floats import finite_or_none
from service.ranking_keys import (  # noqa: F401  (re-exported: the engine and the tests import them from here)
    PAD_KEY,
    SortedRanking,
    average_precision,
    index_bits,
    pack_keys,
    rank_relevant,
    rank_rows,
    relevant_index,
    sort_tags,
)

DEFAULT_RECALL_LEVELS = np.linspace(0.0, 1.0, 11)  # the standard 11-point interpolated PR grid
_PRODUCT_ROWS = 64  # query rows per distance product inside evaluate (see there)
_PREFILTER_DTYPE = np.float32  # precision of evaluate's pre-filtering product (float64 works too, measured slower)


# ---------------------------------------------------------------------------------------------------------------
# Input checks


def _descriptors(X: Any, name: str = "X") -> np.ndarray:
    arr = np.asarray(X, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(f"{name} must be a non-empty (N, D) matrix of descriptors, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return arr


def _scale_weights(weights: Any, dims: int) -> np.ndarray:
    """(T,) non-negative per-scale weights -> (2T,) per-dimension weights (scale i owns dims i and T + i)."""
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim != 1 or 2 * w.shape[0] != dims:
        raise ValueError(
            f"weights must hold one value per scale: {dims // 2} for {dims}-dimensional descriptors, got shape "
            f"{w.shape} (weights apply to single-kind HKS or WKS descriptors only)"
        )
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValueError("weights must be finite and non-negative")
    return np.concatenate([w, w])


def label_codes(labels: Any) -> tuple[np.ndarray, np.ndarray]:
    """Labels (N,) of any hashable kind -> (codes (N,) int64, classes (C,)) with ``classes[codes] == labels``."""
    arr = np.asarray(labels)
    if arr.ndim != 1 or arr.shape[0] == 0:
        raise ValueError(f"labels must be a non-empty 1-D sequence, got shape {arr.shape}")
    classes, codes = np.unique(arr, return_inverse=True)
    return codes.astype(np.int64), classes


def _mask(mask: Any, n: int, name: str) -> np.ndarray:
    if mask is None:
        return np.ones(n, dtype=bool)
    m = np.asarray(mask)
    if m.dtype != bool or m.shape != (n,):
        raise ValueError(f"{name} must be a boolean array of shape ({n},), got {m.dtype} {m.shape}")
    return m


# ---------------------------------------------------------------------------------------------------------------
# Distances


def squared_distances(X: Any, Y: Any = None, weights: Any = None) -> np.ndarray:
    """Squared Euclidean distances (N, M) between rows of X (N, D) and Y (M, D) (Y defaults to X).

    With ``weights`` (T,) for D = 2T: d_w(x, y) = sum_i w_i [(x_i - y_i)^2 + (x_{T+i} - y_{T+i})^2].
    Computed as |x|^2 + |y|^2 - 2 x.y (one BLAS product, clipped at 0). Identical rows give equal distances only
    up to the last bit (BLAS products depend on the tiling): :func:`evaluate` ranks the direct form instead.
    """
    A = _descriptors(X, "X")
    B = A if Y is None else _descriptors(Y, "Y")
    if B.shape[1] != A.shape[1]:
        raise ValueError(f"X and Y must have the same number of columns, got {A.shape[1]} and {B.shape[1]}")
    if weights is not None:
        root = np.sqrt(_scale_weights(weights, A.shape[1]))  # d_w is the plain distance of sqrt(w)-scaled rows
        A = A * root
        B = A if Y is None else B * root
    sq_a = np.einsum("ij,ij->i", A, A)
    sq_b = sq_a if B is A else np.einsum("ij,ij->i", B, B)
    D = A @ B.T
    D *= -2.0
    D += sq_a[:, None]
    D += sq_b[None, :]
    np.maximum(D, 0.0, out=D)
    return D


# ---------------------------------------------------------------------------------------------------------------
# Relevance


def relevant_counts(codes: np.ndarray, rows: np.ndarray, gallery: np.ndarray) -> np.ndarray:
    """Number of relevant gallery items (same code, not the query itself) of each query row: (Q,) int64."""
    per_class = np.bincount(codes[gallery], minlength=int(codes.max()) + 1)
    return per_class[codes[rows]] - gallery[rows].astype(np.int64)


# ---------------------------------------------------------------------------------------------------------------
# Leave-one-out evaluation


@dataclass
class RetrievalResult:
    """Leave-one-out retrieval figures. Per-query arrays are (N,), NaN for shapes that were not scored queries."""

    mAP: float
    p_at_5: float
    top1: float
    ap: np.ndarray
    p5: np.ndarray = field(repr=False)
    top1_hits: np.ndarray = field(repr=False)
    n_queries: int = 0
    n_without_relevant: int = 0
    recall: np.ndarray = field(default_factory=lambda: DEFAULT_RECALL_LEVELS.copy(), repr=False)
    precision: np.ndarray = field(default_factory=lambda: np.full(11, np.nan), repr=False)

    def metrics(self) -> dict[str, float | None]:
        """The results.json triple {"mAP", "P@5", "Top-1"} (None when no query could be scored)."""
        return {"mAP": finite_or_none(self.mAP), "P@5": finite_or_none(self.p_at_5), "Top-1": finite_or_none(self.top1)}

    def per_class(self, labels: Any) -> dict[str, float | None]:
        """Mean AP of the scored queries of each class (None when none was scored)."""
        return per_class_map(self.ap, labels)


def _nanmean(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else float("nan")


def per_class_map(ap: np.ndarray, labels: Any) -> dict[str, float | None]:
    """Mean of the finite AP values (N,) of each class, classes in sorted order."""
    codes, classes = label_codes(labels)
    ok = np.isfinite(ap)
    sums = np.bincount(codes[ok], weights=ap[ok], minlength=classes.shape[0])
    counts = np.bincount(codes[ok], minlength=classes.shape[0])
    return {str(c): (float(s / n) if n else None) for c, s, n in zip(classes, sums, counts, strict=False)}


@dataclass
class BlockMetrics:
    """Per-query figures of a block of queries (shape ``lead + (Q,)``); NaN where a query has no relevant item.

    ``pr`` (``lead + (Q, L)``) is the interpolated precision at the recall levels, or None when not asked for.
    """

    ap: np.ndarray
    p5: np.ndarray
    top1: np.ndarray
    pr: np.ndarray | None = None


def block_metrics(
    distances: Any,
    codes: np.ndarray,
    rows: Any,
    *,
    gallery: Any = None,
    columns: Any = None,
    recall_levels: Any = None,
    non_negative: bool = False,
) -> BlockMetrics:
    """AP, P@5, Top-1 (and optionally interpolated PR) of the query ``rows`` from their distance rows.

    ``distances`` (..., Q, C) float64: for each of the Q queries ``rows`` (Q,) int, its distance to the C gallery
    ``columns`` (C,) int (default all N shapes, C = N); a leading stack (..., ) ranks several variants of the same
    queries at once. ``codes`` (N,) int class codes of all shapes; ``gallery`` (N,) bool (default all) marks the
    retrievable shapes; the query itself is never retrieved. Ties are broken by column index (the project's
    ranking rule, exact in float64); negative rounding residue ranks as 0 (``non_negative`` is accepted for
    compatibility: the compiled kernel clamps at no cost), NaN as +inf. P@5 uses k = min(5, gallery size).
    Relevant items are the gallery columns of the query's class: ``columns`` should hold the whole gallery.
    """
    del non_negative  # clamping only happens on the rare items nearer than a row's last relevant one
    D = np.asarray(distances, dtype=np.float64)
    codes = np.asarray(codes)
    n = codes.shape[0]
    rows = np.asarray(rows, dtype=np.int64).reshape(-1)
    q = rows.shape[0]
    gallery = np.ones(n, dtype=bool) if gallery is None else _mask(gallery, n, "gallery")
    cols = None if columns is None else np.asarray(columns, dtype=np.int64).reshape(-1)
    width = n if cols is None else cols.shape[0]
    if D.ndim < 2 or D.shape[-2:] != (q, width):
        raise ValueError(f"distances must be (..., {q}, {width}) for {q} queries, got shape {D.shape}")
    lead = D.shape[:-2]
    stack = int(np.prod(lead)) if lead else 1
    levels = None if recall_levels is None else np.asarray(recall_levels, dtype=np.float64)
    index = _BlockIndex(codes, gallery, cols)
    k5 = min(5, max(1, int(gallery.sum())))
    ap, p5, hit1, pr = index.metrics(np.ascontiguousarray(D.reshape(stack * q, width)), rows, k5, levels)
    shape = lead + (q,)
    return BlockMetrics(ap.reshape(shape), p5.reshape(shape), hit1.reshape(shape),
                        None if pr is None else pr.reshape(shape + (levels.shape[0],)))


class _BlockIndex:
    """Where the relevant items of any query are among the C columns: the retrievable positions grouped by class
    (built once per gallery, O(C log C)), plus the column indices that break ties."""

    def __init__(self, codes: np.ndarray, gallery: np.ndarray, cols: np.ndarray | None) -> None:
        n = codes.shape[0]
        self.codes = codes.astype(np.int64, copy=False)
        self.cols = np.arange(n, dtype=np.int64) if cols is None else cols
        self.identity = cols is None
        self.retrievable = np.ascontiguousarray(gallery[self.cols])
        pos = np.flatnonzero(self.retrievable)
        pos_codes = self.codes[self.cols[pos]]
        self.rel_list = pos[np.argsort(pos_codes, kind="stable")].astype(np.int64)
        counts = np.bincount(pos_codes, minlength=int(self.codes.max()) + 1)
        self.class_len = counts.astype(np.int64)
        self.class_start = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        self._order = None if self.identity else np.argsort(self.cols, kind="stable")

    def own(self, rows: np.ndarray) -> np.ndarray:
        """Position (Q,) of each query's own column, -1 where it is not a column."""
        if self.identity:
            return rows.astype(np.int64)
        if self.cols.shape[0] == 0:
            return np.full(rows.shape[0], -1, dtype=np.int64)
        sorted_cols = self.cols[self._order]
        at = np.minimum(np.searchsorted(sorted_cols, rows), self.cols.shape[0] - 1)
        return np.where(sorted_cols[at] == rows, self._order[at], -1).astype(np.int64)

    def metrics(self, values: np.ndarray, rows: np.ndarray, k5: int, levels: np.ndarray | None, *,
                exact: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None):
        """(ap, p5, top1, pr) of the rows of ``values``: distances (V * Q, C) ranked as given, or with ``exact`` =
        (X (Q, K), Y (C, K), |x|^2 (Q,), |y|^2 (C,), bound (Q,)) products x.y (Q, C) that only pre-filter the
        ranking by the direct distances of X and Y rows (mode 1 of :mod:`service._ranking_kernel`)."""
        from service._ranking_kernel import rank_block  # numba compiles (or loads its cache) on first use

        q = rows.shape[0]
        m = values.shape[0] if exact is None else q
        q_codes = self.codes[rows]
        lv = np.zeros(0) if levels is None else np.ascontiguousarray(levels, dtype=np.float64)
        ap, p5, hit1 = np.empty(m), np.empty(m), np.empty(m)
        pr = np.empty((m, lv.shape[0]))
        if exact is None:
            dummy = np.zeros(1)
            rows_x = cols_y = np.zeros((1, 1))
            sqa = sqb = bound = dummy
        else:
            rows_x, cols_y, sqa, sqb, bound = exact
        rank_block(values, 0 if exact is None else 1, rows_x, cols_y, sqa, sqb, bound, q, self.cols,
                   self.retrievable, self.own(rows), self.rel_list, self.class_start[q_codes],
                   self.class_len[q_codes], k5, lv, ap, p5, hit1, pr)
        return ap, p5, hit1, (None if levels is None else pr)


def _gamma(n: int, u: float) -> float:
    """Higham's gamma_n = n u / (1 - n u): bound on the relative error of n floating-point operations."""
    return n * u / (1.0 - n * u)


def _prefilter_bound(sq_rows: np.ndarray, sq_cols_max: float, dims: int, dtype: type, max_abs: float
                     ) -> np.ndarray:
    """Proven bound (Q,) on |a - e| for every column of each query row, where e = sum_k (x_k - y_k)^2 (float64,
    in order) and a = (-2 p + |x|^2) + |y|^2 (float64) with p the BLAS product x.y in ``dtype``.

    Standard bounds (Higham, ch. 3), for any summation order of the BLAS, with S = |x|^2 + |y|^2 >= 2 |x.y|:
    p in precision u from inputs rounded to it: |p - x.y| <= alpha |x||y|, alpha = gamma_K (1+u)^2 + 2u + u^2
    (no input rounding in float64); the float64 norms: beta = gamma_K(u64); the two float64 additions forming a:
    5 u64 (1 + alpha + beta) S; so |a - d| <= (alpha + beta + 5 u64 (1 + alpha + beta)) S for d the exact
    distance. The direct sum of K non-negative terms each with 3 roundings: |e - d| <= gamma_{K+3}(u64) d, d <= 2S.
    Plus an absolute term for underflow (gradual or flushed) in either. Doubled: that also covers the rounding of
    the comparisons a +- bound in the kernel.
    """
    u64 = 2.0 ** -53
    if dtype is np.float32:
        u, tiny = 2.0 ** -24, 2.0 ** -126
        alpha = _gamma(dims, u) * (1 + u) ** 2 + 2 * u + u * u
    else:
        u, tiny = u64, 2.0 ** -1022
        alpha = _gamma(dims, u)
    beta = _gamma(dims, u64)
    rel = alpha + beta + 5 * u64 * (1 + alpha + beta) + 2 * _gamma(dims + 3, u64)
    S = (sq_rows + sq_cols_max) * (1 + 4 * beta)  # the computed norms are within beta of the true ones
    return 2.0 * (rel * S + 8 * dims * tiny * (max_abs + 1.0) ** 2)


def evaluate(
    X: Any,
    labels: Any,
    weights: Any = None,
    *,
    query_mask: Any = None,
    gallery_mask: Any = None,
    block_size: int = 256,
    recall_levels: Any = None,
) -> RetrievalResult:
    """Leave-one-out retrieval of descriptors X (N, D) with ``labels`` (N,).

    Each query (``query_mask``, default all) ranks the gallery (``gallery_mask``, default all) minus itself by
    squared (optionally per-scale ``weights`` (T,)) distance, the direct form sum_k (x_k - y_k)^2 of the
    sqrt(w)-scaled rows (module docstring), ties by index. Queries are processed ``block_size`` rows at a time
    (the PR curve is summed per block), with products of at most 64 x N float32 values at once. The PR curve is the mean
    over scored queries of the interpolated precision at ``recall_levels`` (default the 11-point grid 0, 0.1, ..., 1).
    """
    A = _descriptors(X)
    n = A.shape[0]
    codes, _ = label_codes(labels)
    if codes.shape[0] != n:
        raise ValueError(f"{n} descriptors but {codes.shape[0]} labels")
    if not isinstance(block_size, (int, np.integer)) or block_size < 1:
        raise ValueError(f"block_size must be a positive integer, got {block_size!r}")
    queries = np.flatnonzero(_mask(query_mask, n, "query_mask"))
    gallery = _mask(gallery_mask, n, "gallery_mask")
    levels = DEFAULT_RECALL_LEVELS if recall_levels is None else np.asarray(recall_levels, dtype=np.float64)
    if levels.ndim != 1 or levels.size == 0 or np.any((levels < 0) | (levels > 1)):
        raise ValueError("recall_levels must be a non-empty 1-D array of values in [0, 1]")
    if weights is not None:
        A = A * np.sqrt(_scale_weights(weights, A.shape[1]))

    ap = np.full(n, np.nan)
    p5 = np.full(n, np.nan)
    hit1 = np.full(n, np.nan)
    pr_sum = np.zeros(levels.shape[0])
    gallery_idx = np.flatnonzero(gallery)
    G = A[gallery_idx]
    # Ranked: the direct distances sum_k (x_k - y_k)^2 (identical rows give identical distances, so ties go by
    # index as the rule says). Computed: one BLAS product per block, in float32 when the values allow it (half
    # the time of float64), which with a proven error bound settles every comparison but those within the bound
    # of a relevant item's distance; the kernel computes the exact distance for those few (module docstring of
    # service/_ranking_kernel.py).
    max_abs = float(np.abs(A).max())
    # float32 products cannot overflow below 2**60, and above 2**-40 their underflow term (2**-126) stays far below
    # the distances (tinier values would make every item undecided: correct, but slow).
    dtype = _PREFILTER_DTYPE if 2.0 ** -40 <= max_abs <= 2.0 ** 60 else np.float64
    G_low = G.astype(dtype)
    sq_g = np.einsum("ij,ij->i", G, G)
    sq_g_max = float(sq_g.max()) if sq_g.size else 0.0
    index = _BlockIndex(codes, gallery, gallery_idx)
    k5 = min(5, max(1, int(gallery.sum())))
    for start in range(0, queries.shape[0], block_size):
        rows = queries[start:start + block_size]
        block_pr = np.empty((rows.shape[0], levels.shape[0]))
        # The product of at most _PRODUCT_ROWS rows at a time (5 MB at N = 20,000 in float32): the kernel then
        # reads it from cache rather than memory (see bench/README.md, "Ranking kernel").
        for sub in range(0, rows.shape[0], _PRODUCT_ROWS):
            part = rows[sub:sub + _PRODUCT_ROWS]
            Q = A[part]
            sq_q = np.einsum("ij,ij->i", Q, Q)
            bound = _prefilter_bound(sq_q, sq_g_max, A.shape[1], dtype, max_abs)
            r = index.metrics(Q.astype(dtype) @ G_low.T, part, k5, levels, exact=(Q, G, sq_q, sq_g, bound))
            ap[part], p5[part], hit1[part], block_pr[sub:sub + part.shape[0]] = r
        pr_sum += np.nansum(block_pr, axis=0)  # summed per block_size rows, as block_metrics' callers do
    n_scored = int(np.isfinite(ap[queries]).sum())
    n_without = int(queries.shape[0] - n_scored)
    precision = pr_sum / n_scored if n_scored else np.full(levels.shape[0], np.nan)
    return RetrievalResult(
        mAP=_nanmean(ap), p_at_5=_nanmean(p5), top1=_nanmean(hit1), ap=ap, p5=p5, top1_hits=hit1,
        n_queries=int(queries.shape[0]), n_without_relevant=n_without, recall=levels.copy(), precision=precision,
    )


def warm_up() -> None:
    """Load (or compile, once per machine) the compiled ranking kernel now: ~1 s on the first ranking of a fresh
    process otherwise (numba's start-up plus its cache). Worker processes call it before forking their children,
    which then inherit the loaded kernel."""
    rng = np.random.default_rng(0)
    X = rng.random((16, 4))
    codes = np.arange(16) % 4
    evaluate(X, codes)  # the float32 pre-filter specialisation
    block_metrics(squared_distances(X), codes, np.arange(16))  # the float64 one


def pr_curve(X: Any, labels: Any, weights: Any = None, *, recall_levels: Any = None, **masks: Any
             ) -> tuple[np.ndarray, np.ndarray]:
    """Interpolated precision-recall curve (recall (L,), precision (L,)) of leave-one-out retrieval.

    Precision at recall r = max precision at any rank whose recall >= r, averaged over scored queries; default
    grid: the standard 11 points 0, 0.1, ..., 1. Non-increasing in recall by construction.
    """
    res = evaluate(X, labels, weights, recall_levels=recall_levels, **masks)
    return res.recall, res.precision
