"""run_analysis end to end on a small constructed collection: every results.json key, consistent numbers."""

from __future__ import annotations

import json

import numpy as np
import pytest

from service.analysis import Collection, run_analysis
from service.analysis.collection import descriptor_key
from service.analysis.sensitivity import sensitivity
from service.descriptors import combine
from service.errors import AnalysisError
from service.retrieval import evaluate
from tests.unit.test_analysis_data import make_collection

T = 6


@pytest.fixture(scope="module")
def run():
    coll = make_collection(n_classes=6, per_class=6, T=T, seed=3, noise=0.8, grid=((100, None), (50, None), (100, 4)))
    calls = []
    doc = run_analysis(coll, T=T, n_random=5, n_shapley=12, progress=lambda s, f: calls.append((s, f)))
    return coll, doc, calls


def test_every_key_is_there_and_json_clean(run):
    _, doc, calls = run
    for key in ("retrieval", "saliency", "scale_groups", "fingerprints", "overlap", "robustness", "per_class",
                "sensitivity", "interactions", "shapley", "pr_curves", "class_order", "notes"):
        assert key in doc
    assert set(doc["retrieval"]) == {"HKS", "WKS", "HKS+WKS", "WKS saliency-weighted"}
    for m in doc["retrieval"].values():
        assert set(m) == {"mAP", "P@5", "Top-1"}
    assert set(doc["robustness"]) >= {"hard5", "unweighted", "random", "cross_fold", "saliency_weighted",
                                      "held_out", "gain_vs_baseline_spearman"}
    assert len(doc["saliency"]["WKS"]) == T and set(doc["scale_groups"]["HKS"]) == {"short", "mid", "long", "full"}
    assert set(doc["overlap"]) >= {"n_pairs", "pearson", "spearman", "top_quartile_confusion",
                                   "bottom_quartile_confusion", "top_pairs"}
    json.dumps(doc, allow_nan=False)
    assert calls and calls[-1][1] == 1.0 and all(0 <= f <= 1 for _, f in calls)


def test_numbers_agree_with_direct_retrieval(run):
    coll, doc, _ = run
    H, W = coll.get("HKS", T=T), coll.get("WKS", T=T)
    assert doc["retrieval"]["WKS"]["mAP"] == pytest.approx(evaluate(W, coll.labels).mAP, abs=1e-12)
    assert doc["retrieval"]["HKS+WKS"]["mAP"] == pytest.approx(evaluate(combine(H, W), coll.labels).mAP)
    w = np.array(doc["robustness"]["weights"])
    weighted = evaluate(W, coll.labels, w)
    assert doc["retrieval"]["WKS saliency-weighted"]["mAP"] == pytest.approx(weighted.mAP, abs=1e-12)
    per = weighted.per_class(coll.labels)
    for c, row in doc["per_class"].items():
        assert row["WKS-weighted"] == pytest.approx(per[c], abs=1e-12)
    hard = doc["robustness"]["hard5"]
    wks_per = {c: row["WKS"] for c, row in doc["per_class"].items()}
    assert hard == sorted(wks_per, key=lambda c: (wks_per[c], c))[:5] == doc["class_order"][:5]
    shap = doc["shapley"]["WKS"]
    assert shap["sum"] == pytest.approx(shap["mAP_full"] - shap["mAP_none"], abs=1e-12)


def test_sensitivity_uses_the_present_grid_points_and_says_what_is_missing(run):
    _, doc, _ = run
    assert doc["sensitivity"] == []  # this collection holds no paper grid point besides none at all
    assert any("sensitivity" in n for n in doc["notes"])
    coll = make_collection(n_classes=4, per_class=4, T=16, seed=1, grid=((100, 16), (50, 16), (150, 32)))
    rows, notes = sensitivity(coll, K=100, T=16)
    by = {(r["K"], r["T"]): r for r in rows}
    assert set(by) == {(100, 16), (50, 16), (150, 32)}
    base = evaluate(coll.get("WKS", 100, 16), coll.labels).mAP
    assert by[(50, 16)]["WKS_delta"] == pytest.approx(evaluate(coll.get("WKS", 50, 16), coll.labels).mAP - base)
    assert by[(100, 16)]["HKS_delta"] == 0.0
    assert "12 of 18" in notes[0] and "HKS/K150/T64/c=4pi2" in notes[0]


def test_a_single_member_class_is_noted():
    coll = make_collection(n_classes=4, per_class=4, T=T, seed=2)
    doc = run_analysis(coll, T=T, n_random=3, n_shapley=4)
    assert any("fold 1" in n and "no relevant shape" in n for n in doc["notes"])
    json.dumps(doc, allow_nan=False)


def test_missing_descriptors_are_a_clear_error():
    coll = make_collection(n_classes=3, per_class=3, T=T)
    with pytest.raises(AnalysisError, match=descriptor_key("HKS", 100, 32)):
        run_analysis(coll)  # T = 32 by default: the collection only has T = 6
    lonely = Collection(["a", "b"], np.array(["x", "x"]),
                        {descriptor_key("HKS", 100, T): np.eye(2, 2 * T),
                         descriptor_key("WKS", 100, T): np.eye(2, 2 * T)})
    with pytest.raises(AnalysisError, match="2 classes"):
        run_analysis(lonely, T=T)
