"""Whole reports rendered (report.md, every figure, tables) from seeded results documents: the tables, the paper
numbers beside the measured ones, verdicts, bounded figures for large collections, hostile class names. The tables'
and verdicts' own logic is tested without rendering in tests/unit/test_report.py."""

from __future__ import annotations

import re
import struct
from pathlib import Path

import numpy as np
import pytest
from matplotlib import image as mpimg

from service.report import write_report
from service.report.claims import CLAIM_IDS
from tests.unit.test_report import CLASSES, T, make_results, sphere_provider


@pytest.fixture(scope="module")
def rendered(tmp_path_factory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("report")
    path = write_report(make_results(), out, mesh_provider=sphere_provider())
    return out, path.read_text(encoding="utf-8")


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


def test_beyond_the_paper_sections(rendered):
    _, text = rendered
    section = text.split("## Beyond the paper")[1].split("## Figures")[0]
    assert "Shapley values of the WKS scales" in section and "(equal)" in section
    assert "Pairwise masking interactions of the WKS scales" in section and "496 pairs" in section
    assert section.count("| short |") == 1 and "| scale i | scale j | I_ij |" in section
    assert "analysis time | 1.5 s" in text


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

