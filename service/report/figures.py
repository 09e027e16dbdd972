"""The paper's Figures 2-6 drawn from a results document, as PNG files (matplotlib, no display needed).

Figures are built on :class:`matplotlib.figure.Figure` directly (never pyplot), so rendering uses the Agg canvas
whatever backend is configured and leaves no global figure state behind. A figure whose inputs are missing is
skipped and the reason returned, never raised.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib import rc_context
from matplotlib.collections import PolyCollection
from matplotlib.colors import Normalize
from matplotlib.figure import Figure

from service.errors import ScaleScopeError
from service.report import paper
from service.report.claims import (
    MissingResult,
    confidence_part,
    group_slices,
    lookup,
    number,
    retrieval_number,
    vector,
)

DPI = 130
STYLE = {
    "font.size": 10,
    "axes.titlesize": 11,
    "axes.labelsize": 10,
    "xtick.labelsize": 9,
    "ytick.labelsize": 9,
    "legend.fontsize": 9,
    "figure.titlesize": 12,
}
PR_METHODS = ("HKS", "WKS", "HKS+WKS", "WKS saliency-weighted")
METHOD_COLOURS = {"HKS": "#d95f02", "WKS": "#1b9e77", "HKS+WKS": "#7570b3", "WKS saliency-weighted": "#e7298a"}
DESC_COLOURS = {"HKS": "#d95f02", "WKS": "#1b9e77"}
GROUP_SHADES = {"short": "#e8f1fa", "mid": "#f5f5f5", "long": "#fbeaea"}

MeshProvider = Callable[[str], "tuple[np.ndarray, np.ndarray, np.ndarray] | None"]


@dataclass(frozen=True)
class FigureOutcome:
    """One figure of the report: its file relative to the report folder, or why it was skipped."""

    number: int
    title: str
    caption: str
    file: str | None = None  # e.g. "figures/fig2_pr.png"
    skipped: str | None = None


class _Skip(Exception):
    """A figure that cannot be drawn from these results (the message says why)."""


def _canonical(name: str) -> str:
    return "".join(str(name).split()).lower()


FIG4_MAX_ROWS = 100  # class rows of Figure 4's heatmap (the hardest and easiest halves beyond)


def _save(fig: Figure, path: Path) -> None:
    fig.savefig(path, dpi=DPI, bbox_inches="tight", facecolor="white")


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
    ax.set(xlim=(0, 1), ylim=(0, 1.02), xlabel="Recall", ylabel="Precision",
           title="Fig. 2: precision-recall (leave-one-out)")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower left")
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
    ax_a.set_title("(a) Scale saliency", pad=16)
    ax_a.legend(loc="best")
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
    ax_b.set_title("(b) Coarse ablation: only one scale group kept", pad=16)
    if drew_bars:
        ax_b.legend(loc="upper right", fontsize=8.5)
    else:
        ax_b.text(0.5, 0.5, "no scale_groups in results", ha="center", va="center", transform=ax_b.transAxes)
    ax_b.grid(alpha=0.3, axis="y")
    fig.suptitle("Fig. 3: frequency-scale saliency" + (f" (primary: {primary})" if len(saliency) > 1
                                                         and primary != "WKS" else ""))
    _save(fig, path)
    return "" if drew_bars else " Panel (b) is empty: the results have no `scale_groups`."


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
    vmax = float(np.abs(F).max()) or 1.0  # symmetric limits keep 0 at the colormap's centre
    im = ax_a.imshow(F[shown], aspect="auto", cmap="RdBu_r", vmin=-vmax, vmax=vmax, interpolation="nearest")
    ax_a.set_yticks(np.arange(shown.size), [label(order[i]) for i in shown])
    what = "" if shown.size == n else f": the {shown.size // 2} hardest and {shown.size // 2} easiest of {n} classes"
    ax_a.set(xlabel="Scale index i", ylabel=f"Class ({P} mAP), hardest at top",
             title=f"(a) {P} class fingerprints F_c(i){what}")
    if shown.size < n:
        ax_a.axhline(shown.size // 2 - 0.5, color="black", lw=1.5)
    cbar = fig.colorbar(im, ax=ax_a, fraction=0.05, pad=0.02)
    cbar.set_label("mean per-query AP drop")

    k = min(3, n // 2) or 1
    hardest, easiest = order[:k], order[-k:] if n > 1 else []
    warm, cool = ["#b2182b", "#ef8a62", "#fdae61"], ["#2166ac", "#67a9cf", "#5aae61"]
    for j, c in enumerate(hardest):
        ax_b.plot(np.arange(T), F[order.index(c)], lw=1.8, color=warm[j], label=f"hard: {label(c)}")
    for j, c in enumerate(easiest):
        ax_b.plot(np.arange(T), F[order.index(c)], lw=1.8, ls="--", color=cool[j], label=f"easy: {label(c)}")
    ax_b.axhline(0, color="0.2", lw=0.8)
    ax_b.set(xlim=(-0.5, T - 0.5), xlabel="Scale index i", ylabel="F_c(i)",
             title=f"(b) The {k} hardest and {k} easiest classes")
    ax_b.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    ax_b.grid(alpha=0.3)
    fig.suptitle(f"Fig. 4: {P} class spectral fingerprints")
    _save(fig, path)
    return ""


# ---- Figure 5 ---------------------------------------------------------------------------------------------------
def quartile_confusions(distance: np.ndarray, confusion: np.ndarray) -> tuple[float, float]:
    """Mean confusion of the 25% closest and the 25% farthest pairs (at least one pair each)."""
    order = np.argsort(distance, kind="stable")
    q = max(1, len(order) // 4)
    return float(confusion[order[:q]].mean()), float(confusion[order[-q:]].mean())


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
    ax_a.scatter(distance, confusion, s=18 if distance.size <= 20_000 else 4, c=list(colours), alpha=0.8,
                 edgecolor="none", rasterized=True)
    # Name the most confused pairs, as Table 4 does; labels stacked in a free column so they never overlap.
    for k, idx in enumerate(np.argsort(-confusion, kind="stable")[:4]):
        ax_a.annotate(f"{names[idx][0]} / {names[idx][1]} ({confusion[idx]:.2f})", (distance[idx], confusion[idx]),
                      xytext=(0.42, 0.95 - 0.075 * k), textcoords="axes fraction", fontsize=9, va="top",
                      arrowprops={"arrowstyle": "-", "color": "0.5", "lw": 0.7})
    stats = []
    for key, sym in (("pearson", "r"), ("spearman", "rho")):
        try:
            stats.append(f"{key.capitalize()} {sym} = {number(overlap, f'{key}.{sym}'):.3f}")
        except MissingResult:
            pass
    ax_a.set(xlabel="Distance between unit-norm class-mean descriptors", ylabel="Confusion rate",
             title=f"(a) {what}" + (f": {', '.join(stats)}" if stats else ""))
    ax_a.scatter([], [], c="#d7301f", s=18, label="25% closest")
    ax_a.scatter([], [], c="#2b8cbe", s=18, label="25% farthest")
    ax_a.legend(loc="upper right")
    ax_a.grid(alpha=0.3)

    x = np.arange(2)
    width = 0.38
    measured = [top, bottom]
    ref = [paper.TOP_QUARTILE_CONFUSION, paper.BOTTOM_QUARTILE_CONFUSION]
    bars_m = ax_b.bar(x - width / 2, measured, width, color="#5e3c99", label="measured")
    bars_p = ax_b.bar(x + width / 2, ref, width, color="#bdbdbd", edgecolor="black", label="paper")
    for bars, values in ((bars_m, measured), (bars_p, ref)):
        for bar, v in zip(bars, values, strict=False):
            ax_b.text(bar.get_x() + bar.get_width() / 2, bar.get_height(), f"{v:.4f}", ha="center", va="bottom",
                      fontsize=9)
    ax_b.set_xticks(x, ["25% most similar", "25% least similar"])
    ax_b.set(ylabel="Mean confusion rate", title="(b) Confusion by descriptor similarity",
             ylim=(0, max(max(measured), max(ref)) * 1.2 or 1.0))
    ax_b.legend(loc="upper right")
    ax_b.grid(alpha=0.3, axis="y")
    fig.suptitle("Fig. 5: descriptor similarity and cross-class confusion")
    _save(fig, path)
    return ""


# ---- Figure 6 ---------------------------------------------------------------------------------------------------
def _project(vertices: np.ndarray) -> np.ndarray:
    """Vertices (n, 3) in their principal axes: columns x, y on screen (widest first), z towards the viewer."""
    centred = vertices - vertices.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    coords = centred @ vt.T
    # SVD signs are arbitrary: fix them so that the same shape is always drawn the same way up.
    skew = np.sign(np.sum(coords**3, axis=0))
    return coords * np.where(skew == 0, 1.0, skew)


def percentile_normalise(values: np.ndarray) -> np.ndarray:
    """Values (n,) mapped to [0, 1] between their 5th and 95th percentiles (clipped)."""
    lo, hi = np.percentile(values, [5, 95])
    if hi <= lo:
        return np.full(values.shape, 0.5)
    return np.clip((values - lo) / (hi - lo), 0.0, 1.0)


def draw_mesh(ax, vertices: np.ndarray, faces: np.ndarray, values: np.ndarray, cmap) -> None:
    """Painter's-algorithm orthographic render of a mesh, faces (m, 3) coloured by per-vertex ``values`` (n,)."""
    p = _project(vertices)
    tri = p[faces]  # (m, 3, 3)
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    lengths = np.linalg.norm(normals, axis=1)
    facing = np.abs(normals[:, 2]) / np.where(lengths > 0, lengths, 1.0)
    order = np.argsort(tri[:, :, 2].mean(axis=1), kind="stable")  # farthest first, nearest painted last
    rgba = cmap(values[faces].mean(axis=1))
    rgba[:, :3] *= (0.6 + 0.4 * facing)[:, None]  # mild shading for depth cues; hue still encodes the value
    polys = PolyCollection(tri[order][:, :, :2], facecolors=rgba[order], edgecolors=rgba[order], linewidths=0.2)
    ax.add_collection(polys, autolim=False)  # the limits are set below: no extents pass over the faces
    lo, hi = p[:, :2].min(axis=0), p[:, :2].max(axis=0)
    pad = 0.03 * float((hi - lo).max())
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    for spine in ax.spines.values():
        spine.set_visible(False)


