"""The report: tables beside the paper's numbers, claim verdicts that follow the numbers, legible PNG figures."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from service.errors import AnalysisError
from service.report import media_type, paper, path_stored_name, stored_name_path, write_report
from service.report.claims import CLAIM_IDS, CLAIMS, evaluate_claims, fmt, group_slices, lookup
from service.report.figures import percentile_normalise, robust_limit, scale_indices
from service.report.markdown import render_markdown
from service.report.tables import Table, latex_cell, to_latex

CLASSES = ["dino_ske", "ants", "dinosaur", "camel", "two_balls", "flamingo"]  # hardest first; camel not in paper
T = 32


def make_results(seed: int = 0, classes: list[str] = CLASSES, T: int = T) -> dict:
    """A complete, realistic results document with random numbers: paper-like structure, every key present."""
    rng = np.random.default_rng(seed)
    n = len(classes)
    sl = group_slices(T)
    saliency = {}
    for desc in ("HKS", "WKS"):
        s = rng.normal(0, 0.002, T)
        s[sl["short"]] += 0.01  # short scales help, long scales hurt: the paper's shape
        s[sl["long"]] -= 0.006
        saliency[desc] = s.tolist()

    def metrics(m: float) -> dict:
        return {"mAP": m, "P@5": min(1.0, m + 0.1), "Top-1": min(1.0, m + 0.13)}

    scale_groups = {
        d: {"short": metrics(base - 0.01), "mid": metrics(base - 0.1), "long": metrics(base - 0.35),
            "full": metrics(base)}
        for d, base in (("HKS", 0.70 + rng.uniform(0, 0.02)), ("WKS", 0.80 + rng.uniform(0, 0.02)))
    }
    wks_map = np.sort(rng.uniform(0.35, 1.0, n))  # hardest first, as CLASSES is ordered
    per_class = {
        c: {"HKS": float(rng.uniform(0.3, 0.9)), "WKS": float(w), "WKS-weighted": float(min(1.0, w + 0.1))}
        for c, w in zip(classes, wks_map, strict=False)
    }
    pairs = []
    for i in range(n):
        for j in range(i + 1, n):
            d = float(rng.uniform(0.03, 0.4))
            pairs.append({"a": classes[i], "b": classes[j], "distance": d,
                          "confusion": float(max(0.0, 0.5 - d + rng.normal(0, 0.05)))})
    pairs[1] = {"a": "dinosaur", "b": "dino_ske", "distance": 0.04, "confusion": 0.6}  # the paper's top pair
    top_pairs = sorted(pairs, key=lambda p: -p["confusion"])[:10]
    prs = {}
    for method, m in (("HKS", 0.7), ("WKS", 0.8), ("HKS+WKS", 0.75), ("WKS saliency-weighted", 0.86)):
        recall = np.linspace(0, 1, 21)
        prs[method] = {"recall": recall.tolist(), "precision": (1 - (1 - m) * 2 * recall**2).clip(0, 1).tolist()}
    return {
        "config": {"K": 100, "T": T, "hks_c": "4pi2", "solver": "scipy-eigsh", "versions": {"numpy": "2.x"},
                   "dataset": "fake", "n_shapes": 20 * n, "n_classes": n},
        "retrieval": {"HKS": metrics(0.70), "WKS": metrics(0.80), "HKS+WKS": metrics(0.75),
                      "WKS saliency-weighted": metrics(0.86)},
        "pr_curves": prs,
        "saliency": saliency,
        "scale_groups": scale_groups,
        "fingerprints": {"WKS": {c: rng.normal(0, 0.02 * (1 - w), T).tolist()
                                 for c, w in zip(classes, wks_map, strict=False)}},
        "class_order": list(classes),
        "overlap": {"n_pairs": len(pairs), "pearson": {"r": 0.31, "p": 1e-5}, "spearman": {"rho": 0.52, "p": 2e-9},
                    "top_quartile_confusion": 0.21, "bottom_quartile_confusion": 0.003, "top_pairs": top_pairs,
                    "pairs": pairs},
        "robustness": {
            "hard5": classes[:5],
            "unweighted": {"mAP": 0.80, "hard5_mAP": 0.52},
            "random": {"mAP_mean": 0.79, "mAP_std": 0.01, "hard5_mean": 0.50, "hard5_std": 0.02},
            "cross_fold": {"mAP": 0.855, "hard5_mAP": 0.66},
            "saliency_weighted": {"mAP": 0.86, "hard5_mAP": 0.67},
            "held_out": {"mAP": 0.84, "hard5_mAP": 0.63},
            "gain_vs_baseline_spearman": {"rho": -0.9, "p": 0.004},
        },
        "per_class": per_class,
        "sensitivity": [{"K": K, "T": t, "HKS_delta": float(rng.normal(0, 0.02)),
                         "WKS_delta": 0.0 if (K, t) == (100, 32) else float(rng.normal(0, 0.05))}
                        for K in (50, 100, 150) for t in (16, 32, 64)],
        "shapley": {"WKS": _shapley(rng, T)},
        "interactions": {"WKS": _interactions(rng, T)},
        "timings": {"terms": 0.4, "saliency": 1.1},
        "notes": ["fake results for the report tests"],
        "confidence": _confidence(saliency),
    }


def _confidence(saliency: dict) -> dict:
    """A confidence section whose every claim quantity lies clearly on the paper's side of its rule."""
    quantities = {}
    for c in CLAIMS:
        sign = -1.0 if c.op == "<" else 1.0
        centre = 0.0 if c.op == "equiv" else c.threshold + sign * max(0.1, abs(c.threshold) * 0.5)
        half = (c.threshold / 2) if c.op == "equiv" else max(0.05, abs(c.threshold) * 0.25)
        quantities[c.key] = {"estimate": centre, "lo": centre - half * 0.9, "hi": centre + half * 0.9}
    bands = {d: {"lo": (np.asarray(s) - 0.002).tolist(), "hi": (np.asarray(s) + 0.002).tolist()}
             for d, s in saliency.items()}
    return {"method": {"n_boot": 1000, "seed": 0}, "quantities": quantities, "saliency": bands,
            "retrieval": {"WKS": {"mAP": {"lo": 0.78, "hi": 0.82}}},
            "saliency_significance": {"WKS": {"alpha": 0.05, "n_scales": T, "above": 9, "below": 4}},
            "differences": {"WKS-HKS": {"estimate": 0.1, "lo": 0.05, "hi": 0.15, "p": 0.001}},
            "overlap": {"n_classes": 6, "spearman": {"estimate": 0.5, "lo": 0.2, "hi": 0.7}}}


