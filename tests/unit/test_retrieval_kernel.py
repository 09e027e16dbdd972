"""The ranking kernels against full sorts: the key-packing survivor kernel (pack_keys / rank_relevant) against a full
sort of every row, and the compiled kernel (block_metrics / evaluate) against np.lexsort by (distance, index)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.retrieval import (
    PAD_KEY,
    _prefilter_bound,  # the proof of the pre-filter is tested directly
    block_metrics,
    evaluate,
    pack_keys,
    rank_relevant,
    rank_rows,
    relevant_counts,
    relevant_index,
    sort_tags,
    squared_distances,
)


def _case(seed: int, n: int = 90, n_rows: int = 40):
    rng = np.random.default_rng(seed)
    codes = rng.integers(0, 7, size=n)
    codes[-1] = 7  # a single-member class: its query has no relevant item
    gallery = rng.random(n) < 0.8
    rows = np.sort(np.r_[rng.choice(n - 1, n_rows - 1, replace=False), n - 1])
    cols = np.flatnonzero(gallery)
    # Quantised distances: many exact ties, so the index tie rule is exercised; some negative residue.
    D = np.round(rng.random((rows.size, cols.size)) * 8) / 8 - (rng.random((rows.size, cols.size)) < 0.05) * 1e-18
    return codes, gallery, rows, cols, D


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_survivor_ranking_equals_the_full_sort(seed):
    codes, gallery, rows, cols, D = _case(seed)
    n = codes.size
    tags = sort_tags(codes, rows, gallery, cols)
    n_rel = relevant_counts(codes, rows, gallery)
    full = rank_rows(D, tags, n_rel, n)
    keys = pack_keys(D, tags, n)
    pos, valid = relevant_index(codes, rows, gallery, cols)
    assert np.array_equal(valid.sum(axis=1), n_rel)
    flat = pos + (np.arange(rows.size) * cols.size)[:, None]
    ap, p5, seen = np.full(rows.size, np.nan), np.full(rows.size, np.nan), []
    for group, ranking in rank_relevant(keys, flat, valid, n_rel):
        ap[group], p5[group] = ranking.average_precision(), ranking.precision_at(5)
        w = ranking.keys.shape[1]
        # Every row is the full ranking cut after its last relevant item, then padding.
        for g, row in zip(group, ranking.keys, strict=False):
            cut = int(np.flatnonzero((full.keys[g] & 1) == 0).max()) + 1
            assert np.array_equal(row[:cut], full.keys[g, :cut]) and np.all(row[cut:] == PAD_KEY) and cut <= w
        seen += list(group)
    np.testing.assert_array_equal(ap, full.average_precision())  # bit-identical, NaN where no relevant item
    np.testing.assert_array_equal(p5, full.precision_at(5))
    assert sorted(seen) == list(np.flatnonzero(n_rel > 0)) and n_rel[-1] == 0


def test_single_group_is_one_truncated_ranking():
    codes, gallery, rows, cols, D = _case(5)
    tags = sort_tags(codes, rows, gallery, cols)
    n_rel = relevant_counts(codes, rows, gallery)
    pos, valid = relevant_index(codes, rows, gallery, cols)
    flat = pos + (np.arange(rows.size) * cols.size)[:, None]
    groups = list(rank_relevant(pack_keys(D, tags, codes.size), flat, valid, n_rel, single=True))
    assert len(groups) == 1
    group, ranking = groups[0]
    full = rank_rows(D, tags, n_rel, codes.size)
    np.testing.assert_array_equal(ranking.average_precision(), full.average_precision()[group])
    np.testing.assert_array_equal(ranking.interpolated_pr(np.linspace(0, 1, 11)),
                                  full.interpolated_pr(np.linspace(0, 1, 11))[group])


# ---------------------------------------------------------------------------------------------------------------
# block_metrics / evaluate (the compiled kernel) against a brute-force float64 ranking: np.lexsort by (distance,
# column index). The reference forms every figure with the same float operations in the same order (a running
# sum of k / rank for AP), so the comparison is exact: any difference in any rank shows.


def _reference(D, codes, rows, gallery, cols, levels):
    """Per-row (ap, p5, top1, pr) of distance rows D (M, C), M = V * Q, by a full lexsort of every row."""
    m_rows, _ = D.shape
    q_rows = rows.shape[0]
    k5 = min(5, max(1, int(gallery.sum())))
    ap, p5, top1 = (np.full(m_rows, np.nan) for _ in range(3))
    pr = np.full((m_rows, levels.shape[0]), np.nan)
    for m in range(m_rows):
        q = rows[m % q_rows]
        d = np.where(np.isnan(D[m]), np.inf, np.maximum(D[m], 0.0))  # NaN ranks last, negative residue as 0
        pos = np.flatnonzero(gallery[cols] & (cols != q))
        order = pos[np.lexsort((cols[pos], d[pos]))]
        rel = codes[cols[order]] == codes[q]
        n = int(rel.sum())
        if n == 0:
            continue
        total, precisions = 0.0, []
        for k, rank in enumerate(np.flatnonzero(rel) + 1, 1):
            precisions.append(k / int(rank))
            total += precisions[-1]
        ap[m] = total / n
        p5[m] = int(rel[:k5].sum()) / k5
        top1[m] = float(rel[0])
        for j, level in enumerate(levels):
            need = max(1, math.ceil(level * n - 1e-9))
            pr[m, j] = max(precisions[need - 1:])
    return ap, p5, top1, pr


def _direct(A, B):
    """Direct squared distances (Q, C): sum_k (a_k - b_k)^2 summed in order k = 0..K-1 (what evaluate ranks)."""
    acc = np.zeros((A.shape[0], B.shape[0]))
    for k in range(A.shape[1]):
        t = A[:, None, k] - B[None, :, k]
        acc += t * t
    return acc


def _collection(seed: int, n: int = 120, n_classes: int = 9):
    rng = np.random.default_rng(seed)
    codes = rng.integers(0, n_classes, size=n)
    codes[-1] = n_classes  # a single-member class
    codes[-2] = codes[-3] = n_classes + 1  # a two-member class: one relevant item per query
    return rng, codes


def _assert_block_equal(block, ref, shape):
    ap, p5, top1, pr = ref
    assert block.ap.shape == shape and block.pr.shape == shape + (pr.shape[1],)
    np.testing.assert_array_equal(block.ap.reshape(-1), ap)
    np.testing.assert_array_equal(block.p5.reshape(-1), p5)
    np.testing.assert_array_equal(block.top1.reshape(-1), top1)
    np.testing.assert_array_equal(block.pr.reshape(-1, pr.shape[1]), pr)


@pytest.mark.parametrize("seed", range(6))
def test_block_metrics_equal_the_lexsort_reference(seed):
    rng, codes = _collection(seed)
    n = codes.size
    gallery = rng.random(n) < (1.0 if seed == 1 else 0.7)
    rows = rng.choice(n, 30, replace=False)
    rows[:3] = [n - 1, n - 2, n - 3]  # the single- and two-member classes are queried
    # Columns: all shapes, or a shuffled subset holding the whole gallery plus some non-gallery shapes.
    cols = None if seed < 2 else rng.permutation(np.r_[np.flatnonzero(gallery),
                                                       rng.choice(np.flatnonzero(~gallery), 5, replace=False)])
    c = n if cols is None else cols.size
    # Quantised distances (many exact ties: the index rule decides), -0.0, negative residue, a few NaN.
    D = np.round(rng.random((rows.size, c)) * 6) / 6
    D[rng.random(D.shape) < 0.05] = -0.0
    D[rng.random(D.shape) < 0.03] -= 1e-17
    D[rng.random(D.shape) < 0.01] = np.nan
    levels = np.linspace(0, 1, 11) if seed % 3 else np.array([0.0, 0.25, 0.333, 1.0])
    block = block_metrics(D, codes, rows, gallery=gallery, columns=cols, recall_levels=levels)
    ref = _reference(D, codes, rows, gallery, np.arange(n) if cols is None else cols, levels)
    _assert_block_equal(block, ref, (rows.size,))
    assert np.isnan(block.ap[0]) and np.isfinite(np.nanmax(block.ap))  # the single-member class has no relevant


@pytest.mark.parametrize("seed", range(3))
def test_stacked_variants_equal_the_reference_and_single_calls(seed):
    rng, codes = _collection(10 + seed)
    n = codes.size
    gallery = rng.random(n) < 0.85
    rows = np.sort(rng.choice(n, 25, replace=False))
    cols = np.flatnonzero(gallery)
    X = rng.normal(size=(n, 6))
    X[5] = X[7]  # duplicate rows: exact distance ties in every variant
    X[11] = X[12] = X[13]
    w = rng.random((2, 3, 3))  # a (2, 3) stack of per-scale weights, D = 2T = 6
    D = np.stack([[squared_distances(X[rows], X[cols], wk) for wk in wv] for wv in w])  # (2, 3, Q, C)
    D[0, 1] = D[0, 0] - squared_distances(X[rows], X[cols], np.array([1.0, 0.0, 0.0]))  # a masked-scale residue
    levels = np.linspace(0, 1, 11)
    block = block_metrics(D, codes, rows, gallery=gallery, columns=cols, recall_levels=levels)
    ref = _reference(D.reshape(-1, cols.size), codes, rows, gallery, cols, levels)
    _assert_block_equal(block, ref, (2, 3, rows.size))
    one = block_metrics(D[1, 2], codes, rows, gallery=gallery, columns=cols, recall_levels=levels)
    np.testing.assert_array_equal(one.ap, block.ap[1, 2])
    np.testing.assert_array_equal(one.pr, block.pr[1, 2])
    assert block_metrics(D, codes, rows, gallery=gallery, columns=cols).pr is None


@pytest.mark.parametrize("seed, weighted, masks", [(0, False, False), (1, True, False), (2, False, True),
                                                    (3, True, True)])
def test_evaluate_equals_the_reference_with_duplicates(seed, weighted, masks):
    rng, codes = _collection(20 + seed, n=300)
    n = codes.size
    X = rng.normal(size=(n, 8))
    for dst, src in rng.integers(0, n, size=(40, 2)):  # duplicate rows within and across classes
        X[dst] = X[src]
    X[::7] = X[3]  # a large group of identical rows
    weights = rng.random(4) if weighted else None
    query_mask = rng.random(n) < 0.6 if masks else np.ones(n, bool)
    gallery = rng.random(n) < 0.75 if masks else np.ones(n, bool)
    levels = np.linspace(0, 1, 11)
    res = evaluate(X, codes, weights, query_mask=query_mask, gallery_mask=gallery, block_size=100)
    A = X if weights is None else X * np.sqrt(np.r_[weights, weights])
    queries, cols = np.flatnonzero(query_mask), np.flatnonzero(gallery)
    D = _direct(A[queries], A[cols])
    np.testing.assert_allclose(D, squared_distances(A[queries], A[cols]), rtol=1e-12, atol=1e-12)
    ap, p5, top1, pr = _reference(D, codes, queries, gallery, cols, levels)
    np.testing.assert_array_equal(res.ap[queries], ap)
    np.testing.assert_array_equal(res.p5[queries], p5)
    np.testing.assert_array_equal(res.top1_hits[queries], top1)
    assert np.all(np.isnan(res.ap[~query_mask]))
    ok = np.isfinite(ap)
    np.testing.assert_allclose(res.precision, pr[ok].mean(axis=0), rtol=0, atol=1e-15)
    assert res.mAP == pytest.approx(ap[ok].mean(), abs=1e-15) and res.n_without_relevant == int((~ok).sum())
    # evaluate's prefiltered ranking is block_metrics' ranking of the direct distances.
    block = block_metrics(D, codes, queries, gallery=gallery, columns=cols)
    np.testing.assert_array_equal(res.ap[queries], block.ap)


def test_ties_follow_the_global_column_index_not_the_position():
    # Three shapes at distance 0 from query 0, columns given in reverse order: shape 1 (relevant) ranks first
    # because its index is smallest, wherever its column sits.
    codes = np.array([0, 0, 1, 1])
    D = np.zeros((1, 3))
    for cols in (np.array([3, 2, 1]), np.array([1, 2, 3]), np.array([2, 1, 3])):
        block = block_metrics(D, codes, [0], columns=cols, recall_levels=[0.0])
        assert block.ap[0] == 1.0 and block.top1[0] == 1.0 and block.p5[0] == 1 / 4  # k = min(5, 4 gallery shapes)
    # Now the relevant shape has the largest index: rank 3 of 3.
    codes = np.array([0, 1, 1, 0])
    block = block_metrics(np.zeros((1, 4)), codes, [0])
    assert block.ap[0] == 1 / 3 and block.top1[0] == 0.0


@pytest.mark.parametrize("scale", [1e-30, 1e-3, 1.0, 1e8, 1e17])
def test_prefilter_bound_holds(scale):
    # The proof the float32 pre-filter rests on: |a - e| <= bound for every pair, a formed as evaluate forms it.
    rng = np.random.default_rng(int(np.log10(scale) + 40))
    X = rng.normal(size=(150, 12)) * scale
    X[:50] += 3 * scale  # far from the origin: |x|^2 >> distance, the cancellation case
    X[50:60] *= 1e-3  # rows of very different norms in one collection
    X[60:70] = X[70:80] + np.spacing(X[70:80]) * rng.integers(-3, 4, size=(10, 12))  # near-duplicates
    sq = np.einsum("ij,ij->i", X, X)
    e = _direct(X, X)
    for dtype in (np.float32, np.float64):
        bound = _prefilter_bound(sq, float(sq.max()), X.shape[1], dtype, float(np.abs(X).max()))
        low = X.astype(dtype)
        a = (-2.0 * (low @ low.T).astype(np.float64) + sq[:, None]) + sq[None, :]
        assert np.all(np.abs(a - e) <= bound[:, None])
        assert scale < 1e-20 or np.max(np.abs(a - e) / bound[:, None]) > 1e-3  # the bound is not vacuous
    # ...and evaluate ranks exactly by e there (near-duplicates sit inside the band: the exact path decides).
    codes = np.arange(150) % 7
    res = evaluate(X, codes, block_size=64)
    ap, p5, top1, _ = _reference(e, codes, np.arange(150), np.ones(150, bool), np.arange(150), np.zeros(0))
    np.testing.assert_array_equal(res.ap, ap)
    np.testing.assert_array_equal(res.p5, p5)
    np.testing.assert_array_equal(res.top1_hits, top1)
