"""The reduction of the suite's rounds (:class:`.rounds.Rounds`) into the results document: retrieval and PR
curves, overlap, the weighted primary, per-class mAPs, the robustness controls, sensitivity, interactions and
Shapley, with the per-query vectors every mean reduces (``per_query``) and the notes, in the document's order.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy import stats

from service.analysis import shapley as shapley_mod
from service.analysis.controls import cross_fold, held_out, random_control
from service.analysis.engine import Reduced
from service.analysis.fingerprints import fingerprints
from service.analysis.groups import GROUP_NAMES
from service.analysis.interactions import interactions
from service.analysis.overlap import overlap, pair_arrays
from service.analysis.rounds import Rounds, SuiteInputs
from service.analysis.sensitivity import sensitivity_table
from service.analysis.weighting import hardest_classes, subset_map
from service.floats import finite_or_none
from service.retrieval import DEFAULT_RECALL_LEVELS, per_class_map


def assemble(inputs: SuiteInputs, rounds: Rounds) -> tuple[dict[str, Any], dict[str, np.ndarray], Any]:
    """(the results document, the per-query vectors, the class pairs) from the reduced rounds."""
    P, sal, classes, codes = inputs.P, rounds.sal, inputs.collection.classes, inputs.collection.codes
    per_query: dict[str, np.ndarray] = {}
    notes: list[str] = []
    if not np.any(sal[P].global_ > 0):
        notes.append(f"no {P} scale has positive saliency: the weighted distance uses uniform weights")
    retrieval, pr_curves, ap_full, scale_groups_doc = _retrieval(inputs, rounds.red1, per_query)
    tier = rounds.red1.tier if rounds.red1.tier is not None else np.zeros((0, 3), dtype=np.int64)
    class_pairs = pair_arrays(tier, inputs.matrices[P], codes, classes.size)  # every class pair, compact
    overlap_doc = overlap(tier, inputs.matrices[P], codes, classes, pairs=class_pairs,
                          pairs_listed_max=inputs.pairs_listed_max)
    n_unscored = int((~inputs.scored).sum())
    if n_unscored:
        notes.append(f"{n_unscored} queries had no relevant shape (single-member class) and were left out of "
                     "every mean")
    ap_w = _weighted(inputs, rounds.red2, retrieval, pr_curves, per_query)
    per_class, class_order, per_p, per_w = _per_class(inputs, ap_full, ap_w)
    robustness = _robustness(inputs, rounds, retrieval, ap_full[P], ap_w, per_query, notes)
    robustness["gain_vs_baseline_spearman"] = _gain_rho(per_p, per_w)
    robustness["weights"] = rounds.w.tolist()
    sens = _sensitivity(inputs, rounds.red1, per_query, notes)
    inter_doc, shap, estimates = _studies(inputs, rounds, ap_full[P], notes)
    doc = {
        "retrieval": retrieval,
        "saliency": {name: s.global_.tolist() for name, s in sal.items()},
        "saliency_per_query": {name: {"mean": np.nanmean(s.per_query, axis=1).tolist(),
                                      "std": np.nanstd(s.per_query, axis=1).tolist()} for name, s in sal.items()},
        "scale_groups": scale_groups_doc,
        "fingerprints": {P: fingerprints(sal[P].per_query, codes, classes)},
        "overlap": overlap_doc,
        "robustness": robustness,
        "per_class": per_class,
        "class_order": class_order,
        "sensitivity": sens,
        "interactions": {P: inter_doc},
        "shapley": shap,
        "pr_curves": pr_curves,
        "descriptors": {"analysed": list(inputs.names), "primary": P,
                        "n_scales": {name: inputs.S[name] for name in inputs.names}},
        "estimates": estimates,
        "n_shapes": len(inputs.collection),
        "n_classes": int(classes.size),
        "notes": notes,
    }
    return doc, per_query, class_pairs


def _retrieval(inputs: SuiteInputs, red1: Reduced, per_query: dict[str, np.ndarray]
               ) -> tuple[dict[str, Any], dict[str, Any], dict[str, np.ndarray], dict[str, Any]]:
    """(retrieval entries, PR curves, each descriptor's per-query AP, scale-group entries) of round 1: every
    descriptor, then HKS+WKS when both are analysed."""
    scored = inputs.scored
    retrieval: dict[str, Any] = {}
    pr_curves: dict[str, Any] = {}
    ap_full = {}
    for name in inputs.names:
        key = f"{name}/full"  # (Vectors build a dense array per access: read each once)
        retrieval[name] = _metrics(red1, key, scored)
        ap_full[name] = red1.ap[key]
        pr_curves[name] = _pr(red1, key, scored)
        per_query[f"retrieval/{name}/AP"] = red1.ap[key]
        per_query[f"retrieval/{name}/P@5"] = red1.p5[key]
        per_query[f"retrieval/{name}/Top-1"] = red1.top1[key]
        for i in range(inputs.S[name]):
            per_query[f"masked/{name}/{i}"] = red1.ap[f"{name}/drop/{i}"]
    if inputs.with_both:
        pr_sum, n_pr = red1.pr_sum["HKS+WKS"]
        retrieval["HKS+WKS"] = {"mAP": finite_or_none(_nanmean(red1.ap["HKS+WKS"])),
                                "P@5": finite_or_none(_nanmean(red1.p5["HKS+WKS"])),
                                "Top-1": finite_or_none(_nanmean(red1.top1["HKS+WKS"]))}
        pr_curves["HKS+WKS"] = {"recall": DEFAULT_RECALL_LEVELS.tolist(),
                                "precision": (pr_sum / n_pr if n_pr else np.full(pr_sum.shape, np.nan)).tolist()}
        for metric, store in (("AP", red1.ap), ("P@5", red1.p5), ("Top-1", red1.top1)):
            per_query[f"retrieval/HKS+WKS/{metric}"] = store["HKS+WKS"]
    scale_groups_doc = {}
    for name in inputs.names:
        doc_g = {g: _metrics(red1, f"{name}/group/{g}", scored) for g in GROUP_NAMES}
        doc_g["full"] = retrieval[name]
        scale_groups_doc[name] = doc_g
        for g in GROUP_NAMES:
            per_query[f"group/{name}/{g}"] = red1.ap[f"{name}/group/{g}"]
    return retrieval, pr_curves, ap_full, scale_groups_doc


def _weighted(inputs: SuiteInputs, red2: Reduced, retrieval: dict[str, Any], pr_curves: dict[str, Any],
              per_query: dict[str, np.ndarray]) -> np.ndarray:
    """The saliency-weighted primary's retrieval entry and PR curve (added to those of round 1); its per-query AP."""
    key, name = f"{inputs.P}/weighted", inputs.weighted_name
    retrieval[name] = _metrics(red2, key, inputs.scored)
    ap_w = red2.ap[key]
    pr_curves[name] = _pr(red2, key, inputs.scored)
    for metric, store in (("AP", red2.ap), ("P@5", red2.p5), ("Top-1", red2.top1)):
        per_query[f"retrieval/{name}/{metric}"] = store[key]
    return ap_w


def _per_class(inputs: SuiteInputs, ap_full: dict[str, np.ndarray], ap_w: np.ndarray
               ) -> tuple[dict[str, Any], list[str], dict[str, Any], dict[str, Any]]:
    """(per-class mAP of every descriptor and of the weighted primary, the classes by the primary's mAP, the
    primary's per-class mAP, the weighted primary's)."""
    labels, P, names = inputs.collection.labels, inputs.P, inputs.names
    per_desc = {name: per_class_map(ap_full[name], labels) for name in names}
    per_w = per_class_map(ap_w, labels)
    per_class = {str(c): {**{name: per_desc[name][str(c)] for name in names}, f"{P}-weighted": per_w[str(c)]}
                 for c in inputs.collection.classes}
    per_p = per_desc[P]
    class_order = sorted((c for c in per_p if per_p[c] is not None), key=lambda c: (per_p[c], c))
    return per_class, class_order, per_p, per_w


def _robustness(inputs: SuiteInputs, rounds: Rounds, retrieval: dict[str, Any], ap_p: np.ndarray, ap_w: np.ndarray,
                per_query: dict[str, np.ndarray], notes: list[str]) -> dict[str, Any]:
    """The controls of the weighting on the hardest five classes: random weightings, cross-fold weights, the
    held-out protocol (the gain's Spearman and the weights are added by the caller)."""
    labels, P, scored, seed = inputs.collection.labels, inputs.P, inputs.scored, inputs.seed
    red1, red2 = rounds.red1, rounds.red2
    hard5 = hardest_classes(ap_p, labels, 5)
    ap_random = np.stack([red1.ap[f"{P}/random/{j}"] for j in range(inputs.n_random)])
    rnd = random_control(ap_random, scored, labels, hard5, seed)
    for j in range(inputs.n_random):
        per_query[f"random/{j}"] = ap_random[j]
    for f, u in enumerate(rounds.fold_unscored):
        if u:
            notes.append(f"fold {f}: {u} queries had no relevant shape inside the fold (a class with one member "
                         "there) and were left out of the fold saliency")
    ap_cf = np.stack([red2.ap[f"{P}/crossfold/{f}"] for f in range(len(rounds.fold_w))])
    cf = cross_fold(ap_cf, scored, labels, hard5)
    per_query["cross_fold"] = np.where(scored, ap_cf.mean(axis=0), np.nan)
    ho = _held_out(inputs, red2, len(rounds.fold_w), hard5, per_query)
    return {
        "hard5": hard5,
        "unweighted": {"mAP": retrieval[P]["mAP"], "hard5_mAP": subset_map(ap_p, labels, hard5)},
        "random": rnd,
        "cross_fold": cf,
        "saliency_weighted": {"mAP": retrieval[inputs.weighted_name]["mAP"],
                              "hard5_mAP": subset_map(ap_w, labels, hard5)},
        "held_out": ho,
    }


def _held_out(inputs: SuiteInputs, red2: Reduced, n_folds: int, hard5: list[str],
              per_query: dict[str, np.ndarray]) -> dict[str, Any]:
    """The held-out protocol's entry. Its per-query vector: a query's weighted AP in every fold that scores it,
    each divided by that fold's number of scored queries, times (scored queries / folds), so that its nanmean IS
    the reported mean of fold means."""
    N = inputs.N
    ho_parts, ho_sum, ho_any = [], np.zeros(N), np.zeros(N, dtype=bool)
    for f in range(n_folds):
        outside = np.flatnonzero(inputs.folds != f)
        ap_u, ap_wf = red2.ap[f"heldout{f}/full"][outside], red2.ap[f"heldout{f}/weighted"][outside]
        ho_parts.append((outside, ap_u, ap_wf))
        ok = np.isfinite(ap_wf)
        if ok.any():
            ho_sum[outside[ok]] += ap_wf[ok] / ok.sum()
            ho_any[outside[ok]] = True
    per_query["held_out"] = np.where(ho_any, ho_sum * ho_any.sum() / n_folds, np.nan)
    return held_out(ho_parts, inputs.collection.labels, hard5)


def _gain_rho(per_p: dict[str, Any], per_w: dict[str, Any]) -> dict[str, float | None]:
    """Spearman's rho (and p) of the weighting's per-class gain against the unweighted per-class mAP."""
    gains = [(per_w[c] - per_p[c], per_p[c]) for c in per_p if per_p[c] is not None and per_w[c] is not None]
    if len(gains) >= 3 and np.ptp([g[0] for g in gains]) > 0 and np.ptp([g[1] for g in gains]) > 0:
        res = stats.spearmanr([g[0] for g in gains], [g[1] for g in gains])
        return {"rho": float(res[0]), "p": float(res[1])}
    return {"rho": None, "p": None}


def _sensitivity(inputs: SuiteInputs, red1: Reduced, per_query: dict[str, np.ndarray],
                 notes: list[str]) -> list[dict[str, Any]]:
    """The (K, T) sensitivity table of the built-in spectral families (none analysed: empty, with a note)."""
    if not inputs.with_sensitivity:
        notes.append("sensitivity: computed for the built-in spectral families (HKS, WKS) only; none was analysed")
        return []
    sens_map = {key: _nanmean(red1.ap["sens:" + key]) for key in inputs.sens_keys}
    for key in inputs.sens_keys:
        kind, k, t = key.split("/")[0], int(key.split("/")[1][1:]), int(key.split("/")[2][1:])
        per_query[f"sensitivity/{kind}/K{k}/T{t}"] = red1.ap["sens:" + key]
    sens, sens_notes = sensitivity_table(sens_map.get, K=inputs.K, T=inputs.T, hks_c=inputs.hks_c)
    notes += sens_notes
    return sens


def _studies(inputs: SuiteInputs, rounds: Rounds, ap_p: np.ndarray, notes: list[str]
             ) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    """(the primary's interactions, its Shapley values (empty without the study), the estimates' entries)."""
    P, red1, studies, n_scored = inputs.P, rounds.red1, rounds.studies, inputs.n_scored
    estimates: dict[str, Any] = {}
    inter_rows = studies.inter_rows
    pair_ap = np.stack([red1.ap[f"{P}/pair/{i}/{j}"][inter_rows] for i, j in zip(studies.I, studies.J, strict=False)])
    inter_doc, inter_est = interactions(pair_ap, ap_p, inter_rows, rounds.sal[P].map_full, rounds.sal[P].map_masked,
                                        n_scored_total=n_scored)
    if inter_est is not None:
        estimates[f"interactions.{P}"] = inter_est
        notes.append(f"interactions: estimated from {inter_rows.size} of {n_scored} queries (exact budget)")
    shap: dict[str, Any] = {}
    if studies.shap_plan is not None:
        shap[P], shap_est = shapley_mod.shapley(studies.shap_plan, red1.ap, ap_p, red1.ap[f"{P}/zero"],
                                                inputs.scored)
        if shap_est is not None:
            estimates[f"shapley.{P}"] = shap_est
            notes.append(f"shapley: estimated from {shap_est['n_queries']} of {n_scored} queries (exact budget)")
    return inter_doc, shap, estimates
def _mean(x: np.ndarray) -> float | None:
    return float(x.mean()) if x.size else None


def _metrics(red: Reduced, key: str, scored: np.ndarray) -> dict[str, float | None]:
    return {"mAP": _mean(red.ap[key][scored]), "P@5": _mean(red.p5[key][scored]),
            "Top-1": _mean(red.top1[key][scored])}


def _pr(red: Reduced, key: str, scored: np.ndarray) -> dict[str, list[float]]:
    return {"recall": DEFAULT_RECALL_LEVELS.tolist(), "precision": red.pr[key][scored].mean(axis=0).tolist()}


def _nanmean(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else float("nan")