def _shapley(rng, T: int) -> dict:
    phi = rng.normal(0.01, 0.01, T)
    return {"values": phi.tolist(), "stderr": np.full(T, 0.002).tolist(), "n_permutations": 200,
            "sum": float(phi.sum()), "mAP_full": 0.05 + float(phi.sum()), "mAP_none": 0.05}


def _interactions(rng, T: int) -> dict:
    M = rng.normal(0, 0.001, (T, T))
    M = np.triu(M, 1) + np.triu(M, 1).T
    I, J = np.triu_indices(T, 1)
    order = np.argsort(-np.abs(M[I, J]))[:10]
    return {"n_pairs": int(I.size), "matrix": M.tolist(),
            "strongest": [{"i": int(I[k]), "j": int(J[k]), "interaction": float(M[I[k], J[k]])} for k in order]}


def sphere_provider(T: int = T):
    """mesh_provider over a real triangulated sphere (trimesh) with a smooth per-vertex field per scale."""
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=2)
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    scales = np.arange(T)[None, :]
    wks = np.cos(v[:, :1] * (1 + scales / 4.0)) + v[:, 1:2] * 0.3  # (n, T): spatial pattern changes with scale

    def provide(cls: str):
        return None if cls == "camel" else (v, f, wks)

    return provide


