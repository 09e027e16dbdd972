"""Retrieval against brute-force per-query references (Python loops over small rankings are fine here)."""

from __future__ import annotations

import numpy as np
import pytest

from service.retrieval import average_precision, evaluate, pr_curve, squared_distances


def _ranking(D, q, gallery):
    """Stable ranking of the gallery minus q: ascending distance, ties by index."""
    items = [j for j in range(D.shape[1]) if j != q and gallery[j]]
    return sorted(items, key=lambda j: (D[q, j], j))


def _reference(D, labels, queries, gallery):
    ap, p5, top1, curves = {}, {}, {}, {}
    for q in queries:
        rel = [labels[j] == labels[q] for j in _ranking(D, q, gallery)]
        m = sum(rel)
        if m == 0:
            continue
        hits, precisions = 0, []
        for rank, r in enumerate(rel, 1):
            if r:
                hits += 1
                precisions.append(hits / rank)
        ap[q] = sum(precisions) / m
        p5[q] = sum(rel[:5]) / 5
        top1[q] = float(rel[0])
        recalls = np.arange(1, m + 1) / m
        curves[q] = [max(p for p, rc in zip(precisions, recalls, strict=False) if rc >= level - 1e-12) for level in
                     np.linspace(0, 1, 11)]
    return ap, p5, top1, curves


@pytest.fixture
def data():
    rng = np.random.default_rng(7)
    X = rng.normal(size=(41, 10))
    labels = rng.integers(0, 6, size=41).astype(str)
    labels[40] = "lonely"  # a class with one member: its query has no relevant shape
    return X, labels


def test_ap_p5_top1_and_pr_match_brute_force(data):
    X, labels = data
    res = evaluate(X, labels, block_size=7)
    D = squared_distances(X)
    ap, p5, top1, curves = _reference(D, labels, range(41), np.ones(41, bool))
    got = {q: res.ap[q] for q in range(41) if np.isfinite(res.ap[q])}
    assert set(got) == set(ap) and 40 not in got
    assert max(abs(got[q] - ap[q]) for q in ap) < 1e-12
    assert res.mAP == pytest.approx(np.mean(list(ap.values())), abs=1e-12)
    assert res.p_at_5 == pytest.approx(np.mean(list(p5.values())), abs=1e-12)
    assert res.top1 == pytest.approx(np.mean(list(top1.values())), abs=1e-12)
    assert res.n_without_relevant == 41 - len(ap) >= 1 and np.isnan(res.ap[40])
    ref_curve = np.mean(list(curves.values()), axis=0)
    np.testing.assert_allclose(res.precision, ref_curve, atol=1e-12)
    assert np.all(np.diff(res.precision) <= 1e-15)  # interpolated precision never increases with recall
    recall, precision = pr_curve(X, labels)
    np.testing.assert_allclose(precision, res.precision)
    np.testing.assert_allclose(recall, np.linspace(0, 1, 11))


def test_block_size_does_not_change_anything(data):
    X, labels = data
    a, b = evaluate(X, labels, block_size=1), evaluate(X, labels, block_size=1000)
    np.testing.assert_array_equal(a.ap, b.ap)
    assert (a.mAP, a.p_at_5, a.top1) == (b.mAP, b.p_at_5, b.top1)


def test_query_and_gallery_masks_match_brute_force(data):
    X, labels = data
    rng = np.random.default_rng(1)
    qmask, gmask = rng.random(41) < 0.5, rng.random(41) < 0.7
    res = evaluate(X, labels, query_mask=qmask, gallery_mask=gmask, block_size=5)
    ap, _, _, _ = _reference(squared_distances(X), labels, np.flatnonzero(qmask), gmask)
    assert np.all(np.isnan(res.ap[~qmask]))
    for q in np.flatnonzero(qmask):
        if q in ap:
            assert res.ap[q] == pytest.approx(ap[q], abs=1e-12)
        else:
            assert np.isnan(res.ap[q])
    assert res.n_without_relevant == qmask.sum() - len(ap)


def test_ties_are_broken_by_index():
    # Shape 0 queries; 1 (irrelevant) and 2 (relevant) are identical, so tied: index 1 comes first.
    X = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0], [3.0, 0.0]])
    labels = ["a", "b", "a", "b"]
    res = evaluate(X, labels)
    assert res.ap[0] == pytest.approx(1 / 2)  # relevant item at rank 2
    # Swap the roles: now the relevant twin has the lower index and wins the tie.
    res = evaluate(X, ["a", "a", "b", "b"])
    assert res.ap[0] == pytest.approx(1.0)
    # All distances equal: ranking by index.
    assert average_precision(np.zeros((1, 4)), np.array([[False, False, True, True]]))[0] == pytest.approx(
        (1 / 3 + 2 / 4) / 2)


def test_average_precision_hand_made():
    D = np.array([[0.1, 0.2, 0.3, 0.4, 0.05]])
    rel = np.array([[True, False, True, False, False]])
    valid = np.array([[True, True, True, True, False]])  # the last item (nearest) is not retrievable
    assert average_precision(D, rel, valid=valid)[0] == pytest.approx((1 + 2 / 3) / 2)
    assert np.isnan(average_precision(D, np.zeros_like(rel))[0])


def test_weighted_distance_is_the_formula():
    rng = np.random.default_rng(3)
    T = 4
    X, Y, w = rng.normal(size=(5, 2 * T)), rng.normal(size=(6, 2 * T)), rng.random(T)
    ref = np.array([[sum(w[i] * ((x[i] - y[i]) ** 2 + (x[T + i] - y[T + i]) ** 2) for i in range(T)) for y in Y]
                    for x in X])
    np.testing.assert_allclose(squared_distances(X, Y, w), ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(squared_distances(X, Y), ((X[:, None] - Y[None]) ** 2).sum(-1), atol=1e-12)
    labels = ["a", "b", "a", "b", "a"]
    weighted = evaluate(X, labels, w)
    np.testing.assert_allclose(weighted.ap, evaluate(X * np.sqrt(np.r_[w, w]), labels).ap, atol=1e-12)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"weights": [1.0, 2.0]}, "one value per scale"),
        ({"weights": [1.0, -1.0, 1.0]}, "non-negative"),
        ({"query_mask": np.ones(3, bool)}, "query_mask"),
        ({"block_size": 0}, "block_size"),
    ],
)
def test_bad_input_is_rejected(kwargs, message):
    X = np.ones((4, 6))
    with pytest.raises(ValueError, match=message):
        evaluate(X, ["a", "a", "b", "b"], **kwargs)


def test_bad_descriptors_and_labels():
    with pytest.raises(ValueError, match="NaN"):
        evaluate(np.array([[np.nan, 1.0], [1.0, 1.0]]), ["a", "b"])
    with pytest.raises(ValueError, match="labels"):
        evaluate(np.ones((3, 2)), ["a", "b"])