def _checked_mesh(provided: Any, cls: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices (n, 3), faces (m, 3), wks (n, T)) from the provider's answer, checked.

    The contract is a 3-tuple; a 2-tuple (object with ``.vertices`` and ``.faces`` such as ``service.mesh.Mesh``,
    wks) is accepted too, since the workers' provider returns that.
    """
    try:
        if len(provided) == 2 and hasattr(provided[0], "vertices") and hasattr(provided[0], "faces"):
            provided = (provided[0].vertices, provided[0].faces, provided[1])
        vertices, faces, wks = (np.asarray(a) for a in provided)
    except (TypeError, ValueError):
        raise _Skip(f"mesh_provider({cls!r}) did not return (vertices, faces, wks)") from None
    vertices, wks = vertices.astype(float), wks.astype(float)
    n = vertices.shape[0] if vertices.ndim == 2 else -1
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise _Skip(f"mesh_provider({cls!r}): vertices must be (n, 3) and faces (m, 3)")
    if wks.ndim != 2 or wks.shape[0] != n:
        raise _Skip(f"mesh_provider({cls!r}): wks must be (n, T) with n = {n} vertices, got {wks.shape}")
    if faces.size == 0 or faces.min() < 0 or faces.max() >= n:
        raise _Skip(f"mesh_provider({cls!r}): faces index outside the {n} vertices")
    return vertices, faces.astype(np.int64), wks


def fig6_wks_vertices(results: Mapping[str, Any], path: Path, mesh_provider: MeshProvider | None) -> str:
    if mesh_provider is None:
        raise _Skip("no mesh_provider was given, so there are no meshes to draw")
    order = class_order(results)
    hard, easy = order[0], order[-1]
    confused = most_confused_with(results, hard)
    per_class = results.get("per_class") or {}

    def wks_map(c: str) -> str:
        v = (per_class.get(c) or {}).get("WKS")
        return f"mAP {float(v):.2f}" if v is not None else "mAP n/a"

    rows = [("easy", easy, wks_map(easy)), ("hard", hard, wks_map(hard))]
    if confused is not None:
        rows.append(("most confused with hard", confused[0], f"confusion {confused[1]:.3f}"))
    meshes, notes = [], []
    for role, cls, info in rows:
        try:
            provided = mesh_provider(cls)
            if provided is None:
                raise _Skip(f"no mesh for class {cls!r}")
            meshes.append((role, cls, info, *_checked_mesh(provided, cls)))
        except (_Skip, ScaleScopeError) as exc:
            notes.append(f"row '{role}' skipped: {exc}")
    if not meshes:
        raise _Skip("; ".join(notes) or "no meshes")
    T_conf = (results.get("config") or {}).get("T")
    T = int(T_conf) if T_conf else meshes[0][5].shape[1]
    scales = scale_indices(T)
    if any(m[5].shape[1] <= max(scales) for m in meshes):
        raise _Skip(f"per-vertex WKS has fewer than {max(scales) + 1} scales")

    import matplotlib  # the colormap registry; no backend is touched

    cmap = matplotlib.colormaps["viridis"]
    fig = Figure(figsize=(3.4 * len(scales) + 1.2, 3.2 * len(meshes) + 0.6), layout="constrained")
    axes = np.atleast_2d(fig.subplots(len(meshes), len(scales), squeeze=False))
    for r, (role, cls, info, vertices, faces, wks) in enumerate(meshes):
        for c, (i, group) in enumerate(zip(scales, ("short", "mid", "long"), strict=False)):
            ax = axes[r, c]
            draw_mesh(ax, vertices, faces, percentile_normalise(wks[:, i]), cmap)
            if r == 0:
                ax.set_title(f"{group} scale (i = {i})")
            if c == 0:
                ax.set_ylabel(f"{role}:\n{cls} ({info})", fontsize=10)
    sm = matplotlib.cm.ScalarMappable(norm=Normalize(0, 1), cmap=cmap)
    cbar = fig.colorbar(sm, ax=axes, fraction=0.03, pad=0.02, shrink=0.45)
    cbar.set_ticks([0, 1], labels=["≤ 5th pct", "≥ 95th pct"])
    cbar.set_label("WKS, normalised per mesh and scale")
    fig.suptitle("Fig. 6: per-vertex WKS at short, mid and long scales")
    _save(fig, path)
    shown = "; ".join(f"{role}: {cls} ({info})" for role, cls, info, *_ in meshes)
    return f" Rows: {shown}." + ((" " + "; ".join(notes) + ".") if notes else "")


# ---- all figures ------------------------------------------------------------------------------------------------
_CAPTIONS = {
    2: ("fig2_pr.png", "Precision-recall curves",
        "Precision-recall curves (leave-one-out retrieval, interpolated) for HKS, WKS, HKS+WKS and "
        "saliency-weighted WKS."),
    3: ("fig3_saliency.png", "Scale saliency and coarse ablation",
        "(a) Saliency s_i of every scale for HKS and WKS (shaded: short, mid, long groups; bands, when the results "
        "have them: 95% bootstrap intervals, queries resampled within their class). (b) mAP when only one "
        "scale group is kept; white diamonds are the paper's Table 3."),
    4: ("fig4_fingerprints.png", "WKS class fingerprints",
        "(a) WKS class fingerprints F_c(i) of every class, hardest (lowest WKS mAP) at the top, diverging colours "
        "centred at 0. (b) Fingerprints of the hardest and easiest classes."),
    5: ("fig5_overlap.png", "Descriptor similarity vs confusion",
        "(a) Distance between class-mean descriptors against the confusion rate of every class pair. (b) Mean "
        "confusion of the 25% most similar (closest) and the 25% least similar pairs, beside the paper's."),
    6: ("fig6_wks_vertices.png", "Per-vertex WKS",
        "Per-vertex WKS on one mesh of the easiest class, of the hardest class and of the class most confused with "
        "it, at a short, a mid and a long scale; colours span the 5th-95th percentile of each mesh at each scale, "
        "so they show spatial patterns, not magnitudes."),
}


def render_figures(results: Mapping[str, Any], fig_dir: Path, *,
                   mesh_provider: MeshProvider | None = None) -> list[FigureOutcome]:
    """Draw Figures 2-6 into ``fig_dir``; each outcome has the file (relative to the report) or the skip reason."""
    fig_dir.mkdir(parents=True, exist_ok=True)
    drawers: dict[int, Callable[[Path], str]] = {
        2: lambda p: fig2_pr(results, p),
        3: lambda p: fig3_saliency(results, p),
        4: lambda p: fig4_fingerprints(results, p),
        5: lambda p: fig5_overlap(results, p),
        6: lambda p: fig6_wks_vertices(results, p, mesh_provider),
    }
    outcomes = []
    with rc_context(STYLE):
        for num, draw in drawers.items():
            filename, title, caption = _CAPTIONS[num]
            target = fig_dir / filename
            try:
                extra = draw(target)
            except MissingResult as exc:
                outcomes.append(FigureOutcome(num, title, caption, skipped=f"the results have no usable `{exc.key}`"))
                continue
            except _Skip as exc:
                outcomes.append(FigureOutcome(num, title, caption, skipped=str(exc)))
                continue
            outcomes.append(FigureOutcome(num, title, caption + extra, file=f"{fig_dir.name}/{filename}"))
    return outcomes
