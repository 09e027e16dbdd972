"""Saliency, scale groups and fingerprints against brute-force masking + evaluate()."""

from __future__ import annotations

import numpy as np
import pytest

from service.analysis.fingerprints import fingerprints
from service.analysis.groups import scale_groups
from service.analysis.saliency import saliency_weights
from service.analysis.suite import run_suite
from service.retrieval import evaluate
from tests.unit.test_analysis_data import make_collection, masked


@pytest.fixture(scope="module")
def coll():
    return make_collection(n_classes=4, per_class=7, T=6, seed=2)


@pytest.fixture(scope="module")
def suite(coll):
    return run_suite(coll, T=6, n_random=2, n_shapley=0, block_rows=5)  # several blocks of 5 queries


def test_fast_path_equals_brute_force_masking(coll, suite):
    X = coll.get("WKS", T=6)
    full = evaluate(X, coll.labels)
    assert suite.doc["retrieval"]["WKS"]["mAP"] == pytest.approx(full.mAP, abs=1e-12)
    sal = np.array(suite.doc["saliency"]["WKS"])
    for i in range(6):
        brute = evaluate(masked(X, [i]), coll.labels)
        np.testing.assert_allclose(suite.per_query[f"masked/WKS/{i}"], brute.ap, atol=1e-12)
        assert sal[i] == pytest.approx(full.mAP - brute.mAP, abs=1e-12)
    assert np.any(sal != 0)  # the test would be vacuous on a collection where no scale matters


def test_groups_are_thirds_and_match_evaluate(coll):
    assert [list(v) for v in scale_groups(32).values()] == [list(range(0, 11)), list(range(11, 22)),
                                                             list(range(22, 32))]
    assert [len(v) for v in scale_groups(16).values()] == [6, 5, 5]
    X = coll.get("HKS", T=6)
    got = run_suite(coll, T=6, n_random=2, n_shapley=0).doc["scale_groups"]["HKS"]
    for name, idx in scale_groups(6).items():
        ref = evaluate(masked(X, [i for i in range(6) if i not in idx]), coll.labels)
        assert got[name]["mAP"] == pytest.approx(ref.mAP, abs=1e-12)
        assert got[name]["P@5"] == pytest.approx(ref.p_at_5, abs=1e-12)
        assert got[name]["Top-1"] == pytest.approx(ref.top1, abs=1e-12)
    assert got["full"]["mAP"] == pytest.approx(evaluate(X, coll.labels).mAP, abs=1e-12)


def test_fingerprints_are_class_means_of_per_query_saliency(coll, suite):
    per_query = np.stack([suite.per_query["retrieval/WKS/AP"] - suite.per_query[f"masked/WKS/{i}"]
                          for i in range(6)])
    fp = fingerprints(per_query, coll.codes, coll.classes)
    assert fp == suite.doc["fingerprints"]["WKS"]
    for k, c in enumerate(coll.classes):
        np.testing.assert_allclose(fp[str(c)], per_query[:, coll.codes == k].mean(axis=1), atol=1e-12)


def test_saliency_weights():
    np.testing.assert_allclose(saliency_weights([0.2, -0.1, 0.6, 0.0]), [0.25, 0.0, 0.75, 0.0])
    np.testing.assert_allclose(saliency_weights([-1.0, -2.0]), [0.5, 0.5])  # no positive scale: uniform
