"""The claims of the paper rendered: each claim of :data:`service.analysis.claims_table.CLAIMS` with its verdict
(decided there, REPRODUCED / CONTRADICTED / INCONCLUSIVE from the 95% bootstrap interval of its quantity) and the
evidence the report quotes beside it (:func:`evaluate_claims`, the results' ``claims`` entries).

Also the small readers of the results document that the tables and figures share (:func:`lookup`,
:func:`retrieval_metrics`, :func:`group_slices`, :func:`fmt`): a missing key raises :class:`MissingResult`,
which the report turns into "skipped: ..." instead of a crash.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from service.analysis.claims_table import (  # noqa: F401  (the report's modules and tools read them from here)
    CLAIM_IDS,
    CLAIMS,
    CONTRADICTED,
    INCONCLUSIVE,
    NOT_EVALUATED,
    REPRODUCED,
    VERDICTS,
    Claim,
    as_float,
    decide,
)
from service.analysis.groups import group_slices  # noqa: F401  (the report's modules import it from here)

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


# ---- evidence ---------------------------------------------------------------------------------------------------
def _diff(results: Mapping[str, Any], name: str, label: str | None = None) -> str:
    """One paired difference of the confidence section as text: "label +0.012 [+0.003, +0.020], p = 0.004"."""
    d = confidence_part(results, "differences", name)
    if not d:
        return ""
    return (f"{label or name} {fmt(d.get('estimate'), signed=True)} [{fmt(d.get('lo'), signed=True)}, "
            f"{fmt(d.get('hi'), signed=True)}], p = {fmt_p(d.get('p'))}")


def _overlap_evidence(results: Mapping[str, Any], claim: Claim) -> str:
    ov = results.get("overlap") or {}
    parts = []
    if (ov.get("spearman") or {}).get("p") is not None:
        parts.append(f"Spearman p (pairs treated as independent, as the paper) = {fmt_p(ov['spearman']['p'])}")
    if ov.get("top_quartile_confusion") is not None:
        parts.append(f"closest 25% mean confusion {fmt(ov['top_quartile_confusion'], 4)} vs farthest 25% "
                     f"{fmt(ov.get('bottom_quartile_confusion'), 4)}")
    return "; ".join(parts) + ("; interval from resampling classes (class pairs share classes)" if parts else "")


def _quantity_text(text: Callable[[Mapping[str, Any]], str]) -> Callable[[Mapping[str, Any], Claim], str]:
    """Evidence from the claim's own bootstrap quantity as ``text(quantity)``; "" when the results have none."""
    return lambda r, c: text(q) if (q := confidence_part(r, "quantities", c.key)) else ""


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


# How each kind of evidence a claim declares (Claim.evidence) is rendered.
EVIDENCE: Mapping[str, Callable[[Mapping[str, Any], Claim], str]] = {
    "overlap": _overlap_evidence,
    "oscillation": _quantity_text(_oscillation_text),
    "patterns": _quantity_text(_patterns_text),
}


def evidence_text(results: Mapping[str, Any], claim: Claim) -> str:
    """The further measured numbers quoted beside a claim: its paired differences, or its kind of evidence."""
    if claim.differences:
        return "; ".join(t for t in (_diff(results, n) for n in claim.differences) if t)
    return EVIDENCE[claim.evidence](results, claim) if claim.evidence else ""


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
        est, lo, hi = (as_float(q.get(k)) for k in ("estimate", "lo", "hi"))
        try:
            evidence = evidence_text(results, c)
        except (KeyError, TypeError, ValueError):
            evidence = ""
        out.append(Verdict(c.key, c.claim, c.rule, c.paper, c.decide(lo, hi), est, lo, hi, c.quantity, evidence,
                           c.note))
    return out
