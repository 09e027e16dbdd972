"""The paper's Figures 2-6 drawn from a results document, each as PNG, PDF and SVG (matplotlib, no display).

Figures are built on :class:`matplotlib.figure.Figure` directly (never pyplot), so rendering uses the Agg canvas
whatever backend is configured and leaves no global figure state behind. A figure whose inputs are missing is
skipped and the reason returned, never raised. Titles live in the captions (the report's text), not in the image,
so a figure goes into a paper under the paper's own caption; panels carry only their letter and axis labels.
Dense artists (heatmap, scatter of many pairs, shaded meshes) are rasterised inside the PDF and SVG, so those files
stay small and open fast; text, axes and curves stay vector.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib import rc_context
from matplotlib.figure import Figure

from service.report import paper, pdffont
from service.report.claims import (
    MissingResult,
    confidence_part,
    group_slices,
    lookup,
    number,
    retrieval_number,
    vector,
)
from service.report.meshfig import MeshProvider, Skip, draw_mesh, fig6_draw, fig6_meshes, percentile_normalise
from service.report.pdffont import lean_font_subsets
from service.report.pngfast import encode_png, fast_png_images
from service.report.textlayout import shared_text_layout

__all__ = ["FORMATS", "FigureOutcome", "MeshProvider", "draw_mesh", "percentile_normalise", "render_figures"]

DPI = 130
STYLE = {
    "font.size": 10,
    "axes.titlesize": 11,
    "axes.labelsize": 10,
    "xtick.labelsize": 9,
    "ytick.labelsize": 9,
    "legend.fontsize": 9,
    "figure.titlesize": 12,
    "pdf.fonttype": 42,  # TrueType in the PDF: text a journal's production can edit and search
    "svg.fonttype": "none",  # text as text in the SVG (smaller, selectable), not glyph paths
    "svg.hashsalt": "scalescope",  # stable element ids: the same results give the same SVG bytes
    # Unhinted glyphs, as PDF and SVG draw them: text is measured and rasterised ~30 % faster (FreeType's hinting
    # pass per glyph and per measure), and the PNG's text lays out as the vector formats' does
    "text.hinting": "no_hinting",
    # No layout engine unless a figure asks for one (set_layout_engine(None) in _save must leave none)
    "figure.autolayout": False,
    "figure.constrained_layout.use": False,
}
FORMATS = ("png", "pdf", "svg")  # every figure in each; the PNG is the one report.md and the dashboard show
_NO_DATE = {"pdf": {"CreationDate": None}, "svg": {"Date": None}, "png": {}}
PR_METHODS = ("HKS", "WKS", "HKS+WKS", "WKS saliency-weighted")
METHOD_COLOURS = {"HKS": "#d95f02", "WKS": "#1b9e77", "HKS+WKS": "#7570b3", "WKS saliency-weighted": "#e7298a"}
DESC_COLOURS = {"HKS": "#d95f02", "WKS": "#1b9e77"}
GROUP_SHADES = {"short": "#e8f1fa", "mid": "#f5f5f5", "long": "#fbeaea"}

@dataclass(frozen=True)
class FigureOutcome:
    """One figure of the report: its file relative to the report folder, or why it was skipped."""

    number: int
    title: str
    caption: str
    file: str | None = None  # e.g. "figures/fig2_pr.png"
    skipped: str | None = None
    not_applicable: bool = False  # skipped because the analysed descriptors have no such figure, not for a gap


_Skip = Skip


def _canonical(name: str) -> str:
    return "".join(str(name).split()).lower()


FIG4_MAX_ROWS = 100  # class rows of Figure 4's heatmap (the hardest and easiest halves beyond)


def _panel(ax, letter: str, pad: float = 6.0) -> None:
    """The panel letter above ``ax``'s left corner. Its height is given (y = 1, the axes top: no tick labels sit
    above any of these axes), so matplotlib does not re-measure every tick label of the y axis to place it at
    each draw."""
    ax.set_title(letter, loc="left", pad=pad, y=1.0)


def _inside(artist):
    """``artist`` (a legend, a label) lies inside its axes, so the layout need not measure it: it takes no margin."""
    artist.set_in_layout(False)
    return artist


def _freeze_labels(fig: Figure) -> None:
    """Keep each axis label where the first draw put it (in axes coordinates, so at any dpi): later draws then
    skip measuring every tick label again to place it."""
    for ax in fig.axes:
        for axis in (ax.xaxis, ax.yaxis):
            label = axis.label
            if label.get_text() and label.get_visible():
                anchor = label.get_transform().transform(label.get_position())
                axis.set_label_coords(*ax.transAxes.inverted().transform(anchor))


def _save(fig: Figure, path: Path) -> None:
    """``path`` (``….png``) and its PDF and SVG twins; no creation date inside, so equal results give equal files.

    One layout: the figure is drawn once on Agg (the constrained layout, which keeps every label inside the
    figure, solved then frozen); that raster is the PNG, and PDF and SVG are drawn once each with the same
    positions.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig.set_dpi(DPI)
    fig.set_facecolor("white")
    with shared_text_layout():  # each text laid out once per renderer kind (textlayout.py)
        canvas = FigureCanvasAgg(fig)
        canvas.draw()
        # Keep the positions just solved: the vector formats draw the same picture. No engine at all, not "none"
        # (a placeholder engine): with any engine, savefig draws the whole figure once more, measuring every
        # text, before it draws it into the file
        fig.set_layout_engine(None)
        _freeze_labels(fig)
        # The raster without its alpha (the figure is opaque white), encoded by pngfast (a third of Pillow's time)
        path.with_suffix(".png").write_bytes(encode_png(np.asarray(canvas.buffer_rgba())[:, :, :3], dpi=DPI))
        # Type 42 fonts, subset without their layout tables and cached (pdffont.py); embedded images as the PNG's
        with lean_font_subsets(), fast_png_images():
            for ext in FORMATS[1:]:
                fig.savefig(path.with_suffix(f".{ext}"), format=ext, dpi=DPI, facecolor="white",
                            metadata=_NO_DATE[ext])


