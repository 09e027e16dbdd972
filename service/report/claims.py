"""Every claim of the paper, each decided REPRODUCED / CONTRADICTED / INCONCLUSIVE from the 95% bootstrap interval
of the quantity that decides it (the ``confidence`` section, :mod:`service.analysis.confidence`).

Rules (one per claim, stated in the report): a directional claim "q > t" is REPRODUCED when the whole interval lies
above t, CONTRADICTED when it lies at or below t, INCONCLUSIVE otherwise ("q < t" mirrored); an equivalence claim
"|q| < m" is REPRODUCED when the interval lies inside (-m, m), CONTRADICTED when it lies entirely outside, else
INCONCLUSIVE. A claim whose quantity the results lack is NOT EVALUATED. Claim ids are stable (other tools read
``results["claims"]``).

Also the small readers of the results document that the tables and figures share (:func:`lookup`,
:func:`retrieval_metrics`, :func:`group_slices`, :func:`fmt`): a missing key raises :class:`MissingResult`,
which the report turns into "skipped: ..." instead of a crash.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from service.analysis.confidence import SHORT_CLOSE_TO_FULL
from service.analysis.groups import group_slices  # noqa: F401  (the report's modules import it from here)
from service.report import paper

SALIENCY_ZERO_TOL = 1e-9  # |mean saliency| below this is float round-off (masking changed no ranking), i.e. 0

class MissingResult(LookupError):
    """A key the report needs is absent from (or malformed in) the results document."""

    def __init__(self, key: str):
        super().__init__(key)
        self.key = key


def lookup(results: Mapping[str, Any], path: str) -> Any:
    """``results["a"]["b"]`` for ``path="a.b"``; raises :class:`MissingResult` naming the first missing key.

    Keys are split on dots except inside the metric names, so ``retrieval.WKS.P@5`` works.
    """
    node: Any = results
    walked: list[str] = []
    for part in path.split("."):
        walked.append(part)
        if not isinstance(node, Mapping) or part not in node or node[part] is None:
            raise MissingResult(".".join(walked))
        node = node[part]
    return node


def confidence_part(results: Mapping[str, Any], *keys: str) -> Any:
    """``results["confidence"][k1][k2]...``, or ``{}`` where a level is missing or null (a lenient :func:`lookup`
    for the optional parts of the bootstrap section)."""
    node = results.get("confidence") or {}
    for key in keys:
        node = node.get(key) or {}
    return node


def number(results: Mapping[str, Any], path: str) -> float:
    """A finite float at ``path`` (:class:`MissingResult` when absent, not numeric or NaN)."""
    value = lookup(results, path)
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise MissingResult(path) from None
    if not math.isfinite(out):
        raise MissingResult(path)
    return out


def vector(results: Mapping[str, Any], path: str) -> np.ndarray:
    """A non-empty 1-D float array at ``path``."""
    value = lookup(results, path)
    try:
        out = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise MissingResult(path) from None
    if out.ndim != 1 or out.size == 0:
        raise MissingResult(path)
    return out


def _canonical_method(name: str) -> str:
    # "HKS + WKS", "HKS+WKS" and "hks+wks" are the same method.
    return "".join(str(name).split()).lower()


def retrieval_metrics(results: Mapping[str, Any], method: str) -> Mapping[str, Any]:
    """The {mAP, P@5, Top-1} entry of ``results["retrieval"]`` for ``method``, ignoring spaces and case."""
    table = lookup(results, "retrieval")
    if not isinstance(table, Mapping):
        raise MissingResult("retrieval")
    wanted = _canonical_method(method)
    for key, value in table.items():
        if _canonical_method(key) == wanted and isinstance(value, Mapping):
            return value
    raise MissingResult(f"retrieval.{method}")


def retrieval_number(results: Mapping[str, Any], method: str, metric: str) -> float:
    """One metric of one retrieval method as a finite float."""
    entry = retrieval_metrics(results, method)
    try:
        return number({method: entry}, f"{method}.{metric}")
    except MissingResult:
        raise MissingResult(f"retrieval.{method}.{metric}") from None


def fmt(value: Any, digits: int = 3, *, signed: bool = False) -> str:
    """A number with ``digits`` decimals ("n/a" for None/NaN); ``signed`` adds "+" to non-negative values."""
    if value is None:
        return "n/a"
    try:
        x = float(value)
    except (TypeError, ValueError):
        return str(value)
    if math.isinf(x):
        return ("+inf" if signed else "inf") if x > 0 else "-inf"
    if not math.isfinite(x):
        return "n/a"
    text = f"{x:+.{digits}f}" if signed else f"{x:.{digits}f}"
    if float(text) == 0:  # tiny negatives would print as "-0.000"
        text = text.replace("-", "+" if signed else "")
    return text


def fmt_small(value: float) -> str:
    """A signed number that may be tiny: 4 decimals, scientific below 1e-3 so its sign stays visible."""
    x = float(value)
    if abs(x) < SALIENCY_ZERO_TOL:
        return f"0 ({x:.1e} is round-off: masking changed no ranking)"
    return f"{x:+.4f}" if abs(x) >= 1e-3 else f"{x:+.1e}"


def fmt_p(value: Any) -> str:
    """A p-value: scientific notation below 0.001 (the paper quotes bounds such as 1e-25)."""
    if value is None:
        return "n/a"
    x = float(value)
    if not math.isfinite(x):
        return "n/a"
    return f"{x:.1e}" if x < 1e-3 else f"{x:.3f}"


# ---- verdicts ---------------------------------------------------------------------------------------------------
REPRODUCED, CONTRADICTED, INCONCLUSIVE, NOT_EVALUATED = "REPRODUCED", "CONTRADICTED", "INCONCLUSIVE", "NOT EVALUATED"
VERDICTS = (REPRODUCED, CONTRADICTED, INCONCLUSIVE, NOT_EVALUATED)

CROSS_FOLD_MARGIN = 0.02  # |cross-fold mAP - saliency-weighted mAP| must lie within this ("closely matches")
TWO_ORDERS = 100.0  # "two orders of magnitude"
DISTINCT_RHO = 0.5  # HKS and WKS curves are "distinct" unless their rank correlation over scales reaches this
CONCENTRATED_SHARE = 0.5  # "concentrates": more than half of the positive WKS saliency in the first third
HKS_STABLE_MARGIN = 0.05  # "HKS remains stable": every |delta mAP| of Table 1 below this (the paper's max: 0.048)
BOTH_STATEMENTS = ("The paper states both: Discussion, \"for HKS, short diffusion times provide strong retrieval "
                   "signal\" and two sentences later \"HKS relies more on mid-range diffusion times\" (Section 5.3: "
                   "\"HKS shows a broader mid-range dependence with notable negative contributions at short "
                   "scales\"). Both are checked on the same quantity, so at most one can be reproduced.")


@dataclass(frozen=True)
class Verdict:
    """One claim of the paper decided on the interval of its quantity."""

    key: str  # the stable claim id
    claim: str  # the paper's statement
    rule: str  # the test applied, with its threshold
    paper: str  # the paper's number(s) behind the claim
    verdict: str  # one of VERDICTS
    estimate: float | None
    lo: float | None
    hi: float | None
    quantity: str  # what estimate/lo/hi measure
    evidence: str = ""  # further measured numbers
    note: str = ""

    @property
    def label(self) -> str:
        return self.verdict

    @property
    def reproduced(self) -> bool | None:
        """True / False for REPRODUCED / CONTRADICTED, None otherwise."""
        return {REPRODUCED: True, CONTRADICTED: False}.get(self.verdict)

    def as_dict(self) -> dict[str, Any]:
        """The results.json ``claims`` entry."""
        def j(x: float | None) -> float | str | None:  # JSON has no infinity: an unbounded ratio is "inf"
            return ("inf" if x > 0 else "-inf") if x is not None and math.isinf(x) else x

        return {"id": self.key, "verdict": self.verdict, "estimate": j(self.estimate), "lo": j(self.lo),
                "hi": j(self.hi),
                "rule": self.rule, "claim": self.claim, "paper": self.paper, "quantity": self.quantity,
                "evidence": self.evidence, "note": self.note}


@dataclass(frozen=True)
class _Claim:
    key: str
    claim: str
    paper: str
    quantity: str  # what is measured, in words
    op: str  # ">", "<" or "equiv"
    threshold: float  # t for ">"/"<", the margin m for "equiv"
    source: str = ""  # path in the results document of the {estimate, lo, hi} (default confidence.quantities.<key>)
    note: str = ""
    evidence: Callable[[Mapping[str, Any]], str] | None = None

    @property
    def rule(self) -> str:
        t = f"{self.threshold:g}"
        if self.op == "equiv":
            return (f"95% interval of [{self.quantity}] inside (-{t}, {t}): REPRODUCED; entirely outside: "
                    "CONTRADICTED; else INCONCLUSIVE")
        other = "<=" if self.op == ">" else ">="
        return (f"95% interval of [{self.quantity}] entirely {self.op} {t}: REPRODUCED; entirely {other} {t}: "
                "CONTRADICTED; else INCONCLUSIVE")


def _as_float(x: Any) -> float | None:
    if x is None:
        return None
    if isinstance(x, str) and x in ("inf", "-inf"):
        return float(x)
    try:
        out = float(x)
    except (TypeError, ValueError):
        return None
    return None if math.isnan(out) else out


def decide(op: str, threshold: float, lo: float | None, hi: float | None) -> str:
    """The three-way verdict of an interval [lo, hi] under the rule (op, threshold)."""
    if lo is None or hi is None:
        return INCONCLUSIVE
    # A degenerate interval at the threshold (e.g. a saliency that is exactly 0 in every resample: masking changed
    # no ranking) shows the claimed strict inequality is false: CONTRADICTED, not INCONCLUSIVE.
    if op == ">":
        return REPRODUCED if lo > threshold else CONTRADICTED if hi <= threshold else INCONCLUSIVE
    if op == "<":
        return REPRODUCED if hi < threshold else CONTRADICTED if lo >= threshold else INCONCLUSIVE
    if op == "equiv":
        if -threshold < lo and hi < threshold:
            return REPRODUCED
        return CONTRADICTED if (lo >= threshold or hi <= -threshold) else INCONCLUSIVE
    raise ValueError(f"unknown rule {op!r}")


def _diff(results: Mapping[str, Any], name: str, label: str | None = None) -> str:
    """One paired difference of the confidence section as text: "label +0.012 [+0.003, +0.020], p = 0.004"."""
    d = confidence_part(results, "differences", name)
    if not d:
        return ""
    return (f"{label or name} {fmt(d.get('estimate'), signed=True)} [{fmt(d.get('lo'), signed=True)}, "
            f"{fmt(d.get('hi'), signed=True)}], p = {fmt_p(d.get('p'))}")


def _diffs(*names: str) -> Callable[[Mapping[str, Any]], str]:
    return lambda r: "; ".join(t for t in (_diff(r, n) for n in names) if t)


def _overlap_evidence(results: Mapping[str, Any]) -> str:
    ov = results.get("overlap") or {}
    parts = []
    if (ov.get("spearman") or {}).get("p") is not None:
        parts.append(f"Spearman p (pairs treated as independent, as the paper) = {fmt_p(ov['spearman']['p'])}")
    if ov.get("top_quartile_confusion") is not None:
        parts.append(f"closest 25% mean confusion {fmt(ov['top_quartile_confusion'], 4)} vs farthest 25% "
                     f"{fmt(ov.get('bottom_quartile_confusion'), 4)}")
    return "; ".join(parts) + ("; interval from resampling classes (class pairs share classes)" if parts else "")


def _quantity_evidence(name: str, text: Callable[[Mapping[str, Any]], str]) -> Callable[[Mapping[str, Any]], str]:
    """Evidence from the bootstrap quantity ``name`` as ``text(quantity)``; "" when the results have none."""
    return lambda r: text(q) if (q := confidence_part(r, "quantities", name)) else ""


def _oscillation_text(q: Mapping[str, Any]) -> str:
    tv = q.get("total_variation") or {}
    return (f"sign changes per fingerprint, hardest {q.get('hard_sign_changes')} vs easiest "
            f"{q.get('easy_sign_changes')}; total variation hardest - easiest {fmt(tv.get('estimate'), 4)} "
            f"[{fmt(tv.get('lo'), 4)}, {fmt(tv.get('hi'), 4)}]")


def _patterns_text(q: Mapping[str, Any]) -> str:
    groups = q.get("argmax_group") or {}
    if not groups:
        return ""
    return (f"largest saliency in the {groups.get('HKS')} group for HKS and the {groups.get('WKS')} group for WKS "
            f"(groups differ in {100 * float(q.get('argmax_groups_differ_fraction', 0)):.0f}% of resamples)")


def _holm_evidence(results: Mapping[str, Any]) -> str:
    sig = confidence_part(results, "saliency_significance")
    return "; ".join(f"{d}: {v['above']} of {v['n_scales']} scales significantly > 0, {v['below']} < 0 (Holm)"
                     for d, v in sig.items())


_P = paper
CLAIMS: Sequence[_Claim] = (
    # --- the nine of the first round (ids kept) ---
    _Claim("short_scales_dominate", "Short scales dominate retrieval (for HKS and WKS).",
           "HKS short 0.699 / mid 0.625 / long 0.348 / full 0.714; WKS short 0.836 / mid 0.683 / long 0.362 / "
           "full 0.810 (smallest margin +0.035)",
           f"smallest of short - mid, short - long, short - full + {SHORT_CLOSE_TO_FULL:g} over HKS and WKS (mAP)",
           ">", 0.0,
           evidence=_diffs("HKS short-mid", "HKS short-long", "HKS short-full", "WKS short-mid", "WKS short-long",
                           "WKS short-full")),
    _Claim("long_scales_harmful", "Long scales are harmful (for HKS and WKS).",
           "HKS long 0.348, WKS long 0.362 (lowest groups); long-scale saliency negative in Fig. 3",
           "smallest of min(short, mid) - long mAP and -(mean saliency over the long scales), over HKS and WKS",
           ">", 0.0, evidence=_diffs("HKS mean saliency long", "WKS mean saliency long")),
    _Claim("wks_beats_hks", "WKS outperforms HKS.", "WKS 0.810 vs HKS 0.714 (+0.096)",
           "WKS mAP - HKS mAP", ">", 0.0),
    _Claim("concatenation_does_not_help", "Concatenating HKS and WKS does not improve over WKS alone.",
           "HKS+WKS 0.747 vs WKS 0.810 (-0.063)", "HKS+WKS mAP - WKS mAP", "<", 0.0),
    _Claim("weighting_helps_hard_classes", "Saliency weighting improves the hard classes.",
           f"hard-5 {_P.HARD5_UNWEIGHTED} -> {_P.HARD5_WEIGHTED} (gain +{_P.HARD5_GAIN})",
           "hard-5 mAP, saliency-weighted - unweighted WKS (hard-5 fixed as measured)", ">", 0.0),
    _Claim("random_weights_do_not_help", "Random non-negative scale weights fail to reproduce the saliency-weighted "
           "gain.", "random 0.804 ± 0.017 vs saliency-weighted 0.867 (-0.063)",
           "mean random-weight mAP - saliency-weighted mAP", "<", 0.0),
    _Claim("cross_fold_matches", "Cross-fold weighted retrieval closely matches the full saliency result.",
           "cross-fold 0.865 vs saliency-weighted 0.867 (-0.002)", "cross-fold mAP - saliency-weighted mAP",
           "equiv", CROSS_FOLD_MARGIN, evidence=_diffs("crossfold-weighted hard5")),
    _Claim("similarity_predicts_confusion", "Descriptor similarity of class pairs correlates with their confusion "
           "(Spearman).", f"Spearman {_P.SPEARMAN_RHO} (p < 1e-25)",
           "Spearman rho of (-distance, confusion) over class pairs, classes resampled", ">", 0.0,
           evidence=_overlap_evidence),
    _Claim("gain_concentrates_on_hard_classes", "The per-class gain is negatively correlated with the baseline "
           "per-class mAP.", f"Spearman {_P.GAIN_VS_BASELINE_SPEARMAN} (p < 0.01)",
           "Spearman rho of (per-class gain, per-class unweighted WKS mAP)", "<", 0.0),
    # --- the claims of the paper's abstract, results and discussion beyond the first nine ---
    _Claim("weighting_improves_overall", "Saliency-weighted WKS improves overall mAP (the headline).",
           "0.810 -> 0.867 (+0.057)", "saliency-weighted WKS mAP - WKS mAP", ">", 0.0),
    _Claim("weighted_beats_short_only", "Saliency-weighted WKS outperforms the short-only WKS baseline (Table 3).",
           "0.867 vs 0.836 (+0.031)", "saliency-weighted WKS mAP - WKS short-only mAP", ">", 0.0),
    _Claim("random_below_unweighted", "Random weighting performs below the unweighted baseline.",
           "0.804 vs 0.810 (-0.006)", "mean random-weight mAP - unweighted WKS mAP", "<", 0.0),
    _Claim("confusion_two_orders", "Similar class pairs confuse at rates two orders of magnitude higher than "
           "dissimilar pairs.", "0.055 vs 0.0004 (about 137x)",
           "mean confusion of the 25% closest pairs / of the 25% farthest, classes resampled", ">", TWO_ORDERS,
           evidence=_overlap_evidence),
    _Claim("hard_classes_oscillate", "Hard categories exhibit unstable, oscillating scale dependence (easy ones "
           "flat).", "qualitative (Fig. 4: bird2, dino ske oscillate; flamingo, two balls flat)",
           "mean sign changes along the WKS fingerprint, 5 hardest - 5 easiest classes", ">", 0.0,
           evidence=_quantity_evidence("hard_classes_oscillate", _oscillation_text)),
    _Claim("distinct_hks_wks_patterns", "HKS and WKS exhibit distinct scale dependence.",
           "qualitative (Fig. 3)", "Spearman rho between the HKS and WKS saliency curves over scale position", "<",
           DISTINCT_RHO, evidence=_quantity_evidence("distinct_hks_wks_patterns", _patterns_text)),
    _Claim("wks_low_energy", "WKS concentrates its discriminative power at low energy scales.",
           "qualitative (Fig. 3, Discussion)", "share of the positive WKS saliency in the first third of the scales",
           ">", CONCENTRATED_SHARE, evidence=_diffs("WKS mean saliency short", "WKS mean saliency long")),
    _Claim("wks_more_sensitive_to_T", "WKS is more sensitive to T than HKS (Table 1).",
           "max |delta| over T at K = 100: WKS 0.272 vs HKS 0.001 (+0.271)",
           "max over T of |delta mAP| at the analysis K, WKS - HKS", ">", 0.0),
    # --- further claims found in the paper ---
    _Claim("hks_short_scales_strong", "For HKS, short diffusion times provide strong retrieval signal "
           "(Discussion).", "qualitative", "HKS mean saliency over short scales - over mid scales", ">", 0.0,
           note=BOTH_STATEMENTS, evidence=_diffs("HKS mean saliency short", "HKS mean saliency mid")),
    _Claim("hks_relies_on_mid_range", "HKS relies more on mid-range diffusion times (Discussion; Section 5.3).",
           "qualitative", "HKS mean saliency over short scales - over mid scales", "<", 0.0, note=BOTH_STATEMENTS,
           evidence=_diffs("HKS mean saliency short", "HKS mean saliency mid")),
    _Claim("weighted_highest_map", "Saliency-weighted WKS achieves the highest overall mAP (Table 2).",
           "0.867 vs WKS 0.810, HKS+WKS 0.747, HKS 0.714 (smallest margin +0.057)",
           "smallest of weighted mAP - HKS, - WKS, - HKS+WKS mAP", ">", 0.0),
    _Claim("gain_larger_on_hard", "The improvement is most pronounced on hard categories.",
           "hard-5 gain 0.156 vs overall 0.057 (+0.099)", "hard-5 gain - overall gain (saliency-weighted WKS)", ">",
           0.0),
    _Claim("wks_short_beats_full", "For WKS, short scales alone beat the full descriptor (the remaining scales "
           "introduce noise).", "0.836 vs 0.810 (+0.026)", "WKS short-only mAP - WKS mAP", ">", 0.0),
    _Claim("long_below_full", "Long scales alone perform substantially worse than the full descriptors.",
           "HKS 0.348 vs 0.714, WKS 0.362 vs 0.810 (smallest gap 0.366)",
           "smallest of full - long-only mAP over HKS and WKS", ">", 0.0),
    _Claim("similarity_pearson", "Descriptor similarity of class pairs correlates with their confusion (Pearson).",
           f"Pearson {_P.PEARSON_R} (p < 1e-12)",
           "Pearson r of (-distance, confusion) over class pairs, classes resampled", ">", 0.0),
    _Claim("wks_degrades_low_T", "WKS degrades substantially at T = 16 (Table 1).", "-0.272 at K = 100",
           "WKS mAP at the smallest T of the grid (analysis K) - WKS mAP", "<", 0.0),
    _Claim("wks_improves_high_T", "Denser WKS sampling (T = 64) can further improve retrieval (Table 1).",
           "+0.089 at K = 100", "WKS mAP at the largest T of the grid (analysis K) - WKS mAP", ">", 0.0),
    _Claim("hks_stable_under_K_T", "HKS performance remains stable across the evaluated K and T (Table 1).",
           "largest |delta| 0.048", "max over the Table 1 grid of |delta HKS mAP|", "<", HKS_STABLE_MARGIN),
)
CLAIM_IDS = tuple(c.key for c in CLAIMS)


def evaluate_claims(results: Mapping[str, Any]) -> list[Verdict]:
    """Every claim of :data:`CLAIMS` decided on ``results["confidence"]``; NOT EVALUATED when it lacks the
    claim's quantity (e.g. results written before the bootstrap, or a descriptor set the analysis did not have)."""
    quantities = confidence_part(results, "quantities") if isinstance(results, Mapping) else {}
    out = []
    for c in CLAIMS:
        q = quantities.get(c.key)
        if not isinstance(q, Mapping):
            reason = ("the results have no `confidence` section (run the analysis with n_boot > 0)"
                      if not quantities else f"the results have no usable `confidence.quantities.{c.key}`")
            out.append(Verdict(c.key, c.claim, c.rule, c.paper, NOT_EVALUATED, None, None, None, c.quantity,
                               reason, c.note))
            continue
        est, lo, hi = (_as_float(q.get(k)) for k in ("estimate", "lo", "hi"))
        verdict = decide(c.op, c.threshold, lo, hi)
        try:
            evidence = c.evidence(results) if c.evidence else ""
        except (KeyError, TypeError, ValueError):
            evidence = ""
        out.append(Verdict(c.key, c.claim, c.rule, c.paper, verdict, est, lo, hi, c.quantity, evidence, c.note))
    return out
