"""Random weights, cross-fold and held-out controls, weighting and hard-5 against direct computations."""

from __future__ import annotations

import numpy as np
import pytest

from service.analysis.controls import random_weights
from service.analysis.saliency import saliency_weights
from service.analysis.suite import run_suite
from service.analysis.weighting import hardest_classes, subset_map
from service.retrieval import evaluate
from tests.unit.test_analysis_data import make_collection


@pytest.fixture(scope="module")
def coll():
    return make_collection(n_classes=6, per_class=6, T=5, seed=4, noise=0.8)


def test_random_weights_are_deterministic_and_normalised():
    a, b, c = random_weights(5, 50, 0), random_weights(5, 50, 0), random_weights(5, 50, 1)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.all(a >= 0) and np.allclose(a.sum(axis=1), 1.0)


def test_random_control_matches_evaluate(coll):
    X = coll.get("WKS", T=5)
    doc = run_suite(coll, T=5, n_random=4, seed=3, n_shapley=0, block_rows=7).doc
    hard = doc["robustness"]["hard5"]
    assert hard == hardest_classes(evaluate(X, coll.labels).ap, coll.labels, 5)
    got = doc["robustness"]["random"]
    runs = [evaluate(X, coll.labels, w) for w in random_weights(5, 4, 3)]
    maps = [r.mAP for r in runs]
    hards = [subset_map(r.ap, coll.labels, hard) for r in runs]
    assert got["mAP_mean"] == pytest.approx(np.mean(maps), abs=1e-12)
    assert got["mAP_std"] == pytest.approx(np.std(maps, ddof=1), abs=1e-12)
    assert got["hard5_mean"] == pytest.approx(np.mean(hards), abs=1e-12)


def test_cross_fold_and_held_out_are_direct(coll):
    X, labels = coll.get("WKS", T=5), coll.labels
    folds = coll.folds(3)
    suite = run_suite(coll, T=5, n_random=2, n_shapley=0, block_rows=4)
    doc = suite.doc
    assert not any("fold" in n for n in doc["notes"])
    weights = []
    for f in range(3):  # fold saliency: brute-force LOO inside the fold only, masking by zeroing dims
        inside = folds == f
        base = evaluate(X, labels, query_mask=inside, gallery_mask=inside).mAP
        s = []
        for i in range(5):
            Z = X.copy()
            Z[:, [i, 5 + i]] = 0
            s.append(base - evaluate(Z, labels, query_mask=inside, gallery_mask=inside).mAP)
        weights.append(saliency_weights(np.array(s)))
    cf = doc["robustness"]["cross_fold"]
    assert cf["mAP"] == pytest.approx(np.mean([evaluate(X, labels, w).mAP for w in weights]), abs=1e-12)
    ho = doc["robustness"]["held_out"]
    ref = [evaluate(X, labels, w, query_mask=folds != f, gallery_mask=folds != f).mAP for f, w in enumerate(weights)]
    assert ho["mAP"] == pytest.approx(np.mean(ref), abs=1e-12)
    ref_u = [evaluate(X, labels, query_mask=folds != f, gallery_mask=folds != f).mAP for f in range(3)]
    assert ho["unweighted_mAP"] == pytest.approx(np.mean(ref_u), abs=1e-12)


def test_a_single_member_class_in_a_fold_is_left_out():
    coll = make_collection(n_classes=3, per_class=4, T=4, seed=1)  # 4 members: folds 0, 1, 2, 0
    notes = run_suite(coll, T=4, n_random=2, n_shapley=0).doc["notes"]
    assert [n.split(":")[0] for n in notes if n.startswith("fold")] == ["fold 1", "fold 2"]
    assert "fold 1: 3 queries" in " ".join(notes)  # folds 1 and 2 hold one member of each class


def test_hard5_and_subset_map():
    ap = np.array([0.9, 0.8, 0.2, 0.4, 0.5, np.nan, 0.1, 0.3])
    labels = np.array(list("aabbccdd"))
    assert hardest_classes(ap, labels, 2) == ["d", "b"]
    assert subset_map(ap, labels, ["b", "c"]) == pytest.approx((0.2 + 0.4 + 0.5) / 3)
