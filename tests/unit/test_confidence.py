"""Bootstrap confidence and three-way claims: intervals against an independent resampling, coverage, claims that
must come out each way through the real suite, and the claims in results.json and the report."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import stats

from service.analysis import Collection, run_analysis
from service.analysis.collection import descriptor_key
from service.analysis.confidence import (
    bootstrap_p,
    bootstrap_rng,
    confidence_section,
    holm,
    sign_changes,
)
from service.report.claims import CLAIM_IDS, decide

WEIGHTED = "WKS saliency-weighted"


def _per_query(seed: int = 0, sizes=(5, 9, 7, 4, 6), S: int = 4) -> tuple[dict, np.ndarray, dict]:
    """Per-query vectors (N,) in an interleaved class order, with a few unscored (NaN) queries."""
    rng = np.random.default_rng(seed)
    codes = np.concatenate([np.full(n, c) for c, n in enumerate(sizes)])
    codes = codes[rng.permutation(codes.size)]  # classes interleaved in dataset order
    N = codes.size
    ap = rng.uniform(0.2, 1.0, N)
    ap[[3, 11]] = np.nan  # unscored queries
    pq = {"retrieval/WKS/AP": ap, f"retrieval/{WEIGHTED}/AP": np.clip(ap + rng.normal(0.05, 0.1, N), 0, 1),
          "retrieval/HKS/AP": rng.uniform(0.1, 0.9, N)}
    for i in range(S):
        pq[f"masked/WKS/{i}"] = ap - rng.normal(0.01 * (i - 1), 0.05, N)
    classes = [f"k{c}" for c in range(len(sizes))]
    pairs = []
    for a in range(len(sizes)):
        for b in range(a + 1, len(sizes)):
            d = float(rng.uniform(0.05, 0.5))
            pairs.append({"a": classes[a], "b": classes[b], "distance": d,
                          "confusion": float(max(0.0, 0.5 - d + 0.1 * rng.normal()) + 0.01)})
    results = {"retrieval": {"WKS": {}, WEIGHTED: {}, "HKS": {}}, "saliency": {"WKS": [0.0] * S},
               "overlap": {"pairs": pairs}}
    return pq, codes, results


def _pct(values, level=0.95):
    tail = 100 * (1 - level) / 2
    return np.percentile(values, [tail, 100 - tail])


def test_intervals_equal_an_independent_resampling():
    pq, codes, results = _per_query()
    n_boot, seed = 300, 7
    conf = confidence_section(pq, codes, results, n_boot=n_boot, seed=seed)

    # Independent resampling, plain loops: same stream, same unit (queries within their class, gallery fixed).
    rng = bootstrap_rng(seed)
    classes = sorted(set(codes.tolist()))
    draws = {c: rng.integers(0, int(np.sum(codes == c)), size=(n_boot, int(np.sum(codes == c)))) for c in classes}
    members = {c: [i for i in range(codes.size) if codes[i] == c] for c in classes}

    def resampled_mean(v, b):
        picked = [v[members[c][j]] for c in classes for j in draws[c][b]]
        picked = [x for x in picked if not np.isnan(x)]  # unscored queries are left out of the mean
        return sum(picked) / len(picked)

    wks, weighted = pq["retrieval/WKS/AP"], pq[f"retrieval/{WEIGHTED}/AP"]
    boot_wks = [resampled_mean(wks, b) for b in range(n_boot)]
    lo, hi = _pct(boot_wks)
    assert conf["retrieval"]["WKS"]["mAP"]["lo"] == pytest.approx(lo, abs=1e-12)
    assert conf["retrieval"]["WKS"]["mAP"]["hi"] == pytest.approx(hi, abs=1e-12)

    diff = weighted - wks  # paired per query
    boot_diff = [resampled_mean(diff, b) for b in range(n_boot)]
    d = conf["differences"]["weighted-unweighted"]
    assert d["estimate"] == pytest.approx(np.nanmean(diff), abs=1e-12)
    assert (d["lo"], d["hi"]) == pytest.approx(tuple(_pct(boot_diff)), abs=1e-12)
    other = sum(x <= 0 for x in boot_diff) if d["estimate"] > 0 else sum(x >= 0 for x in boot_diff)
    assert d["p"] == pytest.approx(min(1.0, max(2 * other / n_boot, 1 / n_boot)))

    s2 = wks - pq["masked/WKS/2"]
    lo2, hi2 = _pct([resampled_mean(s2, b) for b in range(n_boot)])
    assert conf["saliency"]["WKS"]["lo"][2] == pytest.approx(lo2, abs=1e-12)
    assert conf["saliency"]["WKS"]["hi"][2] == pytest.approx(hi2, abs=1e-12)

    # The overlap: classes drawn next from the same stream, all pairs of distinct drawn classes.
    names = sorted({p["a"] for p in results["overlap"]["pairs"]} | {p["b"] for p in results["overlap"]["pairs"]})
    C = len(names)
    value = {frozenset((p["a"], p["b"])): (p["distance"], p["confusion"]) for p in results["overlap"]["pairs"]}
    rhos, ratios = [], []
    for draw in rng.integers(0, C, size=(n_boot, C)):
        xs, ys = [], []
        for i in range(C):
            for j in range(i + 1, C):
                if draw[i] != draw[j]:
                    dist, conf_ij = value[frozenset((names[draw[i]], names[draw[j]]))]
                    xs.append(-dist)
                    ys.append(conf_ij)
        rho = stats.spearmanr(xs, ys)[0] if len(xs) >= 3 and np.ptp(xs) > 0 and np.ptp(ys) > 0 else np.nan
        rhos.append(rho)
        order = np.argsort(-np.array(xs), kind="stable")  # closest pairs first
        q = max(1, len(xs) // 4)
        ys_sorted = np.array(ys)[order]
        ratios.append(ys_sorted[:q].mean() / ys_sorted[::-1][:q].mean() if len(xs) >= 3 else np.nan)
    rhos = np.array(rhos)
    lo_r, hi_r = np.nanpercentile(rhos, [2.5, 97.5])
    assert conf["overlap"]["spearman"]["lo"] == pytest.approx(lo_r, abs=1e-9)
    assert conf["overlap"]["spearman"]["hi"] == pytest.approx(hi_r, abs=1e-9)
    lo_q, hi_q = np.nanpercentile(ratios, [2.5, 97.5], method="inverted_cdf")
    assert conf["overlap"]["quartile_ratio"]["lo"] == pytest.approx(lo_q, rel=1e-9)
    assert conf["overlap"]["quartile_ratio"]["hi"] == pytest.approx(hi_q, rel=1e-9)


def test_same_seed_same_intervals_other_seed_other_intervals():
    pq, codes, results = _per_query(seed=1)
    a = confidence_section(pq, codes, results, n_boot=200, seed=3)
    b = confidence_section(pq, codes, results, n_boot=200, seed=3)
    c = confidence_section(pq, codes, results, n_boot=200, seed=4)
    assert a["differences"] == b["differences"]
    assert a["differences"]["weighted-unweighted"]["lo"] != c["differences"]["weighted-unweighted"]["lo"]


def test_coverage_of_the_95_interval_is_at_least_90_percent():
    """200 simulated collections with a known true paired difference: the interval covers it >= 90% of the time.

    Classes are fixed (the within-class bootstrap is conditional on the classes), queries are drawn afresh."""
    rng = np.random.default_rng(2026)
    n_classes, per_class = 10, 20
    class_effect = np.linspace(-0.04, 0.08, n_classes)  # fixed per class
    true = float(class_effect.mean())
    codes = np.repeat(np.arange(n_classes), per_class)
    results = {"retrieval": {"WKS": {}, WEIGHTED: {}}}
    covered = 0
    for k in range(200):
        a = rng.beta(2, 2, codes.size)  # AP-like, skewed per class below
        b = a + class_effect[codes] + rng.normal(0, 0.15, codes.size) * (1 + codes / n_classes)
        pq = {"retrieval/WKS/AP": a, f"retrieval/{WEIGHTED}/AP": b}
        d = confidence_section(pq, codes, results, n_boot=400, seed=k)["differences"]["weighted-unweighted"]
        covered += d["lo"] <= true <= d["hi"]
    print(f"coverage {covered} / 200")
    assert covered / 200 >= 0.90, covered


def test_p_value_holm_and_sign_changes():
    boot = np.array([0.5] * 95 + [-0.1] * 5)
    assert bootstrap_p(0.4, boot) == pytest.approx(0.10)
    assert bootstrap_p(0.4, np.full(100, 0.3)) == pytest.approx(0.01)  # floored at 1 / n_boot
    assert bootstrap_p(-0.2, boot) == 1.0  # capped
    rejected, adjusted = holm(np.array([0.01, 0.04, 0.03, 0.005]))
    np.testing.assert_allclose(adjusted, [0.03, 0.06, 0.06, 0.02])
    assert rejected.tolist() == [True, False, False, True]
    F = np.array([[1, -1, 0, -2, 3], [0, 0, 0, 0, 0], [1, 0, 0, 2, 1]], dtype=float)
    assert sign_changes(F).tolist() == [2.0, 0.0, 0.0]  # + - (0) - + : two changes, zeros have no sign


def test_decide_is_three_way():
    assert decide(">", 0, 0.01, 0.2) == "REPRODUCED"
    assert decide(">", 0, -0.2, -0.01) == "CONTRADICTED"
    assert decide(">", 0, -0.01, 0.2) == "INCONCLUSIVE"
    assert decide(">", 0, 0.0, 0.0) == "CONTRADICTED"  # exactly no effect in every resample: not "> 0"
    assert decide("<", 100, 20, 90) == "REPRODUCED"
    assert decide(">", 100, 120, float("inf")) == "REPRODUCED"
    assert decide("equiv", 0.02, -0.01, 0.015) == "REPRODUCED"
    assert decide("equiv", 0.02, 0.021, 0.05) == "CONTRADICTED"
    assert decide("equiv", 0.02, -0.01, 0.03) == "INCONCLUSIVE"


# ---- claims through the real suite ---------------------------------------------------------------------------------
def _collection(case: str, seed: int = 0, n_classes: int = 8, per_class: int = 15, T: int = 10) -> Collection:
    """WKS descriptors whose answer is known.

    - "help": 3 informative scales and T - 3 loud noise scales: masking a noise scale raises mAP, the weights
      drop them, so saliency weighting must help.
    - "hurt": T - 2 identical copies of one good scale (masking one copy costs nothing, even helps slightly) and 2
      weaker scales: the weights go to the weak scales only, so saliency weighting must hurt.
    HKS is a noisier copy of WKS in "help" (WKS must beat HKS) and a cleaner one in "hurt" (WKS must lose)."""
    rng = np.random.default_rng(seed)
    code = np.repeat(np.arange(n_classes), per_class)
    labels = np.array([f"c{k}" for k in code])
    N = code.size

    def scale(strength, noise):
        return strength * rng.normal(size=(n_classes, 2))[code] + noise * rng.normal(size=(N, 2))

    if case == "help":
        cols = [scale(1.0, 0.3) if i < 3 else scale(0.0, 1.0) for i in range(T)]
    else:
        strong = scale(1.0, 0.6)
        cols = [strong.copy() for _ in range(T - 2)] + [scale(1.0, 0.9) for _ in range(2)]
    X = np.stack(cols, axis=1)
    X = np.concatenate([X[:, :, 0], X[:, :, 1]], axis=1) + 3.0
    X /= np.linalg.norm(X, axis=1, keepdims=True)
    if case == "help":
        H = X + 0.05 * rng.normal(size=X.shape)
    else:
        centres = rng.normal(size=(n_classes, 2 * T))
        H = 3.0 + centres[code] + 0.05 * rng.normal(size=X.shape)
    H /= np.linalg.norm(H, axis=1, keepdims=True)
    return Collection([f"s{i}" for i in range(N)], labels,
                      {descriptor_key("WKS", 100, T): X, descriptor_key("HKS", 100, T): H})


@pytest.fixture(scope="module")
def suites():
    return {case: run_analysis(_collection(case), T=10, n_random=8, n_shapley=0, n_boot=400)
            for case in ("help", "hurt")}


def _claims(doc):
    return {c["id"]: c for c in doc["claims"]}


def test_weighting_must_help_and_must_hurt(suites):
    helped, hurt = _claims(suites["help"]), _claims(suites["hurt"])
    assert helped["weighting_improves_overall"]["verdict"] == "REPRODUCED"
    assert helped["weighting_improves_overall"]["lo"] > 0
    assert hurt["weighting_improves_overall"]["verdict"] == "CONTRADICTED"
    assert hurt["weighting_improves_overall"]["hi"] < 0
    # the claim's estimate is the reported difference of the two mAPs
    for doc in suites.values():
        r = doc["retrieval"]
        assert _claims(doc)["weighting_improves_overall"]["estimate"] == pytest.approx(
            r[WEIGHTED]["mAP"] - r["WKS"]["mAP"], abs=1e-12)
        assert doc["confidence"]["differences"]["weighted-unweighted"]["estimate"] == pytest.approx(
            r[WEIGHTED]["mAP"] - r["WKS"]["mAP"], abs=1e-12)


def test_wks_beats_hks_both_ways(suites):
    assert _claims(suites["help"])["wks_beats_hks"]["verdict"] == "REPRODUCED"
    assert _claims(suites["hurt"])["wks_beats_hks"]["verdict"] == "CONTRADICTED"


def test_results_claims_list_every_id_and_intervals_are_consistent(suites):
    for doc in suites.values():
        json.dumps(doc, allow_nan=False)
        ids = [c["id"] for c in doc["claims"]]
        assert ids == list(CLAIM_IDS)
        for c in doc["claims"]:
            assert set(c) >= {"id", "verdict", "estimate", "lo", "hi", "rule"}
            assert c["verdict"] in ("REPRODUCED", "CONTRADICTED", "INCONCLUSIVE", "NOT EVALUATED")
            if c["lo"] is not None and isinstance(c["lo"], float) and isinstance(c["hi"], float):
                assert c["lo"] <= c["hi"]
        conf = doc["confidence"]
        for name, metrics in doc["retrieval"].items():
            for metric, value in metrics.items():
                ci = conf["retrieval"][name][metric]
                assert ci["lo"] - 1e-12 <= value <= ci["hi"] + 1e-12 or ci["lo"] == ci["hi"]
        sig = conf["saliency_significance"]["WKS"]
        assert sig["above"] + sig["below"] <= sig["n_scales"] == 10
        assert len(conf["saliency"]["WKS"]["lo"]) == 10
    # the help case: the 3 informative scales are significantly positive, the loud noise scales negative
    sig = suites["help"]["confidence"]["saliency_significance"]["WKS"]
    assert sig["above"] == 3 and sig["below"] >= 1


def test_n_boot_zero_skips_the_bootstrap():
    doc = run_analysis(_collection("help", per_class=6), T=10, n_random=2, n_shapley=0, n_boot=0)
    assert "confidence" not in doc and "claims" not in doc


def test_every_estimate_is_the_suites_own_number(suites):
    """The per-query vectors assembled at the end of run_analysis average to the numbers the suite reports."""
    for doc in suites.values():
        d, rob = doc["confidence"]["differences"], doc["robustness"]
        assert d["random-unweighted"]["estimate"] == pytest.approx(
            rob["random"]["mAP_mean"] - rob["unweighted"]["mAP"], abs=1e-12)
        assert d["crossfold-weighted"]["estimate"] == pytest.approx(
            rob["cross_fold"]["mAP"] - rob["saliency_weighted"]["mAP"], abs=1e-12)
        assert d["hard5_gain"]["estimate"] == pytest.approx(
            rob["saliency_weighted"]["hard5_mAP"] - rob["unweighted"]["hard5_mAP"], abs=1e-12)
        assert d["held_out-unweighted"]["estimate"] == pytest.approx(
            rob["held_out"]["mAP"] - rob["unweighted"]["mAP"], abs=1e-9)  # equal folds: the same mean
        for desc in ("HKS", "WKS"):
            g = doc["scale_groups"][desc]
            assert d[f"{desc} short-full"]["estimate"] == pytest.approx(g["short"]["mAP"] - g["full"]["mAP"],
                                                                         abs=1e-12)
            s = np.asarray(doc["saliency"][desc])
            assert d[f"{desc} mean saliency long"]["estimate"] == pytest.approx(s[7:].mean(), abs=1e-12)
        assert doc["confidence"]["method"]["hard_classes"] == [int(c[1:]) for c in rob["hard5"]]


def test_n_boot_option_is_checked_before_anything_runs(tmp_path):
    from click.testing import CliRunner

    from cli import cli

    for command in (["reproduce", str(tmp_path), "--out", str(tmp_path / "out")], ["analyze", "nothing"]):
        result = CliRunner().invoke(cli, [*command, "--n-boot", "5"])
        assert result.exit_code == 2 and "at least 10" in result.output
    assert "--n-boot" in CliRunner().invoke(cli, ["reproduce", "--help"]).output


def test_the_compact_count_matrix_gives_the_float64_products_bit_for_bit():
    """W is stored as small unsigned counts and multiplied in float64 slices of replicates: the resampled means
    are exactly those of one float64 product over all of W (every slice at least W_ROWS replicates)."""
    from service.analysis.confidence import W_ROWS, Resampler

    rng = np.random.default_rng(2)
    codes = np.repeat(np.arange(60), 20)[rng.permutation(1200)]
    V = rng.random((7, 1200))
    V[2, ::13] = np.nan
    for n_boot in (10, W_ROWS + 1, 1000):
        rs = Resampler(codes, n_boot, bootstrap_rng(5))
        assert rs.W.dtype == np.uint8 and rs.W.shape == (n_boot, 1200)
        finite = np.isfinite(V)
        W = rs.W.astype(np.float64)
        num = W @ np.where(finite, V, 0.0).T
        den = W @ finite.T.astype(np.float64)
        assert np.array_equal(rs.means(V), num / den)