def class_order(results: Mapping[str, Any]) -> list[str]:
    """Classes hardest first: ``class_order`` when given, else ``per_class`` sorted by WKS mAP."""
    order = results.get("class_order")
    if isinstance(order, Sequence) and not isinstance(order, str) and len(order) > 0:
        return [str(c) for c in order]
    per_class = lookup(results, "per_class")
    if not isinstance(per_class, Mapping) or not per_class:
        raise MissingResult("class_order")
    wks = {c: v.get("WKS") for c, v in per_class.items() if isinstance(v, Mapping) and v.get("WKS") is not None}
    if not wks:
        raise MissingResult("per_class.<class>.WKS")
    return sorted(wks, key=lambda c: (float(wks[c]), c))


def scale_indices(T: int) -> tuple[int, ...]:
    """The paper's short/mid/long example scales (2, 15, 28 at T=32), rescaled to T scales."""
    return tuple(min(T - 1, int(math.floor(i * T / 32 + 0.5))) for i in paper.FIG6_SCALES_T32)


def most_confused_with(results: Mapping[str, Any], cls: str) -> tuple[str, float] | None:
    """The class most confused with ``cls`` and the confusion, from ``overlap.pairs`` (else ``top_pairs``)."""
    overlap = results.get("overlap") or {}
    for key in ("pairs", "top_pairs"):
        best: tuple[str, float] | None = None
        for p in overlap.get(key) or []:
            try:
                a, b, conf = str(p["a"]), str(p["b"]), float(p["confusion"])
            except (KeyError, TypeError, ValueError):
                continue
            other = b if a == cls else a if b == cls else None
            if other is not None and other != cls and (best is None or conf > best[1]):
                best = (other, conf)
        if best is not None:
            return best
    return None


