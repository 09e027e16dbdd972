"""Paper-ready report output: every figure as PNG, PDF and SVG (titles in the captions), tables as booktabs LaTeX
and CSV, a report shaped by the descriptors analysed (an imported D2 gets no HKS/WKS rows), the small-sample warning
and the mesh-quality summary. The pool draws the same files (tests/system/test_report_pool.py); LaTeX escaping and
stored paths are tested without rendering in tests/unit/test_report.py."""

from __future__ import annotations

import copy
import csv
import io
import json
import re
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from service.report import write_report
from service.report.figures import FILES
from tests.unit.test_report import T, make_results, sphere_provider

FORMATS = ("png", "pdf", "svg")


@pytest.fixture(scope="module")
def paper_report(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    write_report(make_results(), out, mesh_provider=sphere_provider())
    return out, (out / "report.md").read_text(encoding="utf-8")


def d2_results(n_classes: int = 4, per_class: int = 5, seed: int = 3) -> dict:
    """A real analysis (the suite) of one imported descriptor "D2" (16 dims on 8 scales): no HKS, no WKS."""
    from service.analysis import Collection
    from service.analysis.suite import run_suite

    rng = np.random.default_rng(seed)
    labels = np.repeat([f"class{k}" for k in range(n_classes)], per_class)
    centres = np.abs(rng.normal(size=(n_classes, 16)))
    X = np.abs(centres[np.repeat(np.arange(n_classes), per_class)] + 0.7 * rng.normal(size=(labels.size, 16)))
    coll = Collection([f"s{i}" for i in range(labels.size)], labels, {"D2": X}, scales={"D2": np.arange(16) // 2})
    return json.loads(json.dumps(run_suite(coll, T=8, n_random=3, n_shapley=4, descriptors=["D2"]).doc))


@pytest.fixture(scope="module")
def d2_report(tmp_path_factory):
    out = tmp_path_factory.mktemp("d2")
    write_report(d2_results(), out)
    return out, (out / "report.md").read_text(encoding="utf-8")


# ---- figures ----------------------------------------------------------------------------------------------------
def test_every_figure_in_three_formats_without_a_baked_in_title(paper_report):
    out, text = paper_report
    for png in FILES.values():
        stem = png.removesuffix(".png")
        data = {ext: (out / "figures" / f"{stem}.{ext}").read_bytes() for ext in FORMATS}
        assert data["png"][:8] == b"\x89PNG\r\n\x1a\n" and data["pdf"][:5] == b"%PDF-"
        svg_text = data["svg"].decode("utf-8")
        ET.fromstring(svg_text)  # well-formed XML
        assert "Fig. " not in svg_text  # the title is in the caption, not in the image (text stays text in SVG)
        assert f"](figures/{stem}.pdf)" in text and f"](figures/{stem}.svg)" in text
    assert re.search(r"^\*\*Figure 4\.\*\* \(a\) WKS class fingerprints", text, re.M)
    assert "Colour limits ±" in text and "98th percentile" in text  # the colour scale is stated in the caption


def test_fig6_is_upright_and_smoothly_shaded(paper_report):
    from service.report.meshfig import project, raster_mesh

    rng = np.random.default_rng(1)
    V = rng.normal(size=(400, 3)) * np.array([0.3, 3.0, 1.0])  # longest extent along the file's y
    p = project(V, upright=True)
    assert np.ptp(p[:, 1]) > 2 * np.ptp(p[:, 0])  # the longest axis is vertical
    tri = np.array([[[0, 0], [1, 0], [0, 1]]], dtype=float)
    colours = np.array([[[1, 0, 0, 1], [0, 0, 1, 1], [0, 1, 0, 1]]], dtype=float)
    img = raster_mesh(tri, colours, np.array([0.0, 0.0]), np.array([1.0, 1.0]), pixels=60)
    inside = img[img[:, :, 3] == 255][:, :3]
    assert len(np.unique(inside, axis=0)) > 100  # interpolated colours, not one flat face colour
    assert img[2, -3, 3] == 0  # outside the triangle: transparent


def test_fig6_grid_is_one_image_with_each_mesh_in_its_cell():
    from service.report.meshfig import mesh_grid_image

    tri = np.array([[[0, 0], [1, 0], [0.5, 1]]], dtype=float)
    red, blue = (np.tile(np.array(c, dtype=float), (1, 3, 1)) for c in ([1, 0, 0, 1], [0, 0, 1, 1]))
    cell = lambda rgba: (tri, rgba, tri[0].min(axis=0), tri[0].max(axis=0))  # noqa: E731
    img = mesh_grid_image([[cell(red), cell(blue)], [cell(blue), cell(red)]], (40, 50))
    assert img.shape == (100, 80, 3) and img.dtype == np.uint8
    assert tuple(img[0, 0]) == (255, 255, 255)  # outside every mesh: the figure's white, no alpha channel
    for (r, c), colour in {(0, 0): (255, 0, 0), (0, 1): (0, 0, 255), (1, 0): (0, 0, 255), (1, 1): (255, 0, 0)}.items():
        centre = img[r * 50 + 30, c * 40 + 20]  # row 0 at the top of the image
        assert tuple(centre) == colour, (r, c, tuple(centre))


def test_heatmap_and_mesh_grid_are_embedded_unresampled(paper_report):
    """Figure 4's PDF holds its (classes x T) cells as the image, Figure 6's one image of the grid (not a raster of
    the panel at the figure's dpi, and not one image per mesh)."""
    out, _ = paper_report
    fig4 = (out / "figures" / "fig4_fingerprints.pdf").read_bytes()
    sizes = re.findall(rb"/Subtype /Image /Width (\d+) /Height (\d+)", fig4)
    assert (str(T).encode(), b"6") in [(w, h) for w, h in sizes]  # 6 classes x T = 32 scales
    fig6 = (out / "figures" / "fig6_wks_vertices.pdf").read_bytes()
    widths = sorted(int(w) for w, _ in re.findall(rb"/Subtype /Image /Width (\d+) /Height (\d+)", fig6))
    assert len(widths) == 2 and widths[-1] > 500  # the grid and the colour bar

# ---- tables -----------------------------------------------------------------------------------------------------
def test_every_table_as_booktabs_latex_and_csv(paper_report):
    out, text = paper_report
    tex = sorted((out / "tables").glob("*.tex"))
    names = {p.stem for p in tex}
    assert {"table1_sensitivity", "table2_retrieval", "table3_scale_groups", "table4_pairs", "table5_robustness",
            "table6_per_class", "setup"} <= names
    assert names == {p.stem for p in (out / "tables").glob("*.csv")}
    md_tables = len(re.findall(r"^\|( ?:?-{3,}:? ?\|)+$", text, flags=re.M))
    assert len(tex) == md_tables  # every table of report.md, none twice
    retrieval = (out / "tables" / "table2_retrieval.tex").read_text()
    assert retrieval.count("\\toprule") == retrieval.count("\\midrule") == retrieval.count("\\bottomrule") == 1
    assert "\\begin{tabular}{lrrrrrr}" in retrieval and "WKS saliency-weighted &" in retrieval
    rows = list(csv.reader(io.StringIO((out / "tables" / "table2_retrieval.csv").read_text())))
    assert rows[0] == ["Method", "mAP", "paper", "P@5", "paper", "Top-1", "paper"]
    assert ["WKS", "0.800 [0.780, 0.820]", "0.810"] == rows[[r[0] for r in rows].index("WKS")][:3]
    sens = (out / "tables" / "table1_sensitivity.tex").read_text()
    assert "$\\Delta$" in sens and "Δ" not in sens  # pdflatex-safe


# ---- a report that fits the descriptors analysed ------------------------------------------------------------------
def test_an_imported_descriptor_gets_its_own_report(d2_report):
    out, text = d2_report
    assert text.startswith("# ScaleScope report: D2")
    assert "are not evaluated" not in text and "n/a" not in text.split("## Figures")[0]
    assert "Figure 4: D2 class fingerprints" in text and "WKS class fingerprints" not in text
    assert "## Table 1" not in text  # sensitivity is HKS/WKS only: named once under Not applicable
    na = text.split("## Not applicable")[1]
    assert "Table 1 (sensitivity to K and T)" in na and "Figure 6 (Per-vertex WKS)" in na
    assert text.count("## Not applicable") == 1 and text.count("**Not applicable** to D2") == 1
    table2 = text.split("## Table 2")[1].split("\n## ")[0]
    assert "| HKS |" not in table2 and "paper" not in table2 and "| D2 |" in table2
    assert "| HKS |" not in text.split("## Table 3")[1].split("\n## ")[0]
    assert not (out / "figures" / "fig6_wks_vertices.png").exists()
    assert "paper" not in (out / "tables" / "table6_per_class.csv").read_text().splitlines()[0]


def test_small_sample_warning_opens_the_report(d2_report, paper_report):
    _, text = d2_report
    first = text.split("\n\n")[1]
    assert first.startswith("> **Small sample: 4 classes, 5 shapes per class") and "20 shapes" in first
    assert text.index("Small sample") < text.index("**Summary.**")
    _, paper_text = paper_report  # 6 classes of 20 in make_results: few classes also warns
    assert "Small sample: 6 classes" in paper_text.split("**Summary.**")[0]
    big = make_results(classes=[f"c{i}" for i in range(30)])
    big["n_shapes"] = 600
    from service.report.summary import small_sample_warning

    assert small_sample_warning(big) == []


def _quality(flagged_map=0.25, clean_map=0.5, lo=-0.3, hi=-0.2) -> dict:
    return {"n_shapes": 600, "n_flagged": 225, "counts": {"crack": 75, "fin": 75, "duplicate_faces": 75},
            "shapes": {"T1.obj": ["crack"]}, "repaired": {"T2.obj": {"weld": 3}},
            "laplacian": {"cotan": 590, "robust": 10},
            "retrieval": {"descriptor": "WKS", "flagged": {"mAP": flagged_map, "n": 225},
                          "clean": {"mAP": clean_map, "n": 375},
                          "difference": {"estimate": flagged_map - clean_map, "lo": lo, "hi": hi}}}


def test_quality_summary_in_the_opening(tmp_path):
    from service.report.summary import quality_paragraph

    results = make_results()
    results["quality"] = _quality()
    write_report(results, tmp_path)
    text = (tmp_path / "report.md").read_text()
    opening = text.split("## Setup")[0]
    assert "**Mesh quality.** 225 of 600 shapes carry defects (crack 75, duplicate_faces 75, fin 75)" in opening
    assert "1 were repaired" in opening and "cotan on 590, robust on 10" in opening
    assert "mean AP 0.250 over the 225 flagged shapes against 0.500 over the other 375" in opening
    assert "[-0.300, -0.200]: the flagged shapes are retrieved worse than the rest" in opening
    undecided = quality_paragraph({"quality": _quality(0.49, 0.5, -0.05, 0.03)})[0]
    assert "no difference can be told at this sample size" in undecided
    assert quality_paragraph({}) == [] and quality_paragraph({"quality": None}) == []
    clean = copy.deepcopy(_quality())
    clean.update(n_flagged=0, counts={}, retrieval={"descriptor": "WKS", "flagged": {"mAP": None, "n": 0},
                                                     "clean": {"mAP": 0.5, "n": 600},
                                                     "difference": {"estimate": None, "lo": None, "hi": None}})
    assert "No shape is flagged" in quality_paragraph({"quality": clean})[0]


# ---- stored names and paths ---------------------------------------------------------------------------------------
