"""report.md: the paper's Tables 1-6 in its layout, each measured value beside the paper's, the claims and figures.

Every section is built by one function from the results document; a section whose keys are missing becomes a
one-line "skipped" note naming the key, so a partial results document still yields a report.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from service.report import claims as claims_mod
from service.report import paper
from service.report import summary as summary_mod
from service.report import tables as tables_mod
from service.report.claims import (
    MissingResult,
    Verdict,
    fmt,
    fmt_p,
    group_slices,
    lookup,
    number,
    retrieval_metrics,
)
from service.report.escape import inline_text
from service.report.figures import FigureOutcome, class_order, quartile_confusions

NO_PAPER = "—"  # the paper has no number for this cell


def table_cell(value: Any) -> str:
    """``value`` as the text of one table cell: class names and labels are untrusted, so links, emphasis and the
    rest of Markdown's inline syntax are escaped (:func:`service.report.escape.inline_text`: a label
    ``[text](https://example.org/x)`` shows as text), a ``|`` (which would end the cell) too, and a line break
    (which would end the table) becomes a space."""
    return inline_text(value).replace("|", "\\|")


def table(headers: Sequence[str], rows: Iterable[Sequence[Any]], align: str | None = None, *,
          name: str | None = None) -> list[str]:
    """A GitHub markdown table; ``align`` is one character per column ("l" or "r"), numbers right by default.

    ``name``: the table is also written as ``tables/<name>.tex`` and ``.csv`` (:mod:`service.report.tables`).
    """
    align = align or "l" + "r" * (len(headers) - 1)
    rows = [list(r) for r in rows]
    if summary_mod.own_descriptors():  # the paper has numbers for HKS and WKS only: no columns beside others
        keep = [i for i, h in enumerate(headers) if not (str(h) == "paper" or str(h).endswith(" paper"))]
        headers, align = [headers[i] for i in keep], "".join(align[i] for i in keep if i < len(align))
        rows = [[r[i] for i in keep if i < len(r)] for r in rows]
    if name:
        tables_mod.record(name, headers, rows, align)
    marks = {"l": ":---", "r": "---:", "c": ":---:"}
    lines = ["| " + " | ".join(table_cell(h) for h in headers) + " |",
             "| " + " | ".join(marks[a] for a in align) + " |"]
    lines += ["| " + " | ".join(table_cell(c) for c in row) + " |" for row in rows]
    return lines


def _opt(mapping: Any, key: str, digits: int = 3, *, signed: bool = False) -> str:
    """A measured cell: the number, or "n/a" when absent."""
    if isinstance(mapping, Mapping) and key in mapping:
        return fmt(mapping[key], digits, signed=signed)
    return "n/a"


def _paper(value: float | None, digits: int = 3, *, signed: bool = False) -> str:
    return NO_PAPER if value is None else fmt(value, digits, signed=signed)


# ---- header, notes, claims --------------------------------------------------------------------------------------
def header(results: Mapping[str, Any], verdicts: Sequence[Verdict] = ()) -> list[str]:
    config = results.get("config") or {}
    own = summary_mod.own_descriptors()
    intro = ("Reproduction of J. Shen, *Frequency-Scale Saliency for Spectral Descriptor Analysis in 3D Shape "
             "Retrieval*. Every table puts the measured value (**measured**) beside the paper's (*paper*); "
             f"\"{NO_PAPER}\" marks a cell the paper has no number for, \"n/a\" a value missing from the results. "
             "Bracketed ranges are 95% bootstrap intervals.")
    if own:
        intro = (f"Audit of {', '.join(summary_mod.analysed(results))} with the protocol of J. Shen, *Frequency-"
                 "Scale Saliency for Spectral Descriptor Analysis in 3D Shape Retrieval*. The paper's numbers are "
                 "for HKS and WKS, so no table puts them beside these; what applies only to HKS and WKS is named "
                 "once under \"Not applicable\". Bracketed ranges are 95% bootstrap intervals.")
    lines = [
        "# ScaleScope report" + (f": {', '.join(summary_mod.analysed(results))}" if own else ""),
        "",
        *summary_mod.small_sample_warning(results),
        *summary_mod.summary_paragraph(results, verdicts),
        *summary_mod.quality_paragraph(results),
        intro,
        "",
    ]
    if config:
        def cell(value: Any) -> str:
            if isinstance(value, Mapping):  # e.g. solver {"dense-eigh": 600}
                return ", ".join(f"{k}: {v}" for k, v in value.items())
            return json.dumps(value) if isinstance(value, list) else str(value)

        rows = []
        for key in ("dataset", "n_shapes", "n_classes", "K", "T", "hks_c", "solver"):
            if key in config:
                rows.append((key, cell(config[key])))
        versions = config.get("versions")
        if isinstance(versions, Mapping):
            rows.append(("versions", ", ".join(f"{k} {v}" for k, v in versions.items())))
        elif versions:
            rows.append(("versions", versions))
        for key, value in config.items():
            if key not in {"dataset", "n_shapes", "n_classes", "K", "T", "hks_c", "solver", "versions"}:
                rows.append((key, cell(value)))
        timings = results.get("timings")
        if isinstance(timings, Mapping) and timings:
            total = sum(float(v) for v in timings.values() if isinstance(v, (int, float)))
            rows.append(("analysis time", f"{total:.1f} s (" + ", ".join(
                f"{k} {float(v):.1f} s" for k, v in timings.items() if isinstance(v, (int, float))) + ")"))
        lines += ["## Setup", "", *table(("setting", "value"), rows, "ll", name="setup"), ""]
        lines += ([] if own else [
            "Paper setup: SHREC'11, 600 shapes, 30 classes, K = 100, T = 32, leave-one-out retrieval.",
            "",
        ])
    desc = results.get("descriptors")
    if isinstance(desc, Mapping) and desc.get("analysed"):
        scales = desc.get("n_scales") or {}
        listed = ", ".join(f"{d} ({scales[d]} scales)" if d in scales else str(d) for d in desc["analysed"])
        lines += [f"**Descriptors analysed:** {listed}. **Primary:** {desc.get('primary')} (fingerprints, overlap, "
                  "robustness, per-class, interactions and Shapley are computed for the primary one).", ""]
    notes = results.get("notes") or []
    if notes:
        lines += ["## Notes from the analysis", "", *[f"- {n}" for n in notes], ""]
    return lines


def _ci(lo: Any, hi: Any, digits: int = 3, *, signed: bool = False) -> str:
    if lo is None or hi is None:
        return "n/a"
    return f"[{fmt(lo, digits, signed=signed)}, {fmt(hi, digits, signed=signed)}]"
def _primary(results: Mapping[str, Any]) -> str:
    return str((results.get("descriptors") or {}).get("primary") or "WKS")


def _analysed(results: Mapping[str, Any]) -> list[str]:
    return [str(d) for d in ((results.get("descriptors") or {}).get("analysed") or ("HKS", "WKS"))]


def estimate_note(results: Mapping[str, Any], key: str, se: Any = None) -> str:
    """"estimated from n of N queries, +- SE" when ``key`` (e.g. ``shapley.WKS``) was estimated, else ""."""
    est = (results.get("estimates") or {}).get(key)
    if not isinstance(est, Mapping):
        return ""
    text = f"estimated from {est.get('n_queries')} of {est.get('N')} queries"
    return text + (f", ± {fmt(se, 4)}" if se is not None else "")


def claims_section(verdicts: Sequence[Verdict], results: Mapping[str, Any] | None = None) -> list[str]:
    verdicts, not_applicable = summary_mod.split_verdicts(results or {}, verdicts)
    counts = {label: sum(v.verdict == label for v in verdicts) for label in claims_mod.VERDICTS}
    lines = [
        "## The paper's claims on this data",
        "",
        f"{counts[claims_mod.REPRODUCED]} reproduced, {counts[claims_mod.CONTRADICTED]} contradicted, "
        f"{counts[claims_mod.INCONCLUSIVE]} inconclusive, {counts[claims_mod.NOT_EVALUATED]} not evaluated. Each "
        "verdict comes from the 95% bootstrap interval of the claim's deciding quantity (queries resampled within "
        "their class; class-pair statistics by resampling classes); the rule is given with each claim "
        "(thresholds are defined in `service/report/claims.py`).",
        "",
    ]
    for v in verdicts:
        lines.append(f"- **{v.verdict}** `{v.key}` — {v.claim}")
        lines.append(f"  - paper: {v.paper}")
        if v.verdict == claims_mod.NOT_EVALUATED:
            lines.append(f"  - measured: not evaluated ({v.evidence})")
        else:
            lines.append(f"  - measured: {v.quantity} = {fmt(v.estimate, 4, signed=True)}, 95% interval "
                         f"{_ci(v.lo, v.hi, 4, signed=True)}")
            if v.evidence:
                lines.append(f"  - also: {v.evidence}")
        lines.append(f"  - rule: {v.rule}")
        if v.note:
            lines.append(f"  - note: {v.note}")
    if not_applicable:
        lines += ["", f"**Not applicable** to {', '.join(summary_mod.analysed(results or {}))} (these "
                  f"{len(not_applicable)} claims are about HKS and WKS): "
                  + ", ".join(f"`{v.key}`" for v in not_applicable) + "."]
    return lines + [""]


def confidence_section_lines(results: Mapping[str, Any]) -> list[str]:
    """How the intervals were made, per-scale significance after Holm, the paired differences, the overlap."""
    boot_seconds = (results.get("timings") or {}).get("confidence")  # a timing, kept out of the section
    conf = lookup(results, "confidence")
    method = conf.get("method") or {}
    lines = [
        "## Confidence",
        "",
        f"{method.get('n_boot', '?')} bootstrap resamples (seed {method.get('seed', '?')}, "
        f"{method.get('stream', '')}): {method.get('unit', 'queries resampled within their class')}; the per-query "
        "values are reused, nothing is re-ranked. Percentile 95% intervals; p is the two-sided bootstrap p-value "
        "(twice the fraction of resamples on the other side of zero, floored at 1/n_boot). "
        + (f"Bootstrap time {float(boot_seconds):.2f} s." if isinstance(boot_seconds, (int, float)) else ""),
        "",
    ]
    sig = conf.get("saliency_significance") or {}
    if sig:
        lines += ["**Per-scale saliency significance** (Holm's correction over the S scales of each descriptor, "
                  f"family-wise alpha {next(iter(sig.values())).get('alpha', 0.05)}):", ""]
        lines += [f"- {d}: {v['above']} of {v['n_scales']} scales significantly above zero, {v['below']} "
                  "significantly below zero" for d, v in sig.items()]
        lines.append("")
    diffs = conf.get("differences") or {}
    if diffs:
        rows = [(name, fmt(d.get("estimate"), 4, signed=True), _ci(d.get("lo"), d.get("hi"), 4, signed=True),
                 fmt_p(d.get("p"))) for name, d in diffs.items()]
        lines += ["**Paired differences** (same queries, mAP units):", "",
                  *table(("difference", "estimate", "95% interval", "p"), rows, name="confidence_differences"), ""]
    ov = conf.get("overlap") or {}
    if ov:
        rows = []
        for key, label in (("spearman", "Spearman rho"), ("pearson", "Pearson r"),
                           ("quartile_ratio", "closest / farthest quartile confusion")):
            d = ov.get(key) or {}
            if d:
                rows.append((label, fmt(d.get("estimate"), 3), _ci(d.get("lo"), d.get("hi"))))
        lines += [f"**Overlap** ({ov.get('n_classes', '?')} classes): these intervals come from resampling "
                  "*classes* with replacement (all pairs of the drawn classes), not class pairs, because pairs "
                  "sharing a class are not independent; the p-values of Table 4's statistics treat pairs as "
                  "independent and overstate the evidence.", "",
                  *table(("statistic", "estimate", "95% interval"), rows, name="confidence_overlap"), ""]
    return lines


# ---- Table 1: sensitivity ---------------------------------------------------------------------------------------
def table1_sensitivity(results: Mapping[str, Any]) -> list[str]:
    if summary_mod.own_descriptors() and not results.get("sensitivity"):
        raise summary_mod.NotApplicable("Table 1 (sensitivity to K and T): measured for HKS and WKS only")
    entries = lookup(results, "sensitivity")
    if not isinstance(entries, Sequence) or isinstance(entries, str):
        raise MissingResult("sensitivity")
    measured: dict[tuple[int, int], Mapping[str, Any]] = {}
    for e in entries:
        try:
            measured[(int(e["K"]), int(e["T"]))] = e
        except (KeyError, TypeError, ValueError):
            continue
    if not measured:
        raise MissingResult("sensitivity[].{K, T}")
    rows = []
    for K, T in sorted(set(measured) | set(paper.SENSITIVITY)):
        m, p = measured.get((K, T), {}), paper.SENSITIVITY.get((K, T), {})
        baseline = (K, T) == paper.SENSITIVITY_BASELINE  # the paper prints its reference row as "±0.000"
        ref = {d: ("±0.000" if baseline else _paper(p.get(d), signed=True)) for d in ("HKS", "WKS")}
        rows.append((K, T, _opt(m, "HKS_delta", signed=True), ref["HKS"], _opt(m, "WKS_delta", signed=True),
                     ref["WKS"]))
    return [
        "## Table 1: sensitivity (mAP change against K = 100, T = 32)",
        "",
        *table(("K", "T", "HKS Δ mAP", "HKS paper", "WKS Δ mAP", "WKS paper"), rows, "rrrrrr",
               name="table1_sensitivity"),
        "",
    ]


# ---- Table 2: retrieval -----------------------------------------------------------------------------------------
def _retrieval_ci(results: Mapping[str, Any], method: str) -> Mapping[str, Any]:
    table_ci = claims_mod.confidence_part(results, "retrieval")
    wanted = "".join(str(method).split()).lower()
    for key, value in table_ci.items():
        if "".join(str(key).split()).lower() == wanted and isinstance(value, Mapping):
            return value
    return {}


def table2_retrieval(results: Mapping[str, Any]) -> list[str]:
    table_in = lookup(results, "retrieval")
    if not isinstance(table_in, Mapping) or not table_in:
        raise MissingResult("retrieval")
    methods = [] if summary_mod.own_descriptors() else list(paper.RETRIEVAL)  # the paper's rows: HKS/WKS only
    canon = {"".join(m.split()).lower() for m in methods}
    methods += [k for k in table_in if "".join(str(k).split()).lower() not in canon]  # extra measured methods
    rows = []
    for method in methods:
        try:
            m = retrieval_metrics(results, method)
        except MissingResult:
            m = {}
        p = paper.RETRIEVAL.get(method, {})
        ci = _retrieval_ci(results, method)
        row: list[Any] = [method]
        for metric in paper.METRICS:
            cell = _opt(m, metric)
            if metric in ci and cell != "n/a":
                cell += " " + _ci(ci[metric].get("lo"), ci[metric].get("hi"))
            row += [cell, _paper(p.get(metric))]
        rows.append(row)
    return [
        "## Table 2: retrieval (leave-one-out)",
        "",
        *table(("Method", "mAP", "paper", "P@5", "paper", "Top-1", "paper"), rows, name="table2_retrieval"),
        "",
    ]


# ---- Table 3: scale groups --------------------------------------------------------------------------------------
def _n_scales(results: Mapping[str, Any]) -> int | None:
    T = (results.get("config") or {}).get("T")
    if T:
        return int(T)
    for desc in ("WKS", "HKS"):
        s = (results.get("saliency") or {}).get(desc)
        if s is not None:
            return len(s)
    return None


def table3_scale_groups(results: Mapping[str, Any]) -> list[str]:
    groups = lookup(results, "scale_groups")
    if not isinstance(groups, Mapping) or not groups:
        raise MissingResult("scale_groups")
    rows = []
    for desc in [d for d in _analysed(results) if d in groups] or ["HKS", "WKS"]:
        sal = (results.get("saliency") or {}).get(desc)
        T = len(sal) if sal is not None and desc not in ("HKS", "WKS") else _n_scales(results)
        slices = group_slices(T) if T and T >= 3 else {}
        for g in paper.GROUPS:
            m = (groups.get(desc) or {}).get(g) or {}
            sl = slices.get(g)
            span = f"{sl.start}–{sl.stop - 1}" if sl else (f"0–{T - 1}" if T and g == "full" else "")
            row: list[Any] = [desc, g, span]
            ref = paper.SCALE_GROUPS.get(desc, {}).get(g, {})
            for metric in paper.METRICS:
                row += [_opt(m, metric), _paper(ref.get(metric)) if ref else NO_PAPER]
            rows.append(row)
    return [
        "## Table 3: scale-group ablation (only the named scales kept)",
        "",
        *table(("Descriptor", "Scale group", "Scales", "mAP", "paper", "P@5", "paper", "Top-1", "paper"), rows,
               "lllrrrrrr", name="table3_scale_groups"),
        "",
        "Groups are thirds of the T scales (0–10, 11–21, 22–31 at T = 32, as in the paper).",
        "",
    ]


# ---- Table 4: confused pairs and overlap statistics ---------------------------------------------------------------
def table4_pairs(results: Mapping[str, Any]) -> list[str]:
    overlap = lookup(results, "overlap")
    top = lookup(results, "overlap.top_pairs")
    rows = []
    for rank, p in enumerate(top, start=1):
        ref = paper.pair(p["a"], p["b"])
        rows.append((rank, p["a"], p["b"], fmt(p.get("confusion")), _paper(ref and ref[0]),
                     fmt(p.get("distance")), _paper(ref and ref[1])))
    lines = [
        "## Table 4: most confused class pairs",
        "",
        *table(("#", "Class A", "Class B", "Confusion", "paper", "Distance", "paper"), rows, "rllrrrr",
               name="table4_pairs"),
        "",
    ]
    pairs = overlap.get("pairs")
    if pairs and not summary_mod.own_descriptors():
        by_key = {frozenset((paper.paper_class_name(p["a"]), paper.paper_class_name(p["b"]))): p for p in pairs}
        confusions = np.array([float(p["confusion"]) for p in pairs])
        # a bounded list holds every pair with confusion > 0 (service.analysis.overlap), so ranks stay exact
        total = int(overlap.get("pairs_total", len(pairs)))
        names = {paper.paper_class_name(str(c)) for p in pairs for c in (p["a"], p["b"])}
        ref_rows = []
        for a, b, conf, dist in paper.TOP_PAIRS:
            m = by_key.get(frozenset((a, b)))
            if m is None and total > len(pairs) and {a, b} <= names:  # an unlisted pair: confusion 0
                rank = int(np.sum(confusions > 0)) + 1
                ref_rows.append((a, b, fmt(0.0), fmt(conf), "n/a", fmt(dist), f"{rank} of {total} (tied)"))
                continue
            if m is None:
                ref_rows.append((a, b, "n/a", fmt(conf), "n/a", fmt(dist), "n/a"))
                continue
            rank = int(np.sum(confusions > float(m["confusion"]))) + 1
            ref_rows.append((a, b, fmt(m["confusion"]), fmt(conf), fmt(m["distance"]), fmt(dist),
                             f"{rank} of {total}"))
        lines += [
            "The paper's four pairs on this data:",
            "",
            *table(("Class A", "Class B", "Confusion", "paper", "Distance", "paper", "Confusion rank"), ref_rows,
                   "llrrrrr", name="table4_paper_pairs"),
            "",
        ]
    return lines + overlap_statistics(results)


def overlap_statistics(results: Mapping[str, Any]) -> list[str]:
    overlap = lookup(results, "overlap")
    top, bottom = overlap.get("top_quartile_confusion"), overlap.get("bottom_quartile_confusion")
    if (top is None or bottom is None) and overlap.get("pairs"):
        pairs = overlap["pairs"]
        top, bottom = quartile_confusions(np.array([float(p["distance"]) for p in pairs]),
                                          np.array([float(p["confusion"]) for p in pairs]))
    pearson, spearman = overlap.get("pearson") or {}, overlap.get("spearman") or {}
    n_pairs = overlap.get("n_pairs", len(overlap.get("pairs") or []) or None)
    ratio = (float(top) / float(bottom)) if top is not None and bottom not in (None, 0) else None
    rows = [
        ("class pairs", n_pairs if n_pairs is not None else "n/a", paper.N_PAIRS),
        ("Pearson r (-distance vs confusion)", _opt(pearson, "r"), fmt(paper.PEARSON_R)),
        ("Pearson p", fmt_p(pearson.get("p")), f"< {paper.PEARSON_P_BOUND:.0e}"),
        ("Spearman rho", _opt(spearman, "rho"), fmt(paper.SPEARMAN_RHO)),
        ("Spearman p", fmt_p(spearman.get("p")), f"< {paper.SPEARMAN_P_BOUND:.0e}"),
        ("mean confusion, 25% closest pairs", fmt(top, 4), fmt(paper.TOP_QUARTILE_CONFUSION, 4)),
        ("mean confusion, 25% farthest pairs", fmt(bottom, 4), fmt(paper.BOTTOM_QUARTILE_CONFUSION, 4)),
        ("ratio closest / farthest", fmt(ratio, 1) if ratio is not None else
         "∞ (no confusion among the farthest)" if bottom == 0 and top else "n/a",
         fmt(paper.TOP_QUARTILE_CONFUSION / paper.BOTTOM_QUARTILE_CONFUSION, 1)),
    ]
    return [
        "Descriptor similarity and confusion (text of Section 5.5; quartile confusions with 4 decimals since the "
        "paper's 0.0004 would round to 0.000):",
        "",
        *table(("Statistic", "measured", "paper"), rows, name="table4_overlap"),
        "",
    ]


# ---- Table 5: robustness ----------------------------------------------------------------------------------------
def table5_robustness(results: Mapping[str, Any]) -> list[str]:
    rob = lookup(results, "robustness")
    if not isinstance(rob, Mapping) or not rob:
        raise MissingResult("robustness")
    p = paper.ROBUSTNESS
    rnd = rob.get("random") or {}

    def pm(mean_key: str, std_key: str) -> str:
        if mean_key not in rnd:
            return "n/a"
        return fmt(rnd[mean_key]) + (f" ± {fmt(rnd[std_key])}" if std_key in rnd else "")

    P = _primary(results)
    rows = [
        (f"{P} unweighted", _opt(rob.get("unweighted"), "mAP"), fmt(p["unweighted"]["mAP"]),
         _opt(rob.get("unweighted"), "hard5_mAP"), fmt(p["unweighted"]["hard5_mAP"])),
        (f"{P} random-weighted", pm("mAP_mean", "mAP_std"), f"{fmt(p['random']['mAP_mean'])} ± "
         f"{fmt(p['random']['mAP_std'])}", pm("hard5_mean", "hard5_std"),
         f"{fmt(p['random']['hard5_mean'])} ± {fmt(p['random']['hard5_std'])}"),
        (f"{P} cross-fold weighted", _opt(rob.get("cross_fold"), "mAP"), fmt(p["cross_fold"]["mAP"]),
         _opt(rob.get("cross_fold"), "hard5_mAP"), fmt(p["cross_fold"]["hard5_mAP"])),
        (f"{P} saliency-weighted", _opt(rob.get("saliency_weighted"), "mAP"), fmt(p["saliency_weighted"]["mAP"]),
         _opt(rob.get("saliency_weighted"), "hard5_mAP"), fmt(p["saliency_weighted"]["hard5_mAP"])),
    ]
    if isinstance(rob.get("held_out"), Mapping):
        rows.append((f"{P} held-out weighted (beyond the paper)", _opt(rob["held_out"], "mAP"), NO_PAPER,
                     _opt(rob["held_out"], "hard5_mAP"), NO_PAPER))
    lines = [
        f"## Table 5: robustness of saliency-weighted {P}",
        "",
        *table(("Method", "Overall mAP", "paper", "Hard-5 mAP", "paper"), rows, name="table5_robustness"),
        "",
    ]
    try:
        gain = number(rob, "saliency_weighted.hard5_mAP") - number(rob, "unweighted.hard5_mAP")
        gain_text = fmt(gain, signed=True)
    except MissingResult:
        gain_text = "n/a"
    sp = rob.get("gain_vs_baseline_spearman") or {}
    extra = [
        ("hard-5 gain (saliency-weighted - unweighted)", gain_text, fmt(paper.HARD5_GAIN, signed=True)),
        (f"Spearman rho, per-class gain vs baseline {P} mAP", _opt(sp, "rho"), fmt(paper.GAIN_VS_BASELINE_SPEARMAN)),
        ("its p", fmt_p(sp.get("p")), f"< {paper.GAIN_VS_BASELINE_P_BOUND}"),
    ]
    lines += [*table(("Statistic", "measured", "paper"), extra, name="table5_statistics"), ""]
    hard5 = rob.get("hard5")
    if hard5 and summary_mod.own_descriptors():
        lines += [f"Hard-5 classes (lowest unweighted {P} mAP): {', '.join(map(inline_text, hard5))}.", ""]
    elif hard5:
        common = sorted({paper.paper_class_name(c) for c in hard5} & set(paper.PER_CLASS_HARD))
        lines += [
            f"Hard-5 classes (lowest unweighted WKS mAP): measured {', '.join(map(inline_text, hard5))}; paper "
            f"{', '.join(paper.PER_CLASS_HARD)}; in common: {', '.join(common) if common else 'none'}.",
            "",
        ]
    held = rob.get("held_out")
    if isinstance(held, Mapping):
        others = {k: v for k, v in held.items() if k not in {"mAP", "hard5_mAP"} and not isinstance(v, (dict, list))}
        if others:
            lines += ["Held-out protocol, other numbers: "
                      + ", ".join(f"{k} = {fmt(v) if isinstance(v, (int, float)) else v}" for k, v in others.items())
                      + ".", ""]
    return lines


# ---- Table 6: per class -----------------------------------------------------------------------------------------
def table6_per_class(results: Mapping[str, Any]) -> list[str]:
    per_class = lookup(results, "per_class")
    if not isinstance(per_class, Mapping) or not per_class:
        raise MissingResult("per_class")
    ranked = [c for c in class_order(results) if c in per_class]
    ranked += sorted(c for c in per_class if c not in ranked)
    n = len(ranked)
    k_hard = max(1, min(5, n // 2))
    k_easy = min(5, n - k_hard)
    groups = [("Hard", ranked[:k_hard])] + ([("Easy", ranked[n - k_easy:])] if k_easy else [])
    primary = _primary(results)
    # the measured columns: HKS and WKS as in the paper, then the primary (when it is neither) and its weighting
    columns = [d for d in ("HKS", "WKS") if d in _analysed(results)]
    columns = columns or ([] if summary_mod.own_descriptors() else ["HKS", "WKS"])
    columns += ([primary] if primary not in columns else []) + [f"{primary}-weighted"]
    rows = []
    for group, names in groups:
        for j, c in enumerate(names):
            m, ref = per_class.get(c) or {}, paper.per_class(c) or {}
            row: list[Any] = [group if j == 0 else "", c]
            for key in columns:
                row += [_opt(m, key), _paper(ref.get(key))]
            rows.append(row)
    # The paper's own ten classes, whatever their rank here, so that every Table 6 number has its measured twin.
    stored = {paper.paper_class_name(c): c for c in per_class}
    rank = {c: i + 1 for i, c in enumerate(ranked)}
    ref_rows = []
    for group, names in (("Hard", paper.PER_CLASS_HARD), ("Easy", paper.PER_CLASS_EASY)):
        for j, name in enumerate(names):
            c = stored.get(name)
            m, ref = (per_class.get(c) or {}) if c else {}, paper.PER_CLASS[name]
            row = [group if j == 0 else "", c or name]
            for key in columns:
                row += [_opt(m, key), fmt(ref[key]) if key in ref else "n/a"]
            row.append(f"{rank[c]} of {n}" if c in rank else "n/a")
            ref_rows.append(row)
    headers = [h for key in columns for h in (key, "paper")]
    if summary_mod.own_descriptors():
        return [f"## Table 6: per-class mAP, the {k_hard} hardest and {k_easy} easiest classes under {primary}", "",
                *table(("Group", "Class", *headers), rows, "ll" + "r" * len(headers), name="table6_per_class"), "",
                f"{n} classes measured.", ""]
    return [
        f"## Table 6: per-class mAP, the {k_hard} hardest and {k_easy} easiest classes under {primary}",
        "",
        *table(("Group", "Class", *headers), rows, "ll" + "r" * len(headers), name="table6_per_class"),
        "",
        f"{n} classes measured. The paper's ten classes on this data (rank 1 = hardest by measured {primary} mAP):",
        "",
        *table(("Paper group", "Class", *headers, f"{primary} rank"), ref_rows, "ll" + "r" * (len(headers) + 1),
               name="table6_paper_classes"),
        "",
    ]


# ---- beyond the paper -------------------------------------------------------------------------------------------
def _summary_items(node: Any, prefix: str, out: list[str], limit: int = 24) -> None:
    """Flatten a results sub-tree into "path: value" lines: scalars as numbers, numeric lists summarised."""
    if len(out) >= limit:
        return
    if isinstance(node, Mapping):
        for key, value in node.items():
            _summary_items(value, f"{prefix}.{key}" if prefix else str(key), out, limit)
        return
    if isinstance(node, (int, float)) and not isinstance(node, bool):
        out.append(f"`{prefix}` = {fmt(node, 4) if isinstance(node, float) else node}")
        return
    if isinstance(node, Sequence) and not isinstance(node, str):
        arr = np.asarray(node, dtype=object)
        try:
            values = np.asarray(node, dtype=float)
        except (TypeError, ValueError):
            out.append(f"`{prefix}`: {len(node)} entries")
            return
        if values.ndim == 1 and values.size and np.all(np.isfinite(values)):
            out.append(f"`{prefix}`: {values.size} values, sum {fmt(values.sum(), 4)}, max {fmt(values.max(), 4)} "
                       f"at index {int(values.argmax())}, min {fmt(values.min(), 4)} at index {int(values.argmin())}")
        elif values.ndim == 2:
            out.append(f"`{prefix}`: {values.shape[0]} x {values.shape[1]} matrix, max |value| "
                       f"{fmt(np.nanmax(np.abs(values)), 4)}")
        else:
            out.append(f"`{prefix}`: {arr.size} entries")
        return
    if isinstance(node, str):
        out.append(f"`{prefix}`: {node}")


def _shapley_lines(results: Mapping[str, Any], desc: str, doc: Mapping[str, Any]) -> list[str]:
    """Shapley values per scale group beside the single-scale saliency, the strongest scales, the sum check."""
    phi = np.asarray(doc["values"], dtype=float)
    se = np.asarray(doc.get("stderr") or np.full(phi.size, np.nan), dtype=float)
    sal = (results.get("saliency") or {}).get(desc)
    sal = np.asarray(sal, dtype=float) if sal is not None and len(sal) == phi.size else None
    rows = []
    for g, sl in group_slices(phi.size).items():
        rows.append((g, f"{sl.start}–{sl.stop - 1}", fmt(phi[sl].sum(), 4, signed=True),
                     fmt(float(np.sqrt(np.nansum(se[sl] ** 2))), 4),
                     fmt(sal[sl].sum(), 4, signed=True) if sal is not None else "n/a"))
    est = (results.get("estimates") or {}).get(f"shapley.{desc}")
    if isinstance(est, Mapping) and est.get("values") is not None:
        se = np.asarray(est["values"], dtype=float)  # permutation and query-sampling error together
    order = np.argsort(-phi, kind="stable")
    top = ", ".join(f"{i} ({fmt(phi[i], 4, signed=True)} ± {fmt(se[i], 4)})" for i in order[:3])
    low = ", ".join(f"{i} ({fmt(phi[i], 4, signed=True)} ± {fmt(se[i], 4)})" for i in order[::-1][:3])
    note = estimate_note(results, f"shapley.{desc}")
    lines = [f"**Shapley values of the {desc} scales for mAP** ({doc.get('n_permutations', '?')} sampled "
             f"permutations{'; ' + note + ', ± the s.e. shown' if note else ''}):", "",
             *table(("Scale group", "Scales", "sum of Shapley values", "its s.e.", "sum of saliency s_i"), rows,
                    "llrrr", name=f"shapley_{desc}"), "",
             f"Largest: scales {top}. Smallest: scales {low}."]
    if "mAP_full" in doc and "mAP_none" in doc:
        target = float(doc["mAP_full"]) - float(doc["mAP_none"])
        lines.append(f"Efficiency check: the values sum to {fmt(phi.sum(), 4)}; mAP_full - mAP_none = "
                     f"{fmt(doc['mAP_full'], 4)} - {fmt(doc['mAP_none'], 4)} = {fmt(target, 4)} "
                     f"({'equal' if abs(phi.sum() - target) < 1e-9 else 'NOT equal'}).")
    return lines + [""]


def _interaction_lines(desc: str, doc: Mapping[str, Any], results: Mapping[str, Any] | None = None) -> list[str]:
    """The strongest pairwise-masking interactions of one descriptor (with their error bars when estimated)."""
    est = ((results or {}).get("estimates") or {}).get(f"interactions.{desc}")
    se = np.asarray(est["matrix"], dtype=float) if isinstance(est, Mapping) and est.get("matrix") else None
    rows = [(e["i"], e["j"], fmt(e["interaction"], 4, signed=True)
             + (f" ± {fmt(se[e['i'], e['j']], 4)}" if se is not None else "")) for e in doc["strongest"]]
    note = estimate_note(results or {}, f"interactions.{desc}")
    lines = [f"**Pairwise masking interactions of the {desc} scales** (I_ij = drop(i, j) - drop(i) - drop(j); "
             f"{doc.get('n_pairs', '?')} pairs{'; ' + note + ', ± SE' if note else ''}), strongest first:", "",
             *table(("scale i", "scale j", "I_ij"), rows, "rrr", name=f"interactions_{desc}"), ""]
    matrix = doc.get("matrix")
    if matrix is not None:
        M = np.asarray(matrix, dtype=float)
        off = M[~np.eye(M.shape[0], dtype=bool)] if M.ndim == 2 and M.shape[0] == M.shape[1] else M.ravel()
        if off.size:
            lines += [f"Over all pairs: mean I_ij {fmt(off.mean(), 4, signed=True)}, {int((off > 0).sum() // 2)} "
                      f"pairs > 0 (masking both hurts more than the sum), {int((off < 0).sum() // 2)} pairs < 0 "
                      "(each scale partly carries the other's information).", ""]
    return lines


def beyond_the_paper(results: Mapping[str, Any]) -> list[str]:
    present = [k for k in ("shapley", "interactions") if results.get(k)]
    if not present:
        raise MissingResult("interactions / shapley")
    lines = ["## Beyond the paper: Shapley values and scale interactions", "",
             "The paper names single-scale masking's blindness to joint contributions as a limitation; these are "
             "the analysis's answers (no paper column: the paper has no such numbers).", ""]
    for key in present:
        node = results[key]
        for desc, doc in (node.items() if isinstance(node, Mapping) else []):
            try:
                if key == "shapley" and isinstance(doc, Mapping) and "values" in doc:
                    lines += _shapley_lines(results, str(desc), doc)
                    continue
                if key == "interactions" and isinstance(doc, Mapping) and "strongest" in doc:
                    lines += _interaction_lines(str(desc), doc, results)
                    continue
            except (KeyError, TypeError, ValueError):
                pass  # an unexpected layout: fall back to the generic summary below
            items: list[str] = []
            _summary_items(doc, f"{key}.{desc}", items)
            lines += [f"- {item}" for item in items] + [""]
    return lines


# ---- figures and assembly ---------------------------------------------------------------------------------------
def figures_section(outcomes: Sequence[FigureOutcome]) -> list[str]:
    """Each figure under its title and caption (the titles are here, not in the images), with its PDF and SVG."""
    lines = ["## Figures", ""]
    for f in outcomes:
        if f.not_applicable:
            continue  # named once under "Not applicable"
        lines.append(f"### Figure {f.number}: {f.title}")
        lines.append("")
        if f.file:
            stem = f.file.rsplit(".", 1)[0]
            lines += [f"![Figure {f.number}: {f.title}]({f.file})", "",
                      f"**Figure {f.number}.** {f.caption}", "",
                      f"Also as [PDF]({stem}.pdf) and [SVG]({stem}.svg).", ""]
        else:
            lines += [f"*Skipped: {f.skipped}.*", ""]
    return lines


SECTIONS: Sequence[tuple[str, Callable[[Mapping[str, Any]], list[str]]]] = (
    ("Table 1 (sensitivity)", table1_sensitivity),
    ("Table 2 (retrieval)", table2_retrieval),
    ("Table 3 (scale groups)", table3_scale_groups),
    ("Table 4 (confused pairs)", table4_pairs),
    ("Table 5 (robustness)", table5_robustness),
    ("Table 6 (per class)", table6_per_class),
    ("Beyond the paper", beyond_the_paper),
)


def render_markdown(results: Mapping[str, Any], verdicts: Sequence[Verdict],
                    figures: Sequence[FigureOutcome]) -> str:
    """The whole report.md text (an analysis without HKS and WKS gets its own descriptors' report)."""
    token = summary_mod.set_own(not summary_mod.compares_paper(results))
    try:
        return _render(results, verdicts, figures)
    finally:
        summary_mod.reset_own(token)


def _render(results: Mapping[str, Any], verdicts: Sequence[Verdict], figures: Sequence[FigureOutcome]) -> str:
    lines = header(results, verdicts) + claims_section(verdicts, results)
    try:
        lines += confidence_section_lines(results)
    except MissingResult:
        pass  # results without a bootstrap: the claims above say so
    skipped: list[str] = []
    not_applicable: list[str] = []
    for name, build in SECTIONS:
        try:
            lines += build(results)
        except summary_mod.NotApplicable as exc:
            not_applicable.append(str(exc))
        except MissingResult as exc:
            skipped.append(f"{name}: the results have no usable `{exc.key}`")
            if not name.startswith("Beyond"):
                lines += [f"## {name.split(' (')[0]}: skipped", "", f"*Skipped: the results have no usable "
                          f"`{exc.key}`.*", ""]
        except (KeyError, TypeError, ValueError) as exc:  # a malformed entry must cost one section, not the report
            skipped.append(f"{name}: malformed results ({type(exc).__name__}: {exc})")
            lines += [f"## {name.split(' (')[0]}: skipped", "", f"*Skipped: malformed results "
                      f"({type(exc).__name__}: {exc}).*", ""]
    lines += figures_section(figures)
    not_applicable += [f"Figure {f.number} ({f.title}): {f.skipped.removeprefix('not applicable: ')}"
                       for f in figures if f.not_applicable and f.skipped]
    skipped += [f"Figure {f.number}: {f.skipped}" for f in figures if f.skipped and not f.not_applicable]
    if not_applicable:
        lines += ["## Not applicable", "", f"To the descriptors analysed ({', '.join(_analysed(results))}):", "",
                  *[f"- {s}" for s in not_applicable], ""]
    if skipped:
        lines += ["## Skipped", "", *[f"- {s}" for s in skipped], ""]
    return "\n".join(lines).rstrip() + "\n"
