"""The claim table: every claim of the paper declared once, with its id, the paper's statement, the paper's number,
the quantity that decides it (in words, and how it is computed from the bootstrap) and its rule.

Rules: a directional claim "q > t" is REPRODUCED when the whole 95% bootstrap interval of q lies above t,
CONTRADICTED when it lies at or below t, INCONCLUSIVE otherwise ("q < t" mirrored); an equivalence claim
"|q| < m" is REPRODUCED when the interval lies inside (-m, m), CONTRADICTED when it lies entirely outside, else
INCONCLUSIVE. A claim whose quantity the results lack is NOT EVALUATED. Claim ids are stable (other tools read
``results["claims"]``).

:func:`service.analysis.confidence.confidence_section` computes every claim's quantity (:func:`claim_quantities`,
the ``confidence.quantities`` section); :mod:`service.report.claims` renders the table, its verdicts and evidence.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from service.analysis import paper
from service.analysis.groups import group_slices
from service.analysis.resampling import MeanTable, Resampler, interval_doc, quiet, row_spearman, sign_changes
from service.descriptors import KINDS

# The methods the claims compare (names of the results' retrieval entries).
PRIMARY = "WKS"
WEIGHTED = "WKS saliency-weighted"
CONCAT = "HKS+WKS"
DESCRIPTORS = KINDS  # the paper's pair: the claims compare HKS with WKS

# Thresholds and margins of the rules.
SHORT_CLOSE_TO_FULL = 0.05  # "short dominates": short-only mAP >= full mAP - this
CROSS_FOLD_MARGIN = 0.02  # |cross-fold mAP - saliency-weighted mAP| must lie within this ("closely matches")
TWO_ORDERS = 100.0  # "two orders of magnitude"
DISTINCT_RHO = 0.5  # HKS and WKS curves are "distinct" unless their rank correlation over scales reaches this
CONCENTRATED_SHARE = 0.5  # "concentrates": more than half of the positive WKS saliency in the first third
HKS_STABLE_MARGIN = 0.05  # "HKS remains stable": every |delta mAP| of Table 1 below this (the paper's max: 0.048)
BOTH_STATEMENTS = ("The paper states both: Discussion, \"for HKS, short diffusion times provide strong retrieval "
                   "signal\" and two sentences later \"HKS relies more on mid-range diffusion times\" (Section 5.3: "
                   "\"HKS shows a broader mid-range dependence with notable negative contributions at short "
                   "scales\"). Both are checked on the same quantity, so at most one can be reproduced.")

# ---- verdicts ---------------------------------------------------------------------------------------------------
REPRODUCED, CONTRADICTED, INCONCLUSIVE, NOT_EVALUATED = "REPRODUCED", "CONTRADICTED", "INCONCLUSIVE", "NOT EVALUATED"
VERDICTS = (REPRODUCED, CONTRADICTED, INCONCLUSIVE, NOT_EVALUATED)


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


# ---- what the quantities are computed from ----------------------------------------------------------------------
def ap(name: str) -> str:
    """The per-query AP vector of a retrieval method."""
    return f"retrieval/{name}/AP"


@dataclass(frozen=True)
class Sensitivity:
    """The Table 1 grid of the analysis: its (K, T) cells and the base cell (the analysis' K and S)."""

    base_K: int
    S_main: int
    grid: Sequence[tuple[int, int]]

    @property
    def other_Ts(self) -> list[int]:
        """The grid's T at the base K other than the analysis' own, ascending."""
        return sorted(T for K, T in self.grid if K == self.base_K and T != self.S_main)


@dataclass(frozen=True)
class ClaimInputs:
    """What the claims' quantities are computed from: the confidence section's earlier phases, built once."""

    means: MeanTable  # point and resampled means of every named per-query vector
    S_of: Mapping[str, int]  # scales of each descriptor with a saliency curve
    sal_est: Mapping[str, np.ndarray]  # its saliency curve (S,)
    sal_boot: Mapping[str, np.ndarray]  # and the curve's replicates (n_boot, S)
    sensitivity: Sensitivity | None  # None without a base cell of Table 1
    rs: Resampler
    codes: np.ndarray  # (N,) class codes
    per_query: Mapping[str, np.ndarray]
    class_map: np.ndarray | None  # (C,) per-class mean AP of the primary (None without it)
    osc_hard: np.ndarray  # the hardest classes of the fingerprint contrast
    easy: np.ndarray  # the easiest, as many
    overlap: Mapping[str, Any]  # the section's overlap intervals

    def interval(self, fn: Callable[[Mapping[str, Any]], Any], **extra: Any) -> dict[str, Any] | None:
        """{estimate, lo, hi, **extra} of ``fn`` over the means (None when a vector it reads is missing)."""
        try:
            e, b = self.means.both(fn)
        except (KeyError, ValueError, IndexError):
            return None
        return {**interval_doc(e, np.asarray(b, dtype=float)), **extra}


Measure = Callable[[ClaimInputs], "dict[str, Any] | None"]


def _of_means(fn: Callable[[Mapping[str, Any]], Any]) -> Measure:
    """A quantity that is a formula of the means (the same formula on the estimate and on every replicate)."""
    return lambda x: x.interval(fn)


def _short_ok(m: Mapping[str, Any], d: str) -> Any:
    short = m[f"group/{d}/short"]
    return np.minimum(np.minimum(short - m[f"group/{d}/mid"], short - m[f"group/{d}/long"]),
                      short - m[ap(d)] + SHORT_CLOSE_TO_FULL)


def _long_scales_harmful(x: ClaimInputs) -> dict[str, Any] | None:
    def long_ok(m: Mapping[str, Any], d: str) -> Any:
        idx = range(x.S_of[d])[group_slices(x.S_of[d])["long"]]
        return np.minimum(np.minimum(m[f"group/{d}/short"], m[f"group/{d}/mid"]) - m[f"group/{d}/long"],
                          -sum(m[f"sal/{d}/{i}"] for i in idx) / len(idx))

    return x.interval(lambda m: np.minimum(long_ok(m, "HKS"), long_ok(m, "WKS")))


# ---- quantities of the saliency curves (replicates of the whole curves) ------------------------------------------
def _distinct_patterns(x: ClaimInputs) -> dict[str, Any] | None:
    if not (all(d in x.sal_est for d in DESCRIPTORS) and x.S_of["HKS"] == x.S_of["WKS"]):
        return None
    sl = group_slices(x.S_of["WKS"])
    e_rho = float(row_spearman(x.sal_est["HKS"], x.sal_est["WKS"]))
    b_rho = row_spearman(x.sal_boot["HKS"], x.sal_boot["WKS"])

    def argmax_group(s: np.ndarray) -> np.ndarray:
        return np.digitize(np.argmax(s, axis=-1), [sl["mid"].start, sl["long"].start])

    names = np.array(["short", "mid", "long"])
    e_groups = {d: str(names[int(argmax_group(x.sal_est[d]))]) for d in DESCRIPTORS}
    differ = float(np.mean(argmax_group(x.sal_boot["HKS"]) != argmax_group(x.sal_boot["WKS"])))
    return {**interval_doc(e_rho, b_rho), "argmax_group": e_groups, "argmax_groups_differ_fraction": differ}


def _wks_low_energy(x: ClaimInputs) -> dict[str, Any] | None:
    if "WKS" not in x.sal_est:
        return None
    sl = group_slices(x.S_of["WKS"])

    def share(s: np.ndarray) -> np.ndarray:
        pos = np.maximum(s, 0.0)
        total = pos.sum(axis=-1)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(total > 0, pos[..., sl["short"]].sum(axis=-1) / np.where(total > 0, total, 1), np.nan)

    return interval_doc(float(share(x.sal_est["WKS"])), share(x.sal_boot["WKS"]))


def _hks_short_minus_mid(x: ClaimInputs) -> dict[str, Any] | None:
    if "HKS" not in x.sal_est:
        return None
    sl = group_slices(x.S_of["HKS"])

    def f(s: np.ndarray) -> np.ndarray:
        return s[..., sl["short"]].mean(axis=-1) - s[..., sl["mid"]].mean(axis=-1)

    return interval_doc(float(f(x.sal_est["HKS"])), f(x.sal_boot["HKS"]))


# ---- quantities of Table 1 (sensitivity to K and T) --------------------------------------------------------------
def _max_abs_delta(s: Sensitivity, kind: str) -> Callable[[Mapping[str, Any]], Any]:
    def fn(m: Mapping[str, Any]) -> Any:
        vals = [np.abs(m[f"sensitivity/{kind}/K{s.base_K}/T{T}"] - m[ap(kind)]) for T in s.other_Ts]
        return np.max(np.stack(vals), axis=0) if vals else np.nan
    return fn


def _wks_more_sensitive(x: ClaimInputs) -> dict[str, Any] | None:
    s = x.sensitivity
    if s is None or not s.other_Ts:
        return None
    wks, hks = _max_abs_delta(s, "WKS"), _max_abs_delta(s, "HKS")
    return x.interval(lambda m: wks(m) - hks(m), K=s.base_K, T=s.other_Ts)


def _wks_at_T(end: int, beyond: Callable[[int, int], bool]) -> Measure:
    """WKS mAP at the smallest (``end`` 0) or largest (-1) other T of the base K, minus WKS mAP, when that T lies
    on the side ``beyond(T, S_main)`` of the analysis' own."""
    def measure(x: ClaimInputs) -> dict[str, Any] | None:
        s = x.sensitivity
        if s is None or not s.other_Ts or not beyond(s.other_Ts[end], s.S_main):
            return None
        T = s.other_Ts[end]
        return x.interval(lambda m: m[f"sensitivity/WKS/K{s.base_K}/T{T}"] - m[ap("WKS")], K=s.base_K, T=T)
    return measure


def _hks_stable(x: ClaimInputs) -> dict[str, Any] | None:
    s = x.sensitivity
    if s is None:
        return None
    cells = [(K, T) for K, T in s.grid if f"sensitivity/HKS/K{K}/T{T}" in x.means]
    if not cells:
        return None
    return x.interval(lambda m: np.max(np.stack(
        [np.abs(m[f"sensitivity/HKS/K{K}/T{T}"] - m[ap("HKS")]) for K, T in cells]), axis=0))


# ---- per-class quantities (class means under the same resampling) ------------------------------------------------
def _gain_concentrates(x: ClaimInputs) -> dict[str, Any] | None:
    if x.class_map is None or ap(WEIGHTED) not in x.per_query:
        return None
    ok_classes = x.rs.classes[np.isfinite(x.class_map)]
    if ok_classes.size < 3:
        return None
    V = np.stack([x.per_query[ap(WEIGHTED)], x.per_query[ap(PRIMARY)]])
    cm = x.rs.class_means(V, ok_classes)  # (B, C, 2)
    with quiet():
        e_cm = np.stack([[np.nanmean(v[x.codes == c]) for v in V] for c in ok_classes])  # (C, 2)
    gain_e, base_e = e_cm[:, 0] - e_cm[:, 1], e_cm[:, 1]
    gain_b, base_b = cm[:, :, 0] - cm[:, :, 1], cm[:, :, 1]
    return interval_doc(float(row_spearman(gain_e, base_e)), row_spearman(gain_b, base_b))


def _total_variation(F: np.ndarray) -> np.ndarray:
    return np.abs(np.diff(F, axis=-1)).sum(axis=-1)


def _hard_classes_oscillate(x: ClaimInputs) -> dict[str, Any] | None:
    if not x.easy.size or PRIMARY not in x.sal_est:
        return None
    S = x.S_of[PRIMARY]
    Vs = np.stack([x.per_query[ap(PRIMARY)] - x.per_query[f"masked/{PRIMARY}/{i}"] for i in range(S)])  # (S, N)
    chosen = np.concatenate([x.osc_hard, x.easy])
    fb = x.rs.class_means(Vs, chosen)  # (B, 2k, S)
    with quiet():
        fe = np.stack([np.nanmean(Vs[:, x.codes == c], axis=1) for c in chosen])  # (2k, S)
    k = x.osc_hard.size

    def contrast(F: np.ndarray, stat: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
        v = stat(F)
        return v[..., :k].mean(axis=-1) - v[..., k:].mean(axis=-1)

    return {**interval_doc(float(contrast(fe, sign_changes)), contrast(fb, sign_changes)),
            "total_variation": interval_doc(float(contrast(fe, _total_variation)), contrast(fb, _total_variation)),
            "hard_sign_changes": sign_changes(fe[:k]).tolist(), "easy_sign_changes": sign_changes(fe[k:]).tolist()}


def _overlap(key: str) -> Measure:
    """An interval of the overlap statistics (class resampling), as the section's ``overlap`` states it."""
    return lambda x: dict(x.overlap[key]) if x.overlap.get(key) else None


# ---- the table --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Claim:
    """One claim of the paper, declared once."""

    key: str  # the stable claim id
    claim: str  # the paper's statement
    paper: str  # the paper's number(s) behind the claim
    quantity: str  # what decides it, in words
    op: str  # ">", "<" or "equiv"
    threshold: float  # t for ">"/"<", the margin m for "equiv"
    measure: Measure  # how the quantity is computed: an {estimate, lo, hi, ...} doc, or None when it cannot be
    differences: tuple[str, ...] = ()  # paired differences of the confidence section quoted as evidence
    evidence: str = ""  # a further kind of evidence the report quotes ("overlap", "oscillation", "patterns")
    note: str = ""

    @property
    def rule(self) -> str:
        t = f"{self.threshold:g}"
        if self.op == "equiv":
            return (f"95% interval of [{self.quantity}] inside (-{t}, {t}): REPRODUCED; entirely outside: "
                    "CONTRADICTED; else INCONCLUSIVE")
        other = "<=" if self.op == ">" else ">="
        return (f"95% interval of [{self.quantity}] entirely {self.op} {t}: REPRODUCED; entirely {other} {t}: "
                "CONTRADICTED; else INCONCLUSIVE")

    def decide(self, lo: float | None, hi: float | None) -> str:
        return decide(self.op, self.threshold, lo, hi)


_P = paper
CLAIMS: Sequence[Claim] = (
    # --- the nine of the first round (ids kept) ---
    Claim("short_scales_dominate", "Short scales dominate retrieval (for HKS and WKS).",
          "HKS short 0.699 / mid 0.625 / long 0.348 / full 0.714; WKS short 0.836 / mid 0.683 / long 0.362 / "
          "full 0.810 (smallest margin +0.035)",
          f"smallest of short - mid, short - long, short - full + {SHORT_CLOSE_TO_FULL:g} over HKS and WKS (mAP)",
          ">", 0.0, _of_means(lambda m: np.minimum(_short_ok(m, "HKS"), _short_ok(m, "WKS"))),
          differences=("HKS short-mid", "HKS short-long", "HKS short-full", "WKS short-mid", "WKS short-long",
                       "WKS short-full")),
    Claim("long_scales_harmful", "Long scales are harmful (for HKS and WKS).",
          "HKS long 0.348, WKS long 0.362 (lowest groups); long-scale saliency negative in Fig. 3",
          "smallest of min(short, mid) - long mAP and -(mean saliency over the long scales), over HKS and WKS",
          ">", 0.0, _long_scales_harmful, differences=("HKS mean saliency long", "WKS mean saliency long")),
    Claim("wks_beats_hks", "WKS outperforms HKS.", "WKS 0.810 vs HKS 0.714 (+0.096)",
          "WKS mAP - HKS mAP", ">", 0.0, _of_means(lambda m: m[ap("WKS")] - m[ap("HKS")])),
    Claim("concatenation_does_not_help", "Concatenating HKS and WKS does not improve over WKS alone.",
          "HKS+WKS 0.747 vs WKS 0.810 (-0.063)", "HKS+WKS mAP - WKS mAP", "<", 0.0,
          _of_means(lambda m: m[ap(CONCAT)] - m[ap("WKS")])),
    Claim("weighting_helps_hard_classes", "Saliency weighting improves the hard classes.",
          f"hard-5 {_P.HARD5_UNWEIGHTED} -> {_P.HARD5_WEIGHTED} (gain +{_P.HARD5_GAIN})",
          "hard-5 mAP, saliency-weighted - unweighted WKS (hard-5 fixed as measured)", ">", 0.0,
          _of_means(lambda m: m[f"hard/{ap(WEIGHTED)}"] - m[f"hard/{ap(PRIMARY)}"])),
    Claim("random_weights_do_not_help", "Random non-negative scale weights fail to reproduce the saliency-weighted "
          "gain.", "random 0.804 ± 0.017 vs saliency-weighted 0.867 (-0.063)",
          "mean random-weight mAP - saliency-weighted mAP", "<", 0.0,
          _of_means(lambda m: m["random_mean"] - m[ap(WEIGHTED)])),
    Claim("cross_fold_matches", "Cross-fold weighted retrieval closely matches the full saliency result.",
          "cross-fold 0.865 vs saliency-weighted 0.867 (-0.002)", "cross-fold mAP - saliency-weighted mAP",
          "equiv", CROSS_FOLD_MARGIN, _of_means(lambda m: m["cross_fold"] - m[ap(WEIGHTED)]),
          differences=("crossfold-weighted hard5",)),
    Claim("similarity_predicts_confusion", "Descriptor similarity of class pairs correlates with their confusion "
          "(Spearman).", f"Spearman {_P.SPEARMAN_RHO} (p < 1e-25)",
          "Spearman rho of (-distance, confusion) over class pairs, classes resampled", ">", 0.0,
          _overlap("spearman"), evidence="overlap"),
    Claim("gain_concentrates_on_hard_classes", "The per-class gain is negatively correlated with the baseline "
          "per-class mAP.", f"Spearman {_P.GAIN_VS_BASELINE_SPEARMAN} (p < 0.01)",
          "Spearman rho of (per-class gain, per-class unweighted WKS mAP)", "<", 0.0, _gain_concentrates),
    # --- the claims of the paper's abstract, results and discussion beyond the first nine ---
    Claim("weighting_improves_overall", "Saliency-weighted WKS improves overall mAP (the headline).",
          "0.810 -> 0.867 (+0.057)", "saliency-weighted WKS mAP - WKS mAP", ">", 0.0,
          _of_means(lambda m: m[ap(WEIGHTED)] - m[ap(PRIMARY)])),
    Claim("weighted_beats_short_only", "Saliency-weighted WKS outperforms the short-only WKS baseline (Table 3).",
          "0.867 vs 0.836 (+0.031)", "saliency-weighted WKS mAP - WKS short-only mAP", ">", 0.0,
          _of_means(lambda m: m[ap(WEIGHTED)] - m[f"group/{PRIMARY}/short"])),
    Claim("random_below_unweighted", "Random weighting performs below the unweighted baseline.",
          "0.804 vs 0.810 (-0.006)", "mean random-weight mAP - unweighted WKS mAP", "<", 0.0,
          _of_means(lambda m: m["random_mean"] - m[ap(PRIMARY)])),
    Claim("confusion_two_orders", "Similar class pairs confuse at rates two orders of magnitude higher than "
          "dissimilar pairs.", "0.055 vs 0.0004 (about 137x)",
          "mean confusion of the 25% closest pairs / of the 25% farthest, classes resampled", ">", TWO_ORDERS,
          _overlap("quartile_ratio"), evidence="overlap"),
    Claim("hard_classes_oscillate", "Hard categories exhibit unstable, oscillating scale dependence (easy ones "
          "flat).", "qualitative (Fig. 4: bird2, dino ske oscillate; flamingo, two balls flat)",
          "mean sign changes along the WKS fingerprint, 5 hardest - 5 easiest classes", ">", 0.0,
          _hard_classes_oscillate, evidence="oscillation"),
    Claim("distinct_hks_wks_patterns", "HKS and WKS exhibit distinct scale dependence.",
          "qualitative (Fig. 3)", "Spearman rho between the HKS and WKS saliency curves over scale position", "<",
          DISTINCT_RHO, _distinct_patterns, evidence="patterns"),
    Claim("wks_low_energy", "WKS concentrates its discriminative power at low energy scales.",
          "qualitative (Fig. 3, Discussion)", "share of the positive WKS saliency in the first third of the scales",
          ">", CONCENTRATED_SHARE, _wks_low_energy, differences=("WKS mean saliency short", "WKS mean saliency long")),
    Claim("wks_more_sensitive_to_T", "WKS is more sensitive to T than HKS (Table 1).",
          "max |delta| over T at K = 100: WKS 0.272 vs HKS 0.001 (+0.271)",
          "max over T of |delta mAP| at the analysis K, WKS - HKS", ">", 0.0, _wks_more_sensitive),
    # --- further claims found in the paper ---
    Claim("hks_short_scales_strong", "For HKS, short diffusion times provide strong retrieval signal "
          "(Discussion).", "qualitative", "HKS mean saliency over short scales - over mid scales", ">", 0.0,
          _hks_short_minus_mid, differences=("HKS mean saliency short", "HKS mean saliency mid"),
          note=BOTH_STATEMENTS),
    Claim("hks_relies_on_mid_range", "HKS relies more on mid-range diffusion times (Discussion; Section 5.3).",
          "qualitative", "HKS mean saliency over short scales - over mid scales", "<", 0.0, _hks_short_minus_mid,
          differences=("HKS mean saliency short", "HKS mean saliency mid"), note=BOTH_STATEMENTS),
    Claim("weighted_highest_map", "Saliency-weighted WKS achieves the highest overall mAP (Table 2).",
          "0.867 vs WKS 0.810, HKS+WKS 0.747, HKS 0.714 (smallest margin +0.057)",
          "smallest of weighted mAP - HKS, - WKS, - HKS+WKS mAP", ">", 0.0,
          _of_means(lambda m: np.minimum(np.minimum(m[ap(WEIGHTED)] - m[ap("HKS")], m[ap(WEIGHTED)] - m[ap("WKS")]),
                                         m[ap(WEIGHTED)] - m[ap(CONCAT)]))),
    Claim("gain_larger_on_hard", "The improvement is most pronounced on hard categories.",
          "hard-5 gain 0.156 vs overall 0.057 (+0.099)", "hard-5 gain - overall gain (saliency-weighted WKS)", ">",
          0.0, _of_means(lambda m: (m[f"hard/{ap(WEIGHTED)}"] - m[f"hard/{ap(PRIMARY)}"])
                         - (m[ap(WEIGHTED)] - m[ap(PRIMARY)]))),
    Claim("wks_short_beats_full", "For WKS, short scales alone beat the full descriptor (the remaining scales "
          "introduce noise).", "0.836 vs 0.810 (+0.026)", "WKS short-only mAP - WKS mAP", ">", 0.0,
          _of_means(lambda m: m["group/WKS/short"] - m[ap("WKS")])),
    Claim("long_below_full", "Long scales alone perform substantially worse than the full descriptors.",
          "HKS 0.348 vs 0.714, WKS 0.362 vs 0.810 (smallest gap 0.366)",
          "smallest of full - long-only mAP over HKS and WKS", ">", 0.0,
          _of_means(lambda m: np.minimum(m[ap("HKS")] - m["group/HKS/long"], m[ap("WKS")] - m["group/WKS/long"]))),
    Claim("similarity_pearson", "Descriptor similarity of class pairs correlates with their confusion (Pearson).",
          f"Pearson {_P.PEARSON_R} (p < 1e-12)",
          "Pearson r of (-distance, confusion) over class pairs, classes resampled", ">", 0.0, _overlap("pearson")),
    Claim("wks_degrades_low_T", "WKS degrades substantially at T = 16 (Table 1).", "-0.272 at K = 100",
          "WKS mAP at the smallest T of the grid (analysis K) - WKS mAP", "<", 0.0,
          _wks_at_T(0, lambda T, S: T < S)),
    Claim("wks_improves_high_T", "Denser WKS sampling (T = 64) can further improve retrieval (Table 1).",
          "+0.089 at K = 100", "WKS mAP at the largest T of the grid (analysis K) - WKS mAP", ">", 0.0,
          _wks_at_T(-1, lambda T, S: T > S)),
    Claim("hks_stable_under_K_T", "HKS performance remains stable across the evaluated K and T (Table 1).",
          "largest |delta| 0.048", "max over the Table 1 grid of |delta HKS mAP|", "<", HKS_STABLE_MARGIN,
          _hks_stable),
)
CLAIM_IDS = tuple(c.key for c in CLAIMS)


def claim_quantities(x: ClaimInputs) -> dict[str, Any]:
    """The deciding quantity of every claim of :data:`CLAIMS` that the inputs allow: claim id -> {estimate, lo,
    hi, ...} (the ``confidence.quantities`` section)."""
    out = {}
    for c in CLAIMS:
        doc = c.measure(x)
        if doc is not None:
            out[c.key] = doc
    return out


def as_float(x: Any) -> float | None:
    """A quantity's bound as a float ("inf"/"-inf" strings included), None when absent or NaN."""
    if x is None:
        return None
    if isinstance(x, str) and x in ("inf", "-inf"):
        return float(x)
    try:
        out = float(x)
    except (TypeError, ValueError):
        return None
    return None if math.isnan(out) else out