def _verdict(results: dict, key: str) -> str:
    return {v.key: v.verdict for v in evaluate_claims(results)}[key]


# ---- the report text --------------------------------------------------------------------------------------------


# ---- the figures ------------------------------------------------------------------------------------------------


def test_fig6_shows_the_wks_pattern_per_scale():
    # Percentile normalisation: 5th percentile -> 0, 95th -> 1, clipped; a constant field is mid-grey.
    values = np.linspace(0, 100, 101)
    norm = percentile_normalise(values)
    assert norm[0] == 0 and norm[-1] == 1 and np.isclose(norm[50], 0.5)
    assert np.all(percentile_normalise(np.ones(7)) == 0.5)
    assert scale_indices(32) == (2, 15, 28) and scale_indices(64) == (4, 30, 56)


# ---- robustness to missing keys ---------------------------------------------------------------------------------


def test_an_empty_results_document_still_gives_a_report(tmp_path):
    text = write_report({}, tmp_path).read_text()
    assert text.count(": skipped") == 6
    assert text.count("**NOT EVALUATED**") == len(evaluate_claims({}))


def test_a_non_mapping_is_a_typed_error(tmp_path):
    with pytest.raises(AnalysisError, match="mapping"):
        write_report([1, 2, 3], tmp_path)


# ---- verdicts follow the numbers --------------------------------------------------------------------------------
def _set(results: dict, path: str, value) -> dict:
    out = copy.deepcopy(results)
    *head, last = path.split(".")
    node = out
    for part in head:
        node = node[part]
    node[last] = value
    return out


@pytest.mark.parametrize("claim", CLAIM_IDS)
def test_a_verdict_follows_its_interval(claim):
    base = make_results(seed=1)
    assert _verdict(base, claim) == "REPRODUCED"
    spec = next(c for c in CLAIMS if c.key == claim)
    if spec.op == "equiv":
        outside = {"estimate": 3 * spec.threshold, "lo": 2 * spec.threshold, "hi": 4 * spec.threshold}
    else:
        sign = 1.0 if spec.op == "<" else -1.0  # the other side of the threshold
        outside = {"estimate": spec.threshold + sign * 0.2, "lo": spec.threshold + sign * 0.2 - 0.05,
                   "hi": spec.threshold + sign * 0.2 + 0.05}
    straddle = {"estimate": spec.threshold, "lo": spec.threshold - 0.01, "hi": spec.threshold + 0.01}
    assert _verdict(_set(base, f"confidence.quantities.{claim}", outside), claim) == "CONTRADICTED"
    assert _verdict(_set(base, f"confidence.quantities.{claim}", straddle), claim) == "INCONCLUSIVE"
    assert _verdict(_set(base, f"confidence.quantities.{claim}", None), claim) == "NOT EVALUATED"


def test_results_without_confidence_are_not_evaluated_not_guessed():
    results = make_results()
    del results["confidence"]
    verdicts = evaluate_claims(results)
    assert {v.verdict for v in verdicts} == {"NOT EVALUATED"} and "confidence" in verdicts[0].evidence


def test_flipped_verdict_shows_in_the_report():
    results = _set(make_results(), "confidence.quantities.wks_beats_hks", {"estimate": -0.1, "lo": -0.15,
                                                                              "hi": -0.05})
    text = render_markdown(results, evaluate_claims(results), [])  # text only: no figures needed
    line = next(line for line in text.splitlines() if "WKS outperforms HKS" in line)
    assert line.startswith("- **CONTRADICTED** `wks_beats_hks`")
    assert "fail (CONTRADICTED: `wks_beats_hks`)" in text.split("## Setup")[0]


def test_the_paper_contradicting_itself_is_checked_both_ways_and_said():
    text = render_markdown(make_results(), evaluate_claims(make_results()), [])
    for key in ("hks_short_scales_strong", "hks_relies_on_mid_range"):
        section = text.split(f"`{key}`")[1].split("\n- **")[0]
        assert "The paper states both" in section