# ---- Figure 2 ---------------------------------------------------------------------------------------------------
def pr_methods(results: Mapping[str, Any]) -> tuple[str, ...]:
    """The curves of Figure 2: the paper's four (``PR_METHODS``) for its analysis; otherwise every analysed
    descriptor, HKS+WKS when both were analysed, and the primary's saliency-weighted retrieval."""
    descriptors = results.get("descriptors") or {}
    analysed = [str(d) for d in descriptors.get("analysed") or ("HKS", "WKS")]
    primary = primary_descriptor(results)
    if analysed == ["HKS", "WKS"] and primary == "WKS":
        return PR_METHODS
    both = ["HKS+WKS"] if {"HKS", "WKS"} <= set(analysed) else []
    return (*analysed, *both, f"{primary} saliency-weighted")


def fig2_pr(results: Mapping[str, Any], path: Path) -> str:
    curves = lookup(results, "pr_curves")
    if not isinstance(curves, Mapping):
        raise MissingResult("pr_curves")
    by_canon = {_canonical(k): (k, v) for k, v in curves.items()}
    fig = Figure(figsize=(6.4, 4.8), layout="constrained")
    ax = fig.add_subplot()
    drawn = []
    methods = pr_methods(results)
    for k, method in enumerate(methods):
        if _canonical(method) not in by_canon:
            continue
        key, curve = by_canon[_canonical(method)]
        try:
            recall = np.asarray(curve["recall"], dtype=float)
            precision = np.asarray(curve["precision"], dtype=float)
        except (KeyError, TypeError, ValueError):
            continue
        if recall.shape != precision.shape or recall.size < 2:
            continue
        try:
            label = f"{method} (mAP {retrieval_number(results, method, 'mAP'):.3f})"
        except MissingResult:
            label = method
        ax.plot(recall, precision, lw=2, color=METHOD_COLOURS.get(method) or _EXTRA_COLOURS[k % len(_EXTRA_COLOURS)],
                label=label)
        drawn.append(method)
    if not drawn:
        raise MissingResult("pr_curves.<method>.{recall, precision}")
    ax.set(xlim=(0, 1), ylim=(0, 1.02), xlabel="Recall", ylabel="Precision")
    ax.grid(alpha=0.3)
    _inside(ax.legend(loc="lower left"))
    _save(fig, path)
    missing = [m for m in methods if m not in drawn]
    shown = "" if methods == PR_METHODS else f" This analysis' curves: {', '.join(drawn)}."
    return shown + (f" Methods without a curve in the results: {', '.join(missing)}." if missing else "")


# ---- Figure 3 ---------------------------------------------------------------------------------------------------
def primary_descriptor(results: Mapping[str, Any]) -> str:
    """The analysis' primary descriptor (WKS for the paper's analysis and for results written before the key)."""
    return str((results.get("descriptors") or {}).get("primary") or "WKS")


_EXTRA_COLOURS = ("#7570b3", "#e7298a", "#66a61e", "#e6ab02", "#a6761d", "#666666")


def _colour(desc: str, k: int) -> str:
    return DESC_COLOURS.get(desc, _EXTRA_COLOURS[k % len(_EXTRA_COLOURS)])


