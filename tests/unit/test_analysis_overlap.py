"""Confusion and class-mean distances against direct computations on hand-made collections."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from service.analysis.engine import first_tier_counts
from service.analysis.overlap import confusion_matrix, overlap
from service.retrieval import label_codes


def _tiers(X, codes):
    """First-tier counts of every query, in two blocks (the engine reduces blocks the same way)."""
    from service.analysis.engine import _merge_tiers

    D = ((X[:, None, :] - X[None, :, :]) ** 2).sum(-1)
    half = X.shape[0] // 2
    rows = [np.arange(half), np.arange(half, X.shape[0])]
    return _merge_tiers([first_tier_counts(D[r], codes, r) for r in rows])


def _line(points):
    """Descriptors (N, 2) on a line: scale 0's mean dim holds the position (T = 1)."""
    return np.column_stack([np.asarray(points, float), np.zeros(len(points))])


def test_confusion_of_a_hand_made_ranking():
    # a: 0, 1, 2   b: 2.5, 3, 8   c: 8.5, 9, 9.5
    X = _line([0, 1, 2, 2.5, 3, 8, 8.5, 9, 9.5])
    labels = np.array(list("aaabbbccc"))
    codes, classes = label_codes(labels)
    M = confusion_matrix(_tiers(X, codes), codes, 3)
    # First tiers (2 nearest): a0 -> a1,a2; a1 -> a0,a2; a2 -> b2.5, a1 (0.5 < 1);
    # b2.5 -> a2, b3; b3 -> b2.5, a2; b8 -> c8.5, c9; c8.5 -> c9, b8 (0.5 tie: index 5 < 7); c9 -> c8.5, c9.5;
    # c9.5 -> c9, c8.5.
    expected = np.array([[5 / 6, 1 / 6, 0], [2 / 6, 2 / 6, 2 / 6], [0, 1 / 6, 5 / 6]])
    np.testing.assert_allclose(M, expected, atol=1e-12)
    doc = overlap(_tiers(X, codes), X, codes, classes)
    sym = {("a", "b"): (1 / 6 + 2 / 6) / 2, ("a", "c"): 0.0, ("b", "c"): (2 / 6 + 1 / 6) / 2}
    got = {(p["a"], p["b"]): p["confusion"] for p in doc["pairs"]}
    assert got == pytest.approx(sym)
    assert doc["n_pairs"] == 3 and [(p["a"], p["b"]) for p in doc["top_pairs"]][2] == ("a", "c")


def test_distances_and_statistics_are_direct():
    rng = np.random.default_rng(5)
    X = np.abs(rng.normal(size=(40, 8)))
    labels = np.repeat(list("abcdefgh"), 5)
    codes, classes = label_codes(labels)
    doc = overlap(_tiers(X, codes), X, codes, classes)
    means = {c: X[labels == c].mean(axis=0) for c in classes}
    means = {c: m / np.linalg.norm(m) for c, m in means.items()}
    # Direct confusion: loops over queries and their first tiers.
    D = ((X[:, None] - X[None]) ** 2).sum(-1)
    directed = {}
    for q in range(40):
        tier = sorted((j for j in range(40) if j != q), key=lambda j: (D[q, j], j))[:4]
        for j in tier:
            directed[(labels[q], labels[j])] = directed.get((labels[q], labels[j]), 0) + 1 / 4 / 5
    conf, dist = [], []
    for p in doc["pairs"]:
        a, b = p["a"], p["b"]
        assert p["distance"] == pytest.approx(np.linalg.norm(means[a] - means[b]), abs=1e-12)
        ref = 0.5 * (directed.get((a, b), 0) + directed.get((b, a), 0))
        assert p["confusion"] == pytest.approx(ref, abs=1e-12)
        conf.append(p["confusion"])  # the statistics below use the checked values, so ties stay exact
        dist.append(p["distance"])
    conf, dist = np.array(conf), np.array(dist)
    assert doc["n_pairs"] == 28
    assert doc["pearson"]["r"] == pytest.approx(stats.pearsonr(-dist, conf)[0])
    assert doc["spearman"]["rho"] == pytest.approx(stats.spearmanr(-dist, conf)[0])
    assert doc["spearman"]["p"] == pytest.approx(stats.spearmanr(-dist, conf)[1])
    order = np.argsort(dist)
    assert doc["top_quartile_confusion"] == pytest.approx(conf[order[:7]].mean())
    assert doc["bottom_quartile_confusion"] == pytest.approx(conf[order[-7:]].mean())
    top = sorted(range(28), key=lambda k: -conf[k])[:10]
    assert [p["confusion"] for p in doc["top_pairs"]] == pytest.approx(list(conf[top]))


def test_a_bounded_pair_list_keeps_every_statistic_over_all_pairs():
    """Above the listing cap: every confused pair and the closest ones are listed; the statistics, the top
    pairs and the confidence section's class resampling are those of the full list."""
    from service.analysis.confidence import confidence_section
    from service.analysis.overlap import pair_arrays
    from service.errors import AnalysisError

    rng = np.random.default_rng(7)
    labels = np.repeat([f"k{i:02d}" for i in range(12)], 4)
    X = np.abs(rng.normal(size=(labels.size, 6))) + 0.3 * np.repeat(rng.random((12, 6)), 4, axis=0)
    codes, classes = label_codes(labels)
    tiers = _tiers(X, codes)
    full = overlap(tiers, X, codes, classes)
    pa = pair_arrays(tiers, X, codes, classes.size)
    bounded = overlap(tiers, X, codes, classes, pairs=pa, pairs_listed_max=5)
    assert full["n_pairs"] == bounded["n_pairs"] == 66 and len(full["pairs"]) == 66 and "pairs_total" not in full
    for key in ("pearson", "spearman", "top_quartile_confusion", "bottom_quartile_confusion", "top_pairs"):
        assert bounded[key] == full[key], key
    by_name = {(p["a"], p["b"]): p for p in full["pairs"]}
    closest = sorted(full["pairs"], key=lambda p: p["distance"])[:5]
    want = [p for p in full["pairs"] if p["confusion"] > 0 or p in closest]  # the same (a, b) order
    assert 5 < len(want) < 66, "the check needs confused and unconfused pairs beyond the closest five"
    assert bounded["pairs"] == want
    assert bounded["pairs_total"] == 66 and bounded["pairs_listed"] == len(want)
    dists = sorted(p["distance"] for p in full["pairs"])
    assert bounded["closest_quartile_max_distance"] == dists[15]  # the 66 // 4 = 16 closest
    assert bounded["farthest_quartile_min_distance"] == dists[-16]
    assert all(by_name[(p["a"], p["b"])] == p for p in bounded["pairs"])

    ap = rng.random(labels.size)
    pq = {"retrieval/WKS/AP": ap}
    results = {"retrieval": {"WKS": {}}, "saliency": {}}
    want_conf = confidence_section(pq, codes, {**results, "overlap": full}, n_boot=200, seed=3)
    got = confidence_section(pq, codes, {**results, "overlap": bounded}, n_boot=200, seed=3, pairs=pa)
    assert want_conf["overlap"]["n_pairs"] == 66
    assert got["overlap"] == want_conf["overlap"]
    with pytest.raises(AnalysisError, match="subset"):
        confidence_section(pq, codes, {**results, "overlap": bounded}, n_boot=200, seed=3)
