"""The paper's claims, each judged reproduced / not reproduced on a results document, with the deciding numbers.

Also the small readers of the results document that the tables and figures share (:func:`lookup`,
:func:`retrieval_metrics`, :func:`group_slices`, :func:`fmt`): a missing key raises :class:`MissingResult`,
which the report turns into "skipped: ..." instead of a crash.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from service.report import paper

# ---- thresholds (stated verbatim in the report) ---------------------------------------------------------------
SHORT_CLOSE_TO_FULL = 0.05  # short-only mAP may fall at most this far below the full descriptor's mAP
WKS_OVER_HKS_MARGIN = 0.0  # WKS mAP must exceed HKS mAP by more than this
CONCAT_TOLERANCE = 0.0  # HKS+WKS mAP may exceed WKS mAP by at most this and still "not help"
HARD5_GAIN_MIN = 0.0  # hard-5 gain (weighted - unweighted) must exceed this
RANDOM_TOLERANCE = 0.0  # random-weight mean mAP may exceed the unweighted mAP by at most this
CROSS_FOLD_TOLERANCE = 0.02  # |cross-fold mAP - saliency-weighted mAP| must be below this
SALIENCY_ZERO_TOL = 1e-9  # |mean saliency| below this is float round-off (masking changed no ranking), i.e. 0
SIGNIFICANCE = 0.01  # p-value bound of the two correlation claims (the paper states p < 0.01 or smaller)

DESCRIPTORS = ("HKS", "WKS")
VERDICT_LABELS = {True: "reproduced", False: "not reproduced", None: "not evaluated"}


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


def group_slices(T: int) -> dict[str, slice]:
    """Short / mid / long scale index ranges for T scales: thirds, 0-10 / 11-21 / 22-31 at T=32."""
    if T < 3:
        raise ValueError(f"T={T}: at least 3 scales are needed for three scale groups")
    first, second = math.ceil(T / 3), math.ceil(2 * T / 3)
    return {"short": slice(0, first), "mid": slice(first, second), "long": slice(second, T)}


def fmt(value: Any, digits: int = 3, *, signed: bool = False) -> str:
    """A number with ``digits`` decimals ("n/a" for None/NaN); ``signed`` adds "+" to non-negative values."""
    if value is None:
        return "n/a"
    try:
        x = float(value)
    except (TypeError, ValueError):
        return str(value)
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
    """One claim of the paper judged on measured numbers."""

    key: str
    claim: str  # the paper's statement
    rule: str  # the test applied, with its threshold
    paper: str  # the paper's numbers behind the claim
    reproduced: bool | None  # None: the results lack the numbers to decide
    evidence: str  # the measured numbers that decide

    @property
    def label(self) -> str:
        return VERDICT_LABELS[self.reproduced]


def _group_maps(results: Mapping[str, Any], desc: str) -> dict[str, float]:
    return {g: number(results, f"scale_groups.{desc}.{g}.mAP") for g in paper.GROUPS}


def _short_dominates(results: Mapping[str, Any]) -> tuple[bool, str]:
    ok, parts = True, []
    for desc in DESCRIPTORS:
        m = _group_maps(results, desc)
        highest = m["short"] > max(m["mid"], m["long"])
        close = m["short"] >= m["full"] - SHORT_CLOSE_TO_FULL
        ok &= highest and close
        parts.append(
            f"{desc}: short {fmt(m['short'])} vs mid {fmt(m['mid'])}, long {fmt(m['long'])}, "
            f"full {fmt(m['full'])} (highest group: {'yes' if highest else 'no'}; "
            f"short - full = {fmt(m['short'] - m['full'], signed=True)})"
        )
    return ok, "; ".join(parts)


def _long_harmful(results: Mapping[str, Any]) -> tuple[bool, str]:
    ok, parts = True, []
    for desc in DESCRIPTORS:
        m = _group_maps(results, desc)
        s = vector(results, f"saliency.{desc}")
        long_mean = float(s[group_slices(s.size)["long"]].mean())
        lowest = m["long"] < min(m["short"], m["mid"])
        ok &= lowest and long_mean < -SALIENCY_ZERO_TOL
        parts.append(
            f"{desc}: long-only mAP {fmt(m['long'])} (lowest group: {'yes' if lowest else 'no'}), "
            f"mean long-scale saliency {fmt_small(long_mean)}"
        )
    return ok, "; ".join(parts)


def _wks_beats_hks(results: Mapping[str, Any]) -> tuple[bool, str]:
    h, w = retrieval_number(results, "HKS", "mAP"), retrieval_number(results, "WKS", "mAP")
    return w - h > WKS_OVER_HKS_MARGIN, f"WKS mAP {fmt(w)} vs HKS {fmt(h)} (difference {fmt(w - h, signed=True)})"


def _concat_no_help(results: Mapping[str, Any]) -> tuple[bool, str]:
    c, w = retrieval_number(results, "HKS+WKS", "mAP"), retrieval_number(results, "WKS", "mAP")
    return c - w <= CONCAT_TOLERANCE, f"HKS+WKS mAP {fmt(c)} vs WKS {fmt(w)} (difference {fmt(c - w, signed=True)})"


def _weighting_helps_hard(results: Mapping[str, Any]) -> tuple[bool, str]:
    u = number(results, "robustness.unweighted.hard5_mAP")
    s = number(results, "robustness.saliency_weighted.hard5_mAP")
    return s - u > HARD5_GAIN_MIN, f"hard-5 mAP {fmt(u)} -> {fmt(s)} (gain {fmt(s - u, signed=True)})"


def _random_no_help(results: Mapping[str, Any]) -> tuple[bool, str]:
    r = number(results, "robustness.random.mAP_mean")
    u = number(results, "robustness.unweighted.mAP")
    std = results.get("robustness", {}).get("random", {}).get("mAP_std")
    spread = f" ± {fmt(std)}" if std is not None else ""
    return r - u <= RANDOM_TOLERANCE, (
        f"random-weight mAP {fmt(r)}{spread} vs unweighted {fmt(u)} (difference {fmt(r - u, signed=True)})"
    )


def _cross_fold_matches(results: Mapping[str, Any]) -> tuple[bool, str]:
    c = number(results, "robustness.cross_fold.mAP")
    s = number(results, "robustness.saliency_weighted.mAP")
    return abs(c - s) < CROSS_FOLD_TOLERANCE, (
        f"cross-fold mAP {fmt(c)} vs saliency-weighted {fmt(s)} (|difference| {fmt(abs(c - s))})"
    )


def _similarity_predicts_confusion(results: Mapping[str, Any]) -> tuple[bool, str]:
    rho = number(results, "overlap.spearman.rho")
    p = number(results, "overlap.spearman.p")
    top = results.get("overlap", {}).get("top_quartile_confusion")
    bottom = results.get("overlap", {}).get("bottom_quartile_confusion")
    extra = f"; closest 25% mean confusion {fmt(top, 4)} vs farthest 25% {fmt(bottom, 4)}" if top is not None else ""
    return rho > 0 and p < SIGNIFICANCE, f"Spearman rho {fmt(rho)} (p = {fmt_p(p)}){extra}"


def _gain_on_hard(results: Mapping[str, Any]) -> tuple[bool, str]:
    rho = number(results, "robustness.gain_vs_baseline_spearman.rho")
    p = number(results, "robustness.gain_vs_baseline_spearman.p")
    return rho < 0 and p < SIGNIFICANCE, f"Spearman rho {fmt(rho)} (p = {fmt_p(p)})"


@dataclass(frozen=True)
class _Claim:
    key: str
    claim: str
    rule: str
    paper: str
    judge: Callable[[Mapping[str, Any]], tuple[bool, str]]


CLAIMS: Sequence[_Claim] = (
    _Claim(
        "short_scales_dominate",
        "Short scales dominate retrieval (for HKS and WKS).",
        f"for both descriptors the short group has the highest mAP of short/mid/long and "
        f"short mAP >= full mAP - {SHORT_CLOSE_TO_FULL}",
        "HKS short 0.699 / mid 0.625 / long 0.348 / full 0.714; WKS short 0.836 / mid 0.683 / long 0.362 / full 0.810",
        _short_dominates,
    ),
    _Claim(
        "long_scales_harmful",
        "Long scales are harmful (for HKS and WKS).",
        f"for both descriptors the long group has the lowest mAP and the mean saliency over the long scales is "
        f"< -{SALIENCY_ZERO_TOL:.0e} (below that it is round-off, i.e. 0)",
        "HKS long 0.348, WKS long 0.362 (lowest groups); long-scale saliency negative in Fig. 3",
        _long_harmful,
    ),
    _Claim(
        "wks_beats_hks",
        "WKS outperforms HKS.",
        f"WKS mAP - HKS mAP > {WKS_OVER_HKS_MARGIN}",
        "WKS 0.810 vs HKS 0.714",
        _wks_beats_hks,
    ),
    _Claim(
        "concatenation_does_not_help",
        "Concatenating HKS and WKS does not improve over WKS alone.",
        f"HKS+WKS mAP - WKS mAP <= {CONCAT_TOLERANCE}",
        "HKS+WKS 0.747 vs WKS 0.810",
        _concat_no_help,
    ),
    _Claim(
        "weighting_helps_hard_classes",
        "Saliency weighting improves the hard classes.",
        f"hard-5 mAP gain (saliency-weighted - unweighted) > {HARD5_GAIN_MIN}",
        f"hard-5 {paper.HARD5_UNWEIGHTED} -> {paper.HARD5_WEIGHTED} (gain {paper.HARD5_GAIN})",
        _weighting_helps_hard,
    ),
    _Claim(
        "random_weights_do_not_help",
        "Random non-negative scale weights do not reproduce the gain.",
        f"mean random-weight mAP - unweighted mAP <= {RANDOM_TOLERANCE}",
        "random 0.804 ± 0.017 vs unweighted 0.810",
        _random_no_help,
    ),
    _Claim(
        "cross_fold_matches",
        "Cross-fold weights match the full saliency weights.",
        f"|cross-fold mAP - saliency-weighted mAP| < {CROSS_FOLD_TOLERANCE}",
        "cross-fold 0.865 vs saliency-weighted 0.867",
        _cross_fold_matches,
    ),
    _Claim(
        "similarity_predicts_confusion",
        "Descriptor similarity of class pairs correlates with their confusion.",
        f"Spearman rho of (-distance, confusion) > 0 with p < {SIGNIFICANCE}",
        f"Spearman {paper.SPEARMAN_RHO} (p < 1e-25), Pearson {paper.PEARSON_R}; quartiles "
        f"{paper.TOP_QUARTILE_CONFUSION} vs {paper.BOTTOM_QUARTILE_CONFUSION}",
        _similarity_predicts_confusion,
    ),
    _Claim(
        "gain_concentrates_on_hard_classes",
        "The per-class gain is negatively correlated with the baseline per-class mAP.",
        f"Spearman rho of (gain, baseline WKS mAP) < 0 with p < {SIGNIFICANCE}",
        f"Spearman {paper.GAIN_VS_BASELINE_SPEARMAN} (p < 0.01)",
        _gain_on_hard,
    ),
)


def evaluate_claims(results: Mapping[str, Any]) -> list[Verdict]:
    """Every claim of :data:`CLAIMS` judged on ``results``; a claim whose numbers are missing is "not evaluated"."""
    verdicts = []
    for c in CLAIMS:
        try:
            reproduced, evidence = c.judge(results)
        except (MissingResult, ValueError) as exc:
            key = exc.key if isinstance(exc, MissingResult) else str(exc)
            reproduced, evidence = None, f"results have no usable `{key}`"
        verdicts.append(Verdict(c.key, c.claim, c.rule, c.paper, None if reproduced is None else bool(reproduced),
                                evidence))
    return verdicts
