"""Compiled leave-one-out ranking kernel (numba): ranks of the relevant items of distance rows, one pass per row.

Private helper of :mod:`service.retrieval` (which documents the ranking rule). Why compiled: the rank of a
relevant item is the number of retrievable items ordered before it, so a row needs no sort at all, only one
pass that compares each distance with the row's last relevant one and, for the few that are not farther, finds
their place among the (about 20) sorted relevant items. In NumPy the same takes several full-row passes
(packing keys, selecting survivors, compacting, sorting them); here it is one read of the row.

Ordering: lexicographic on (distance, global column index) in exact float64, the project's rule with no tie
tolerance. Two modes:

* ``mode 0`` -- the caller's distances (M, C) float64 are the values ranked. Negative values (rounding residue
  of differences) rank as 0, NaN as +inf.
* ``mode 1`` (:func:`service.retrieval.evaluate`) -- the values ranked are the *direct* squared distances
  e(x, y) = sum_k (x_k - y_k)^2, summed in order k = 0..K-1 in float64: a function of the two rows alone, so
  identical rows give identical distances (a BLAS product does not: its result depends on where the pair sits
  in the product's tiling). They are never formed for a whole row. ``values`` (Q, C) holds the BLAS product
  x.y (float32 or float64) and a = (-2 x.y + |x|^2) + |y|^2 approximates e with a proven bound
  |a - e| <= bound[q] for every column (:func:`service.retrieval._prefilter_bound`). An item is then surely
  before a relevant item when a < e_rel - bound, surely after when a > e_rel + bound; only the items inside
  that band (the relevant items themselves and a few others per row) get their exact e computed, so the
  ranking is exactly the ranking by e while the pass itself only reads the product.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_INF = math.inf


@njit(cache=True, nogil=True, inline="always")
def _clean(d: float) -> float:
    if d != d:  # NaN
        return _INF
    if d < 0.0:  # also -0.0 -> 0.0 (equal anyway)
        return 0.0
    return d


@njit(cache=True, nogil=True, inline="always")
def _direct(rows_x, cols_y, q, p):
    """e(x_q, y_p) = sum_k (x_k - y_k)^2 in float64, in order k = 0..K-1 (no reassociation, no FMA)."""
    s = 0.0
    for k in range(rows_x.shape[1]):
        t = rows_x[q, k] - cols_y[p, k]
        s += t * t
    return s


@njit(cache=True, nogil=True, inline="always")
def _sorted_relevant(values, mode, rows_x, cols_y, m, q, o, cols, retrievable, rel_list, rel_start, rel_len, rd, rg):
    """Gather query q's relevant items' exact distances into rd[:n] with their column indices rg[:n], insertion-
    sorted by (distance, column index); returns n (the query's own column and non-retrievable ones skipped)."""
    n = 0
    s0 = rel_start[q]
    for t in range(rel_len[q]):
        p = rel_list[s0 + t]
        if p == o or not retrievable[p]:
            continue
        d = _direct(rows_x, cols_y, q, p) if mode == 1 else _clean(values[m, p])
        g = cols[p]
        i = n
        while i > 0 and (rd[i - 1] > d or (rd[i - 1] == d and rg[i - 1] > g)):
            rd[i] = rd[i - 1]
            rg[i] = rg[i - 1]
            i -= 1
        rd[i] = d
        rg[i] = g
        n += 1
    return n


@njit(cache=True, nogil=True, inline="always")
def _survivors(values, mode, m, q, o, sa, sqb, cut, retrievable, keep, pbuf, dbuf):
    """The one pass over the row, in branch-free loops (a branch per item would be mispredicted for every
    survivor): flag every retrievable item that may not be farther than ``cut`` (about a fifth of a row; NaN is
    flagged too and sorted out later), a vectorised loop; their positions into pbuf and values into dbuf.
    Returns their count."""
    C = keep.shape[0]
    if mode == 1:  # separate loops rather than a test inside one: each vectorises
        for p in range(C):
            keep[p] = retrievable[p] and not ((-2.0 * values[q, p] + sa) + sqb[p] > cut)
    else:
        for p in range(C):
            keep[p] = retrievable[p] and not (values[m, p] > cut)
    if o >= 0:
        keep[o] = False
    cnt = 0
    for p in range(C):
        pbuf[cnt] = p
        cnt += keep[p]
    if mode == 1:
        for s in range(cnt):
            dbuf[s] = (-2.0 * values[q, pbuf[s]] + sa) + sqb[pbuf[s]]
    else:
        for s in range(cnt):
            dbuf[s] = _clean(values[m, pbuf[s]])
    return cnt


@njit(cache=True, nogil=True, inline="always")
def _row_metrics(hist, prec, n, k5, levels, m, ap, p5, top1, pr):
    """AP, P@k5, Top-1 and the interpolated PR of row m from hist[k], the number of retrievable items ordered
    between relevant items k - 1 and k."""
    # rank of relevant item k (0-based) = 1 + number of retrievable items ordered before it.
    before = 0
    total = 0.0
    hits = 0
    for k in range(n):
        before += hist[k]
        rank = before + 1
        prec[k] = (k + 1) / rank
        total += prec[k]
        if rank <= k5:
            hits += 1
    ap[m] = total / n
    p5[m] = hits / k5
    top1[m] = 1.0 if hist[0] == 0 else 0.0
    if levels.shape[0]:
        # Interpolated precision: the max precision at any recall >= level (a suffix max over k).
        for k in range(n - 2, -1, -1):
            if prec[k + 1] > prec[k]:
                prec[k] = prec[k + 1]
        for j in range(levels.shape[0]):
            need = math.ceil(levels[j] * n - 1e-9)
            if need < 1:
                need = 1
            pr[m, j] = prec[need - 1]


@njit(cache=True, nogil=True)
def rank_block(values, mode, rows_x, cols_y, sqa, sqb, bound, q_rows, cols, retrievable, own, rel_list, rel_start,
               rel_len, k5, levels, ap, p5, top1, pr):
    """Per-row AP, P@k5, Top-1 and interpolated PR, M = V * Q rows (row m is query m % Q).

    values : (M, C) float64 distances (mode 0), or (Q, C) products x.y (mode 1, see the module docstring) with
             rows_x (Q, K) and cols_y (C, K) float64 the rows themselves, sqa (Q,), sqb (C,) their squared
             norms and bound (Q,) the proven bound on |a - e| of each row (all unused in mode 0).
    cols : (C,) int64 global column index of each position (the tie-break key).
    retrievable : (C,) bool, own : (Q,) int64 position of the query's own column (-1 if none).
    rel_list, rel_start, rel_len : relevant positions of query q are rel_list[rel_start[q]:][:rel_len[q]]
             (they may include ``own`` and non-retrievable positions: skipped here).
    k5 : the k of P@k; levels (L,) recall levels. Outputs ap, p5, top1 (M,), pr (M, L) (L may be 0).
    """
    M, C = values.shape
    if mode == 1:
        M = q_rows
    width = 1
    for q in range(q_rows):
        width = max(width, rel_len[q])
    rd = np.empty(width + 1)  # exact relevant distances, sorted with their column indices
    rg = np.empty(width + 1, dtype=np.int64)
    hist = np.zeros(width + 1, dtype=np.int64)
    prec = np.empty(width)
    keep = np.empty(C, dtype=np.bool_)
    dbuf = np.empty(C)
    bins = np.empty(C, dtype=np.int64)
    pbuf = np.empty(C, dtype=np.int64)
    for m in range(M):
        q = m % q_rows
        o = own[q]
        sa = sqa[q] if mode == 1 else 0.0
        eps = bound[q] if mode == 1 else 0.0
        n = _sorted_relevant(values, mode, rows_x, cols_y, m, q, o, cols, retrievable, rel_list, rel_start, rel_len,
                             rd, rg)
        if n == 0:
            ap[m] = np.nan
            p5[m] = np.nan
            top1[m] = np.nan
            for j in range(levels.shape[0]):
                pr[m, j] = np.nan
            continue
        for i in range(n + 1):
            hist[i] = 0
        cnt = _survivors(values, mode, m, q, o, sa, sqb, rd[n - 1] + eps, retrievable, keep, pbuf, dbuf)
        # bins[s] = number of relevant distances below survivor s's value: relevant items outer, survivors inner,
        # so the inner loop is a vectorised compare-and-add over the survivors.
        for s in range(cnt):
            bins[s] = 0
        for k in range(n):
            r = rd[k]
            for s in range(cnt):
                bins[s] += 1 if r < dbuf[s] else 0
        for s in range(cnt):
            bk = bins[s]
            a = dbuf[s]
            # Undecided when a relevant distance lies within the bound of the value (mode 0: equals it): then the
            # exact distance decides, and an exact tie the column index. bk == n: after the last relevant item.
            if (bk > 0 and rd[bk - 1] >= a - eps) or (bk < n and rd[bk] <= a + eps):
                p = pbuf[s]
                d = _direct(rows_x, cols_y, q, p) if mode == 1 else a
                g = cols[p]
                bk = 0
                while bk < n and (rd[bk] < d or (rd[bk] == d and rg[bk] <= g)):
                    bk += 1
            if bk < n:
                hist[bk] += 1
        _row_metrics(hist, prec, n, k5, levels, m, ap, p5, top1, pr)
