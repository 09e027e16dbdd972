"""The report: tables beside the paper's numbers, claim verdicts that follow the numbers, legible PNG figures."""

from __future__ import annotations

import copy
import re
import struct
from pathlib import Path

import numpy as np
import pytest
from matplotlib import image as mpimg

from service.errors import AnalysisError
from service.report import paper, write_report
from service.report.claims import CLAIM_IDS, CLAIMS, evaluate_claims, fmt, group_slices, lookup
from service.report.figures import percentile_normalise, scale_indices
from service.report.markdown import render_markdown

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


@pytest.fixture(scope="module")
def rendered(tmp_path_factory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("report")
    path = write_report(make_results(), out, mesh_provider=sphere_provider())
    return out, path.read_text(encoding="utf-8")


def _verdict(results: dict, key: str) -> str:
    return {v.key: v.verdict for v in evaluate_claims(results)}[key]


# ---- the report text --------------------------------------------------------------------------------------------
def test_report_has_every_table_and_the_paper_numbers(rendered):
    out, text = rendered
    assert (out / "report.md").is_file()
    for n in range(1, 7):
        assert re.search(rf"^## Table {n}: ", text, re.M), f"Table {n} missing"
    # One number from each paper table and the text figures.
    for needle in ("-0.272", "+0.089", "0.714", "0.867", "0.836", "0.348", "0.534", "0.043", "0.487",
                   "0.804 ± 0.017", "0.509 ± 0.020", "0.667", "0.431", "0.588", "0.395",
                   "0.341", "0.479", "0.0550", "0.0004", "+0.156", "-0.528"):
        assert needle in text, needle
    assert "Skipped" not in text.split("## Figures")[0]  # a complete results document skips no table


def test_measured_values_sit_beside_paper_values(rendered):
    _, text = rendered
    wks_row = next(line for line in text.splitlines() if line.startswith("| WKS | 0.800"))
    assert wks_row.split("|")[1:-1] == [" WKS ", " 0.800 [0.780, 0.820] ", " 0.810 ", " 0.900 ", " 0.930 ",
                                        " 0.930 ", " 0.962 "]  # the interval sits in the measured cell
    sens = next(line for line in text.splitlines() if line.startswith("| 100 | 16 |"))
    assert sens.rstrip().endswith("| -0.272 |") and "| -0.001 |" in sens


def test_class_names_are_matched_to_the_paper_spelling(rendered):
    _, text = rendered
    dino = next(line for line in text.splitlines() if "| dino_ske |" in line and line.startswith("| Hard"))
    cells = [c.strip() for c in dino.split("|")[1:-1]]
    assert cells[1] == "dino_ske" and cells[3] == "0.364" and cells[5] == "0.431" and cells[7] == "0.588"
    table6 = text.split("## Table 6")[1]
    camel = next(line for line in table6.splitlines() if "| camel |" in line)
    assert [c.strip() for c in camel.split("|")[1:-1]][3::2] == ["—", "—", "—"]
    pair = next(line for line in text.splitlines() if "| dinosaur | dino_ske |" in line)
    assert "| 0.600 | 0.534 | 0.040 | 0.043 |" in pair


def test_report_lists_each_claim_with_a_verdict(rendered):
    _, text = rendered
    for claim in ("Short scales dominate", "Long scales are harmful", "WKS outperforms HKS",
                  "Concatenating HKS and WKS", "Saliency weighting improves", "Random non-negative",
                  "Cross-fold weighted retrieval"):
        line = next(line for line in text.splitlines() if claim in line and line.startswith("- **"))
        assert line.startswith("- **REPRODUCED**"), line
    assert "inside (-0.02, 0.02)" in text  # the thresholds are stated
    for key in CLAIM_IDS:
        assert f"`{key}`" in text
    assert text.index("**Summary.** Of the paper's") < text.index("## Setup")  # the summary opens the report


def test_figures_are_linked_relatively(rendered):
    out, text = rendered
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    assert sorted(links) == sorted(f"figures/{n}" for n in ("fig2_pr.png", "fig3_saliency.png",
                                                            "fig4_fingerprints.png", "fig5_overlap.png",
                                                            "fig6_wks_vertices.png"))
    assert all((out / link).is_file() for link in links)


# ---- the figures ------------------------------------------------------------------------------------------------
def _png_size(path: Path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n", f"{path.name} is not a PNG"
    return struct.unpack(">II", head[16:24])


@pytest.mark.parametrize("name", ["fig2_pr.png", "fig3_saliency.png", "fig4_fingerprints.png",
                                  "fig5_overlap.png", "fig6_wks_vertices.png"])
def test_figures_are_non_trivial_pngs(rendered, name):
    out, _ = rendered
    path = out / "figures" / name
    width, height = _png_size(path)
    assert width >= 600 and height >= 400  # ~130 dpi: legible, not a thumbnail
    pixels = mpimg.imread(path)[::3, ::3, :3]  # subsampled: enough to tell content from blank
    assert pixels.std() > 0.05  # not blank
    assert len(np.unique((pixels * 255).astype(np.uint8).reshape(-1, 3), axis=0)) > 50  # real content, colours


def test_fig6_shows_the_wks_pattern_per_scale():
    # Percentile normalisation: 5th percentile -> 0, 95th -> 1, clipped; a constant field is mid-grey.
    values = np.linspace(0, 100, 101)
    norm = percentile_normalise(values)
    assert norm[0] == 0 and norm[-1] == 1 and np.isclose(norm[50], 0.5)
    assert np.all(percentile_normalise(np.ones(7)) == 0.5)
    assert scale_indices(32) == (2, 15, 28) and scale_indices(64) == (4, 30, 56)


# ---- robustness to missing keys ---------------------------------------------------------------------------------
def test_missing_optional_keys_skip_their_part_with_a_note(tmp_path):
    results = make_results(seed=3)
    del results["overlap"], results["pr_curves"], results["sensitivity"], results["shapley"]
    path = write_report(results, tmp_path)  # no mesh_provider: fig 6 skipped
    text = path.read_text()
    assert "## Table 1: skipped" in text and "`sensitivity`" in text
    assert "## Table 4: skipped" in text and "`overlap`" in text
    assert "Figure 6: no mesh_provider" in text
    assert not (tmp_path / "figures" / "fig2_pr.png").exists()
    assert (tmp_path / "figures" / "fig3_saliency.png").is_file()
    assert "## Table 2: retrieval" in text and "## Table 6: per-class" in text
    assert "NOT EVALUATED" not in text  # the claims rest on the confidence section, which is complete
    del results["confidence"]["quantities"]["similarity_predicts_confusion"]
    text = write_report(results, tmp_path).read_text()
    line = next(line for line in text.splitlines() if "`similarity_predicts_confusion` —" in line)
    assert line.startswith("- **NOT EVALUATED**")


def test_an_empty_results_document_still_gives_a_report(tmp_path):
    text = write_report({}, tmp_path).read_text()
    assert text.count(": skipped") == 6
    assert text.count("**NOT EVALUATED**") == len(evaluate_claims({}))


def test_a_non_mapping_is_a_typed_error(tmp_path):
    with pytest.raises(AnalysisError, match="mapping"):
        write_report([1, 2, 3], tmp_path)


def _fig6_only(results: dict) -> dict:
    """Just the keys Figure 6 reads (class ranking and confusions), so the other figures are skipped: fast."""
    return {"config": results["config"], "class_order": results["class_order"], "per_class": results["per_class"],
            "overlap": {"top_pairs": results["overlap"]["top_pairs"]}}


def test_a_bad_mesh_provider_costs_one_row_not_the_figure(tmp_path):
    good = sphere_provider()

    def provider(cls):
        if cls == "flamingo":  # the easiest class: wrong wks shape
            v, f, w = good(cls)
            return v, f, w[:-1]
        return good(cls)

    text = write_report(_fig6_only(make_results()), tmp_path, mesh_provider=provider).read_text()
    assert (tmp_path / "figures" / "fig6_wks_vertices.png").is_file()
    assert "row 'easy' skipped" in text and "wks must be (n, T)" in text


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
@pytest.mark.shared
def test_fig6_on_real_shrec11_meshes(tmp_path):
    """Figure 6 from real meshes and their real per-vertex WKS (K=100, T=32), via the workers' (Mesh, wks) form."""
    import csv

    from service.descriptors import DescriptorParams, per_vertex
    from service.mesh import load_mesh
    from service.spectrum import compute_spectrum
    from tests.helpers import shared_dataset

    root = shared_dataset("shrec11-simplified")
    with open(root / "labels.csv", newline="") as fh:
        first = {}
        for row in csv.DictReader(fh):
            first.setdefault(row["class"], row["file"])
    params = DescriptorParams("WKS", K=100, T=T)

    def provider(cls: str):
        if cls not in first:
            return None
        mesh = load_mesh(root / first[cls])
        return mesh, per_vertex(compute_spectrum(mesh, 100), params)

    results = _fig6_only(make_results(classes=["dino_ske", "ants", "dinosaur", "camel", "two_balls", "flamingo"]))
    text = write_report(results, tmp_path, mesh_provider=provider).read_text()
    png = tmp_path / "figures" / "fig6_wks_vertices.png"
    assert "figures/fig6_wks_vertices.png" in text and "row '" not in text  # all three rows drawn
    pixels = mpimg.imread(png)[::3, ::3, :3]
    assert pixels.std() > 0.05


def test_beyond_the_paper_sections(rendered):
    _, text = rendered
    section = text.split("## Beyond the paper")[1].split("## Figures")[0]
    assert "Shapley values of the WKS scales" in section and "(equal)" in section
    assert "Pairwise masking interactions of the WKS scales" in section and "496 pairs" in section
    assert section.count("| short |") == 1 and "| scale i | scale j | I_ij |" in section
    assert "analysis time | 1.5 s" in text


def test_shapley_sum_mismatch_is_reported():
    results = make_results()
    results["shapley"]["WKS"]["mAP_none"] = 0.2
    text = render_markdown(results, evaluate_claims(results), [])
    assert "(NOT equal)" in text


def test_untrusted_class_names_cannot_break_a_table(tmp_path):
    """A label with '|' or a line break stays one cell of one row in every table of the report."""
    hostile = ["ant | bee", "cat\nrow", "dog\\| x", *CLASSES[3:]]
    text = write_report(make_results(classes=hostile), tmp_path).read_text()
    lines = text.splitlines()
    expected, checked = None, 0
    for i, line in enumerate(lines):
        if not line.startswith("| "):
            expected = None
            continue
        cells = re.sub(r"\\.", "", line).count(" | ")  # separators that are not escaped
        if expected is None:  # a table's header: its alignment row follows
            assert re.match(r"^\| :?-+:? \|", lines[i + 1]), line
            expected = cells
        assert cells == expected, line
        checked += 1
    assert checked > 50
    assert "ant \\| bee" in text and "cat row" in text and "dog\\\\\\| x" in text


def test_a_large_collection_report_has_bounded_figures_and_exact_pair_ranks(tmp_path):
    """600 classes: Figure 4 draws the 50 hardest and 50 easiest rows (its height does not grow with the
    classes), and a bounded overlap.pairs list (service.analysis.overlap) ranks pairs among ALL pairs."""
    from service.report.figures import FIG4_MAX_ROWS

    classes = CLASSES + [f"k{i:04d}" for i in range(594)]
    results = make_results(classes=classes)
    listed = [p for p in results["overlap"]["pairs"] if p["confusion"] > 0][:500]
    total = len(results["overlap"]["pairs"])
    results["overlap"].update(pairs=listed, pairs_total=total, pairs_listed=len(listed), n_pairs=total,
                              closest_quartile_max_distance=0.1, farthest_quartile_min_distance=0.3)
    out = tmp_path / "big"
    text = write_report(results, out).read_text()
    width, height = _png_size(out / "figures" / "fig4_fingerprints.png")
    small = tmp_path / "small"
    write_report(make_results(classes=classes[:FIG4_MAX_ROWS]), small)
    assert _png_size(small / "figures" / "fig4_fingerprints.png")[1] == pytest.approx(height, rel=0.05)
    assert (out / "figures" / "fig5_overlap.png").is_file()
    pair = next(line for line in text.splitlines() if "| dinosaur | dino ske |" in line)  # the paper's rows
    rank = sum(p["confusion"] > 0.6 for p in listed) + 1
    assert pair.rstrip().endswith(f"| {rank} of {total} |")


def test_a_primary_other_than_wks_gets_its_own_weighted_column_and_curve(tmp_path):
    """Table 6 and Figure 2 follow the analysis' primary descriptor: with primary HKS the weighted column is
    HKS-weighted (measured values, not n/a) and Figure 2 draws the HKS saliency-weighted curve."""
    import json

    from service.analysis.suite import run_suite
    from tests.unit.test_analysis_data import make_collection

    coll = make_collection(n_classes=6, per_class=8, T=8, seed=5, noise=0.8)
    doc = json.loads(json.dumps(run_suite(coll, T=8, n_random=3, n_shapley=4, primary="HKS").doc))
    assert doc["descriptors"]["primary"] == "HKS" and "HKS saliency-weighted" in doc["pr_curves"]
    text = (tmp_path / "report.md").read_text() if write_report(doc, tmp_path) else ""
    table6 = text.split("## Table 6")[1].split("\n## ")[0]
    assert "under HKS" in table6 and "| HKS-weighted | paper |" in table6 and "WKS-weighted" not in table6
    hardest = next(line for line in table6.splitlines() if line.startswith("| Hard"))
    cells = [c.strip() for c in hardest.split("|")[1:-1]]
    assert cells[6] not in ("n/a", "—") and float(cells[6]) == pytest.approx(
        doc["per_class"][cells[1]]["HKS-weighted"], abs=5e-4)
    assert "This analysis' curves: HKS, WKS, HKS+WKS, HKS saliency-weighted." in text
    assert "without a curve" not in text
