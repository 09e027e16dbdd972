"""Compiled leave-one-out ranking kernel (numba): ranks of the relevant items of distance rows, one pass per row.

Private helper of :mod:`service.retrieval` (which documents the ranking rule). Why compiled: the rank of a
relevant item is the number of retrievable items ordered before it, so a row needs no sort at all, only one
pass that compares each distance with the row's last relevant one and, for the few that are smaller, finds
their place among the (about 20) sorted relevant items. In NumPy the same takes several full-row passes
(packing keys, selecting survivors, compacting, sorting them); here it is one read of the row, fused with
the distance formula when the caller hands over the raw product ``x.y`` (see :func:`rank_block`).

Ordering: lexicographic on (distance, global column index), in exact float64 -- the project's rule, without
any tie tolerance. Negative distances (rounding residue of differences) rank as 0, NaN ranks as +inf.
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


@njit(cache=True, nogil=True)
def rank_block(values, sqa, sqb, fused, q_rows, cols, retrievable, own, rel_list, rel_start, rel_len, k5, levels,
               ap, p5, top1, pr):
    """Per-row AP, P@k5, Top-1 and interpolated PR of ``values`` (M, C) float64, M = V * Q rows.

    values : (M, C) distances, or with ``fused`` the products x.y whose distance is computed here exactly as
             :func:`service.retrieval.squared_distances` does: max((-2 x.y + |x|^2) + |y|^2, 0) with
             ``sqa`` (Q,) = |x|^2 and ``sqb`` (C,) = |y|^2 (unused otherwise).
    q_rows : Q (row m describes query m % Q).
    cols : (C,) int64 global column index of each position (the tie-break key).
    retrievable : (C,) bool, own : (Q,) int64 position of the query's own column (-1 if none).
    rel_list, rel_start, rel_len : relevant positions of query q are rel_list[rel_start[q]:][:rel_len[q]]
             (they may include ``own`` and non-retrievable positions: skipped here).
    k5 : the k of P@k; levels (L,) recall levels. Outputs ap, p5, top1 (M,), pr (M, L) (L may be 0).
    """
    M, C = values.shape
    L = levels.shape[0]
    width = 1
    for q in range(q_rows):
        width = max(width, rel_len[q])
    rd = np.empty(width + 1)  # relevant distances, sorted with their column indices
    rg = np.empty(width + 1, dtype=np.int64)
    hist = np.zeros(width + 1, dtype=np.int64)
    prec = np.empty(width)
    keep = np.empty(C, dtype=np.bool_)
    dbuf = np.empty(C)
    bins = np.empty(C, dtype=np.int64)
    pbuf = np.empty(C, dtype=np.int64)
    for m in range(M):
        q = m % q_rows
        sa = sqa[q] if fused else 0.0
        o = own[q]
        # Gather and insertion-sort the relevant items by (distance, column index).
        n = 0
        s0 = rel_start[q]
        for t in range(rel_len[q]):
            p = rel_list[s0 + t]
            if p == o or not retrievable[p]:
                continue
            v = values[m, p]
            if fused:
                v = (-2.0 * v + sa) + sqb[p]
            d = _clean(v)
            g = cols[p]
            i = n
            while i > 0 and (rd[i - 1] > d or (rd[i - 1] == d and rg[i - 1] > g)):
                rd[i] = rd[i - 1]
                rg[i] = rg[i - 1]
                i -= 1
            rd[i] = d
            rg[i] = g
            n += 1
        if n == 0:
            ap[m] = np.nan
            p5[m] = np.nan
            top1[m] = np.nan
            for j in range(L):
                pr[m, j] = np.nan
            continue
        last_d = rd[n - 1]
        last_g = rg[n - 1]
        for i in range(n + 1):
            hist[i] = 0
        # The one pass over the row, in branch-free loops (a branch per item would be mispredicted for every
        # survivor): flag every retrievable item not farther than the last relevant one (about a fifth of a row;
        # NaN is flagged too and sorted out below), a vectorised loop; then collect the flagged positions.
        if fused:  # two loops rather than a test inside one: each vectorises
            for p in range(C):
                keep[p] = retrievable[p] and not ((-2.0 * values[m, p] + sa) + sqb[p] > last_d)
        else:
            for p in range(C):
                keep[p] = retrievable[p] and not (values[m, p] > last_d)
        if o >= 0:
            keep[o] = False
        cnt = 0
        for p in range(C):
            pbuf[cnt] = p
            cnt += keep[p]
        for s in range(cnt):
            v = values[m, pbuf[s]]
            if fused:
                v = (-2.0 * v + sa) + sqb[pbuf[s]]
            dbuf[s] = _clean(v)
        # bins[s] = number of relevant distances below survivor s: relevant items outer, survivors inner, so the
        # inner loop is a vectorised compare-and-add over the survivors.
        for s in range(cnt):
            bins[s] = 0
        for k in range(n):
            r = rd[k]
            for s in range(cnt):
                bins[s] += 1 if r < dbuf[s] else 0
        for s in range(cnt):
            bk = bins[s]
            # Exact distance ties with relevant items (rare) are settled by column index; bk == n: after the last
            # relevant item (it is a survivor itself, or NaN), not counted.
            if bk < n and rd[bk] == dbuf[s]:
                g = cols[pbuf[s]]
                while bk < n and rd[bk] == dbuf[s] and rg[bk] <= g:
                    bk += 1
            if bk < n:
                hist[bk] += 1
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
        if L:
            # Interpolated precision: the max precision at any recall >= level (a suffix max over k).
            for k in range(n - 2, -1, -1):
                if prec[k + 1] > prec[k]:
                    prec[k] = prec[k + 1]
            for j in range(L):
                need = math.ceil(levels[j] * n - 1e-9)
                if need < 1:
                    need = 1
                pr[m, j] = prec[need - 1]