def fig3_saliency(results: Mapping[str, Any], path: Path) -> str:
    # One curve per analysed descriptor (HKS and WKS first, as in the paper, then any other).
    names = list(results.get("saliency") or {})
    names = [d for d in DESC_COLOURS if d in names] + [d for d in names if d not in DESC_COLOURS]
    saliency = {d: vector(results, f"saliency.{d}") for d in names}
    if not saliency:
        raise MissingResult("saliency")
    primary = primary_descriptor(results)
    groups = results.get("scale_groups") or {}
    fig = Figure(figsize=(12, 4.6), layout="constrained")
    ax_a, ax_b = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.5, 1]})
    T = max(s.size for s in saliency.values())
    for name, sl in group_slices(T).items():
        ax_a.axvspan(sl.start - 0.5, sl.stop - 0.5, color=GROUP_SHADES[name], zorder=0)
        ax_a.text((sl.start + sl.stop - 1) / 2, 1.0, name, transform=ax_a.get_xaxis_transform(), ha="center",
                  va="bottom", fontsize=9, color="0.35")
    bands = confidence_part(results, "saliency")
    for k, (desc, s) in enumerate(saliency.items()):
        band = bands.get(desc) or {}
        lo, hi = band.get("lo"), band.get("hi")
        colour = _colour(desc, k)
        if lo is not None and hi is not None and len(lo) == len(hi) == s.size:
            lo = np.array([np.nan if x is None else x for x in lo], dtype=float)
            hi = np.array([np.nan if x is None else x for x in hi], dtype=float)
            ax_a.fill_between(np.arange(s.size), lo, hi, color=colour, alpha=0.22, lw=0,
                              label=f"{desc} 95% interval")
        ax_a.plot(np.arange(s.size), s, marker="o", ms=3.5, lw=2.2 if desc == primary else 1.6,
                  color=colour, label=f"{desc} (primary)" if desc == primary and len(saliency) > 1 else desc)
    ax_a.axhline(0, color="0.2", lw=0.8)
    ax_a.set(xlim=(-0.5, T - 0.5), xlabel="Scale index i", ylabel="Saliency s_i = mAP_full - mAP_mask_i")
    _panel(ax_a, "(a)", pad=16)
    _inside(ax_a.legend(loc="best"))
    ax_a.grid(alpha=0.3, axis="y")

    x = np.arange(len(paper.GROUPS))
    width = 0.38
    drew_bars = False
    bar_descs = [d for d in saliency if isinstance(groups.get(d), Mapping)]
    width = 0.76 / max(1, len(bar_descs))
    for k, desc in enumerate(bar_descs):
        try:
            measured = np.array([number(groups, f"{desc}.{g}.mAP") for g in paper.GROUPS])
        except MissingResult:
            continue
        offset = (k - (len(bar_descs) - 1) / 2) * width
        ax_b.bar(x + offset, measured, width, color=_colour(desc, k), label=f"{desc} (measured)")
        if desc in paper.SCALE_GROUPS:
            ref = [paper.SCALE_GROUPS[desc][g]["mAP"] for g in paper.GROUPS]
            ax_b.scatter(x + offset, ref, marker="D", s=28, facecolor="white", edgecolor="black", zorder=3,
                         label="paper" if k == 0 else None)
        drew_bars = True
    ax_b.set_xticks(x, [f"{g} only" if g != "full" else "full" for g in paper.GROUPS])
    ax_b.set(ylim=(0, 1.05), ylabel="mAP")
    _panel(ax_b, "(b)", pad=16)
    if drew_bars:
        _inside(ax_b.legend(loc="upper right", fontsize=8.5))
    else:
        ax_b.text(0.5, 0.5, "no scale_groups in results", ha="center", va="center", transform=ax_b.transAxes)
    ax_b.grid(alpha=0.3, axis="y")
    _save(fig, path)
    shown = f" Curves: {', '.join(saliency)} (primary: {primary})." if list(saliency) != ["HKS", "WKS"] else ""
    return shown + ("" if drew_bars else " Panel (b) is empty: the results have no `scale_groups`.")