# ---- helpers ----------------------------------------------------------------------------------------------------
def test_paper_tables_are_complete_and_names_map():
    assert len(paper.SENSITIVITY) == 9 and paper.SENSITIVITY[(100, 32)] == {"HKS": 0.0, "WKS": 0.0}
    assert paper.per_class("dino_ske")["WKS"] == 0.431 and paper.per_class("two_balls")["HKS"] == 0.727
    assert paper.per_class("camel") is None
    assert paper.pair("dino_ske", "dinosaur") == (0.534, 0.043)
    assert round(paper.HARD5_WEIGHTED - paper.HARD5_UNWEIGHTED, 3) == paper.HARD5_GAIN
    hard = [paper.PER_CLASS[c]["WKS"] for c in paper.PER_CLASS_HARD]
    assert round(float(np.mean(hard)), 3) == paper.HARD5_UNWEIGHTED  # Table 6 agrees with the text


def test_group_slices_and_formatting():
    assert group_slices(32) == {"short": slice(0, 11), "mid": slice(11, 22), "long": slice(22, 32)}
    assert fmt(-0.00001, signed=True) == "+0.000" and fmt(-0.0001) == "0.000" and fmt(None) == "n/a"
    assert fmt(0.0291, signed=True) == "+0.029"
    assert lookup({"a": {"P@5": 1}}, "a.P@5") == 1


# ---- real SHREC'11 meshes ---------------------------------------------------------------------------------------


def test_shapley_sum_mismatch_is_reported():
    results = make_results()
    results["shapley"]["WKS"]["mAP_none"] = 0.2
    text = render_markdown(results, evaluate_claims(results), [])
    assert "(NOT equal)" in text


def test_robust_colour_limit_is_not_set_by_one_cell():
    rng = np.random.default_rng(0)
    F = rng.normal(0, 0.01, (30, 32))
    F[3, 4] = 5.0  # one extreme cell, 500 x the others
    vmax, clipped = robust_limit(F)
    assert vmax < 0.05 and clipped >= 1
    assert robust_limit(np.zeros((3, 4)))[0] == 1.0  # all-zero: a usable range, no division by zero
    assert robust_limit(np.full((2, 2), np.nan)) == (1.0, 0)


def test_latex_cells_escape_what_latex_would_interpret():
    assert latex_cell("dino_ske 50% & #1 {x} ~ ^ \\") == (
        "dino\\_ske 50\\% \\& \\#1 \\{x\\} \\textasciitilde{} \\textasciicircum{} \\textbackslash{}")
    assert latex_cell("0.80 ± 0.02 — `n/a`") == "0.80 $\\pm$ 0.02 --- n/a"
    assert latex_cell("p < 1e-12") == "p $<$ 1e-12"
    doc = to_latex(Table("t", ("a", "b"), (("x\ny", "1"),), "lr"))
    assert "x y & 1 \\\\" in doc  # a line break inside a cell cannot end the row


def test_report_paths_are_validated_strictly():
    assert path_stored_name("figures/fig2_pr.pdf") == "fig2_pr.pdf"
    assert path_stored_name("tables/table2_retrieval.tex") == "tables/table2_retrieval.tex"
    for bad in ("figures/../secret.png", "figures/a/b.png", "tables/x.exe", "figures/x.tex", "/etc/passwd",
                "figures/.png", "tables/..csv", "figures/fig2_pr.png/", "FIGURES/x.png", "", "tables/x.csv\n",
                "figures/x%2e.png", "figures/" + "a" * 300 + ".png"):
        assert path_stored_name(bad) is None, bad
    assert stored_name_path("fig2_pr.png") == "figures/fig2_pr.png"
    assert stored_name_path("tables/t.csv") == "tables/t.csv"
    assert media_type("figures/a.svg") == "image/svg+xml" and media_type("tables/a.tex") == "application/x-tex"

