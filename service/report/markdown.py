"""report.md: the paper's Tables 1-6 in its layout, each measured value beside the paper's, the claims and figures.

Every section is built by one function from the results document; a section whose keys are missing becomes a
one-line "skipped" note naming the key, so a partial results document still yields a report.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from service.report import claims as claims_mod
from service.report import paper
from service.report import summary as summary_mod
from service.report.beyond import beyond_the_paper
from service.report.cells import (
    NO_PAPER,
    interval_cell,
    opt,
    paper_cell,
    table,
    table_cell,  # noqa: F401  (callers import it from here)
)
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


def _primary(results: Mapping[str, Any]) -> str:
    return str((results.get("descriptors") or {}).get("primary") or "WKS")


def _analysed(results: Mapping[str, Any]) -> list[str]:
    return [str(d) for d in ((results.get("descriptors") or {}).get("analysed") or ("HKS", "WKS"))]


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
        "(thresholds are defined in `service/analysis/claims_table.py`).",
        "",
    ]
    for v in verdicts:
        lines.append(f"- **{v.verdict}** `{v.key}` — {v.claim}")
        lines.append(f"  - paper: {v.paper}")
        if v.verdict == claims_mod.NOT_EVALUATED:
            lines.append(f"  - measured: not evaluated ({v.evidence})")
        else:
            lines.append(f"  - measured: {v.quantity} = {fmt(v.estimate, 4, signed=True)}, 95% interval "
                         f"{interval_cell(v.lo, v.hi, 4, signed=True)}")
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
        rows = [(name, fmt(d.get("estimate"), 4, signed=True), interval_cell(d.get("lo"), d.get("hi"), 4, signed=True),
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
                rows.append((label, fmt(d.get("estimate"), 3), interval_cell(d.get("lo"), d.get("hi"))))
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
        ref = {d: ("±0.000" if baseline else paper_cell(p.get(d), signed=True)) for d in ("HKS", "WKS")}
        rows.append((K, T, opt(m, "HKS_delta", signed=True), ref["HKS"], opt(m, "WKS_delta", signed=True),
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
            cell = opt(m, metric)
            if metric in ci and cell != "n/a":
                cell += " " + interval_cell(ci[metric].get("lo"), ci[metric].get("hi"))
            row += [cell, paper_cell(p.get(metric))]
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
                row += [opt(m, metric), paper_cell(ref.get(metric)) if ref else NO_PAPER]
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
        rows.append((rank, p["a"], p["b"], fmt(p.get("confusion")), paper_cell(ref and ref[0]),
                     fmt(p.get("distance")), paper_cell(ref and ref[1])))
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
        ("Pearson r (-distance vs confusion)", opt(pearson, "r"), fmt(paper.PEARSON_R)),
        ("Pearson p", fmt_p(pearson.get("p")), f"< {paper.PEARSON_P_BOUND:.0e}"),
        ("Spearman rho", opt(spearman, "rho"), fmt(paper.SPEARMAN_RHO)),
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
        (f"{P} unweighted", opt(rob.get("unweighted"), "mAP"), fmt(p["unweighted"]["mAP"]),
         opt(rob.get("unweighted"), "hard5_mAP"), fmt(p["unweighted"]["hard5_mAP"])),
        (f"{P} random-weighted", pm("mAP_mean", "mAP_std"), f"{fmt(p['random']['mAP_mean'])} ± "
         f"{fmt(p['random']['mAP_std'])}", pm("hard5_mean", "hard5_std"),
         f"{fmt(p['random']['hard5_mean'])} ± {fmt(p['random']['hard5_std'])}"),
        (f"{P} cross-fold weighted", opt(rob.get("cross_fold"), "mAP"), fmt(p["cross_fold"]["mAP"]),
         opt(rob.get("cross_fold"), "hard5_mAP"), fmt(p["cross_fold"]["hard5_mAP"])),
        (f"{P} saliency-weighted", opt(rob.get("saliency_weighted"), "mAP"), fmt(p["saliency_weighted"]["mAP"]),
         opt(rob.get("saliency_weighted"), "hard5_mAP"), fmt(p["saliency_weighted"]["hard5_mAP"])),
    ]
    if isinstance(rob.get("held_out"), Mapping):
        rows.append((f"{P} held-out weighted (beyond the paper)", opt(rob["held_out"], "mAP"), NO_PAPER,
                     opt(rob["held_out"], "hard5_mAP"), NO_PAPER))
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
        (f"Spearman rho, per-class gain vs baseline {P} mAP", opt(sp, "rho"), fmt(paper.GAIN_VS_BASELINE_SPEARMAN)),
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
                row += [opt(m, key), paper_cell(ref.get(key))]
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
                row += [opt(m, key), fmt(ref[key]) if key in ref else "n/a"]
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