# ---- Figure 4 ---------------------------------------------------------------------------------------------------
def fig4_fingerprints(results: Mapping[str, Any], path: Path) -> str:
    P = primary_descriptor(results)
    prints = (results.get("fingerprints") or {}).get(P)
    if not isinstance(prints, Mapping) or not prints:
        raise MissingResult(f"fingerprints.{P}")
    try:
        ranked = [c for c in class_order(results) if c in prints]
    except MissingResult:
        ranked = []
    order = ranked + sorted(c for c in prints if c not in ranked)  # classes without a rank go last
    try:
        F = np.vstack([np.asarray(prints[c], dtype=float) for c in order])  # (classes, T)
    except (TypeError, ValueError):
        raise MissingResult("fingerprints.WKS (rows of equal length T)") from None
    per_class = results.get("per_class") or {}

    def label(c: str) -> str:
        wks = (per_class.get(c) or {}).get(P)
        return f"{c} ({float(wks):.2f})" if wks is not None else c

    n, T = F.shape
    # One row per class up to FIG4_MAX_ROWS; beyond, the hardest and easiest halves of that many (the figure's
    # height, hence its raster, grows with the rows: 2,500 classes would be a 0.8 GB image).
    shown = np.arange(n) if n <= FIG4_MAX_ROWS else np.r_[0:FIG4_MAX_ROWS // 2, n - FIG4_MAX_ROWS // 2:n]
    fig = Figure(figsize=(13, max(4.5, 0.27 * shown.size + 1.8)), layout="constrained")
    ax_a, ax_b = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.25, 1]})
    vmax, clipped = robust_limit(F[shown])
    # interpolation "none": PDF and SVG embed the (rows, T) cells themselves, drawn as sharp blocks, not a
    # raster of the whole panel at the figure's dpi
    im = ax_a.imshow(F[shown], aspect="auto", cmap="RdBu_r", vmin=-vmax, vmax=vmax, interpolation="none")
    ax_a.set_yticks(np.arange(shown.size), [label(order[i]) for i in shown])
    half = shown.size // 2
    what = "" if shown.size == n else f" Rows: the {half} hardest and {half} easiest of {n} classes."
    ax_a.set(xlabel="Scale index i", ylabel=f"Class ({P} mAP), hardest at top")
    _panel(ax_a, "(a)")
    if shown.size < n:
        ax_a.axhline(shown.size // 2 - 0.5, color="black", lw=1.5)
    cbar = fig.colorbar(im, ax=ax_a, fraction=0.05, pad=0.02, extend="both" if clipped else "neither")
    cbar.set_label("mean per-query AP drop")

    k = min(3, n // 2) or 1
    hardest, easiest = order[:k], order[-k:] if n > 1 else []
    warm, cool = ["#b2182b", "#ef8a62", "#fdae61"], ["#2166ac", "#67a9cf", "#5aae61"]
    for j, c in enumerate(hardest):
        ax_b.plot(np.arange(T), F[order.index(c)], lw=1.8, color=warm[j], label=f"hard: {label(c)}")
    for j, c in enumerate(easiest):
        ax_b.plot(np.arange(T), F[order.index(c)], lw=1.8, ls="--", color=cool[j], label=f"easy: {label(c)}")
    ax_b.axhline(0, color="0.2", lw=0.8)
    ax_b.set(xlim=(-0.5, T - 0.5), xlabel="Scale index i", ylabel="F_c(i)")
    _panel(ax_b, "(b)")
    ax_b.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    ax_b.grid(alpha=0.3)
    _save(fig, path)
    return (f" Colour limits ±{vmax:.3g}: the {ROBUST_PERCENTILE:g}th percentile of |F_c(i)|"
            + (f"; {clipped} of {F[shown].size} cells lie beyond and show at the end colours." if clipped else
               " (no cell beyond).") + f" Panel (b) shows the {k} hardest and {k} easiest classes." + what)


ROBUST_PERCENTILE = 98.0  # Figure 4's colour limit: a few extreme cells no longer wash out the rest


def robust_limit(F: np.ndarray) -> tuple[float, int]:
    """Symmetric colour limit of a heatmap ``F`` (rows, T): the ROBUST_PERCENTILE-th percentile of ``|F|`` (the
    maximum when that is 0), so one extreme cell cannot set the range; and how many cells lie beyond it."""
    a = np.abs(F[np.isfinite(F)])
    if a.size == 0:
        return 1.0, 0
    vmax = float(np.percentile(a, ROBUST_PERCENTILE)) or float(a.max()) or 1.0
    return vmax, int(np.sum(a > vmax))


# ---- Figure 5 ---------------------------------------------------------------------------------------------------
def quartile_confusions(distance: np.ndarray, confusion: np.ndarray) -> tuple[float, float]:
    """Mean confusion of the 25% closest and the 25% farthest pairs (at least one pair each)."""
    order = np.argsort(distance, kind="stable")
    q = max(1, len(order) // 4)
    return float(confusion[order[:q]].mean()), float(confusion[order[-q:]].mean())


# A straight leader from the label's left middle to the point, not clipped to the text box or shrunk (matplotlib
# splits the path's Bezier segments for either, once per format)
_LEADER = {"arrowstyle": "-", "color": "0.5", "lw": 0.7, "relpos": (0.0, 0.5), "patchA": None, "shrinkA": 0,
           "shrinkB": 0}


def fig5_overlap(results: Mapping[str, Any], path: Path) -> str:
    pairs = lookup(results, "overlap.pairs")
    try:
        distance = np.array([float(p["distance"]) for p in pairs])
        confusion = np.array([float(p["confusion"]) for p in pairs])
        names = [(str(p["a"]), str(p["b"])) for p in pairs]
    except (KeyError, TypeError, ValueError):
        raise MissingResult("overlap.pairs[].{a, b, confusion, distance}") from None
    if distance.size < 2:
        raise MissingResult("overlap.pairs (fewer than 2 pairs)")
    overlap = results["overlap"]
    computed = quartile_confusions(distance, confusion)
    top = float(overlap.get("top_quartile_confusion", computed[0]))
    bottom = float(overlap.get("bottom_quartile_confusion", computed[1]))

    fig = Figure(figsize=(12, 4.8), layout="constrained")
    ax_a, ax_b = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.5, 1]})
    colours = np.full(distance.size, "#999999", dtype=object)
    total = int(overlap.get("pairs_total", distance.size))
    if total > distance.size:  # a bounded list (service.analysis.overlap): the quartiles of all pairs, by distance
        colours[distance <= float(overlap["closest_quartile_max_distance"])] = "#d7301f"
        colours[distance >= float(overlap["farthest_quartile_min_distance"])] = "#2b8cbe"
        what = f"{distance.size} of {total} class pairs (every confused pair and the closest)"
    else:
        order = np.argsort(distance, kind="stable")
        q = max(1, distance.size // 4)
        colours[order[:q]] = "#d7301f"
        colours[order[-q:]] = "#2b8cbe"
        what = f"{distance.size} class pairs"
    # Vector markers (one marker path, reused) up to a few thousand pairs; a raster beyond, where it is smaller
    ax_a.scatter(distance, confusion, s=18 if distance.size <= 20_000 else 4, c=list(colours), alpha=0.8,
                 edgecolor="none", rasterized=distance.size > 5_000)
    # Name the most confused pairs, as Table 4 does; labels stacked in a free column so they never overlap.
    for k, idx in enumerate(np.argsort(-confusion, kind="stable")[:4]):
        _inside(ax_a.annotate(f"{names[idx][0]} / {names[idx][1]} ({confusion[idx]:.2f})",
                              (distance[idx], confusion[idx]),
                      xytext=(0.42, 0.95 - 0.075 * k), textcoords="axes fraction", fontsize=9, va="top",
                              arrowprops=_LEADER))
    stats = []
    for key, sym in (("pearson", "r"), ("spearman", "rho")):
        try:
            stats.append(f"{key.capitalize()} {sym} = {number(overlap, f'{key}.{sym}'):.3f}")
        except MissingResult:
            pass
    ax_a.set(xlabel="Distance between unit-norm class-mean descriptors", ylabel="Confusion rate")
    _panel(ax_a, "(a)")
    ax_a.scatter([], [], c="#d7301f", s=18, label="25% closest")
    ax_a.scatter([], [], c="#2b8cbe", s=18, label="25% farthest")
    _inside(ax_a.legend(loc="upper right"))
    ax_a.grid(alpha=0.3)

    x = np.arange(2)
    width = 0.38
    measured = [top, bottom]
    ref = [paper.TOP_QUARTILE_CONFUSION, paper.BOTTOM_QUARTILE_CONFUSION]
    bars_m = ax_b.bar(x - width / 2, measured, width, color="#5e3c99", label="measured")
    bars_p = ax_b.bar(x + width / 2, ref, width, color="#bdbdbd", edgecolor="black", label="paper")
    for bars, values in ((bars_m, measured), (bars_p, ref)):
        for bar, v in zip(bars, values, strict=False):
            _inside(ax_b.text(bar.get_x() + bar.get_width() / 2, bar.get_height(), f"{v:.4f}", ha="center",
                              va="bottom", fontsize=9))
    ax_b.set_xticks(x, ["25% most similar", "25% least similar"])
    ax_b.set(ylabel="Mean confusion rate", ylim=(0, max(max(measured), max(ref)) * 1.2 or 1.0))
    _panel(ax_b, "(b)")
    _inside(ax_b.legend(loc="upper right"))
    ax_b.grid(alpha=0.3, axis="y")
    _save(fig, path)
    return f" Panel (a): {what}" + (f"; {', '.join(stats)}." if stats else ".")


# ---- all figures ------------------------------------------------------------------------------------------------
FILES = {2: "fig2_pr.png", 3: "fig3_saliency.png", 4: "fig4_fingerprints.png", 5: "fig5_overlap.png",
         6: "fig6_wks_vertices.png"}


def caption(num: int, results: Mapping[str, Any]) -> tuple[str, str]:
    """(title, caption) of figure ``num`` naming the descriptors this analysis shows (the title goes in the text,
    never into the image)."""
    P = primary_descriptor(results)
    analysed = [str(d) for d in (results.get("descriptors") or {}).get("analysed") or ("HKS", "WKS")]
    named = " and ".join(analysed) if len(analysed) <= 2 else ", ".join(analysed)
    paper_pr = pr_methods(results) == PR_METHODS
    return {
        2: ("Precision-recall curves",
            "Precision-recall curves (leave-one-out retrieval, interpolated) for "
            + ("HKS, WKS, HKS+WKS and saliency-weighted WKS." if paper_pr else ", ".join(pr_methods(results)) + ".")),
        3: (f"Scale saliency and coarse ablation ({named})",
            f"(a) Saliency s_i of every scale for {named} (shaded: short, mid, long groups; bands, when the results "
            "have them: 95% bootstrap intervals, queries resampled within their class). (b) mAP when only one "
            "scale group is kept" + ("; white diamonds are the paper's Table 3." if {"HKS", "WKS"} & set(analysed)
                                     else ".")),
        4: (f"{P} class fingerprints",
            f"(a) {P} class fingerprints F_c(i) of every class, hardest (lowest {P} mAP) at the top, diverging "
            "colours centred at 0. (b) Fingerprints of the hardest and easiest classes."),
        5: (f"{P} similarity vs confusion",
            f"(a) Distance between class-mean {P} descriptors against the confusion rate of every class pair. "
            "(b) Mean confusion of the 25% most similar (closest) and the 25% least similar pairs, beside the "
            "paper's (WKS on SHREC'11)."),
        6: ("Per-vertex WKS",
            "Per-vertex WKS on one mesh of the easiest class, of the hardest class and of the class most confused "
            "with it, at a short, a mid and a long scale; each mesh in its principal axes, longest axis upright, "
            "smoothly shaded; colours span the 5th-95th percentile of each mesh at each scale, so they show "
            "spatial patterns, not magnitudes."),
    }[num]


def _draw(num: int, results: Mapping[str, Any], fig_dir: Path, fig6: Any = None) -> FigureOutcome:
    """Draw one figure (all its formats) and say what happened; ``fig6``: (meshes, notes, scales) or a Skip."""
    title, text = caption(num, results)
    target = fig_dir / FILES[num]
    try:
        with rc_context(STYLE):
            if num == 6:
                if isinstance(fig6, Exception):
                    raise fig6
                extra = fig6_draw(*fig6, target, _save, dpi=DPI)
            else:
                extra = {2: fig2_pr, 3: fig3_saliency, 4: fig4_fingerprints, 5: fig5_overlap}[num](results, target)
    except MissingResult as exc:
        return FigureOutcome(num, title, text, skipped=f"the results have no usable `{exc.key}`")
    except _Skip as exc:
        return FigureOutcome(num, title, text, skipped=str(exc), not_applicable=str(exc).startswith("not appl"))
    return FigureOutcome(num, title, text + extra, file=f"{fig_dir.name}/{FILES[num]}")


def _fig6_inputs(results: Mapping[str, Any], mesh_provider: MeshProvider | None) -> Any:
    """(meshes, notes, scales) for Figure 6, fetched here (never in a forked child), or the Skip that says why not."""
    analysed = (results.get("descriptors") or {}).get("analysed") or ("HKS", "WKS")
    if "WKS" not in analysed:
        return _Skip("not applicable: per-vertex WKS, and WKS was not analysed")
    try:
        order = class_order(results)
        meshes, notes = fig6_meshes(results, mesh_provider, order, most_confused_with(results, order[0]))
    except MissingResult as exc:
        return _Skip(f"the results have no usable `{exc.key}`")
    except _Skip as exc:
        return exc
    T_conf = (results.get("config") or {}).get("T")
    return meshes, notes, scale_indices(int(T_conf) if T_conf else meshes[0][5].shape[1])


_FORKED: tuple[Mapping[str, Any], Path] | None = None  # what a forked renderer draws from (never pickled)
_WARM = False


def _warm_up() -> None:
    """Once per process, before the pool forks: import the three backends, PIL's PNG codec and fontTools, and
    cache the font and its base PDF subset. Each forked child then starts with them (they had cost every child
    ~0.3 s at every report)."""
    global _WARM
    if _WARM:
        return
    import matplotlib.backends.backend_agg
    import matplotlib.backends.backend_pdf
    import matplotlib.backends.backend_svg  # noqa: F401
    from matplotlib import font_manager
    from PIL import PngImagePlugin  # noqa: F401

    with rc_context(STYLE):
        pdffont.warm(font_manager.get_font(font_manager.findfont(font_manager.FontProperties())))
    _WARM = True


def _draw_forked(num: int, fig6: Any = None) -> FigureOutcome:
    results, fig_dir = _FORKED
    return _draw(num, results, fig_dir, fig6)


def render_figures(results: Mapping[str, Any], fig_dir: Path, *, mesh_provider: MeshProvider | None = None,
                   processes: int = 2) -> list[FigureOutcome]:
    """Draw Figures 2-6 into ``fig_dir`` (each as PNG, PDF and SVG); each outcome has the PNG (relative to the
    report) or the skip reason.

    ``processes`` > 1: figures 2-5 are drawn in a forked pool of that many processes while this one fetches the
    meshes of Figure 6 (the provider may hold a database session, so it never runs in a child); where a pool
    cannot start (no fork, a daemonic process) the figures are drawn here, one after the other, with equal files.
    """
    global _FORKED
    fig_dir.mkdir(parents=True, exist_ok=True)
    pool = None
    _warm_up()
    if processes > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        try:
            _FORKED = (results, fig_dir)
            pool = ProcessPoolExecutor(processes, mp_context=multiprocessing.get_context("fork"))
            # Longest first (CPU s 4: 0.58, 5: 0.39, 3: 0.34, 6: 0.33, 2: 0.15): children 4 + 6 and 5 + 3 + 2
            futures = {n: pool.submit(_draw_forked, n) for n in (4, 5)}
        except (OSError, ValueError, AssertionError, RuntimeError):
            if pool is not None:
                pool.shutdown(cancel_futures=True)
            pool = None
    try:
        fig6 = _fig6_inputs(results, mesh_provider)
        if pool is None:
            return [_draw(n, results, fig_dir, fig6 if n == 6 else None) for n in FILES]
        from concurrent.futures.process import BrokenProcessPool

        try:
            futures.update({n: pool.submit(_draw_forked, n, fig6 if n == 6 else None) for n in (3, 6, 2)})
            return [futures[n].result() for n in FILES]
        except BrokenProcessPool:  # a child died (killed, out of memory): draw them here rather than fail
            return [_draw(n, results, fig_dir, fig6 if n == 6 else None) for n in FILES]
    finally:
        if pool is not None:
            pool.shutdown()
        _FORKED = None
