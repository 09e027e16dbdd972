"""``run_analysis``: every statistic of the paper (and three beyond it) from the cached global descriptors.

The expensive part is ranking: the suite builds the per-scale terms (T, N, N) of HKS and WKS once
(:mod:`.terms`) and ranks sums of them, so no mask is ever recomputed from the descriptors.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from scipy import stats

from service.analysis.collection import Collection
from service.analysis.confidence import DEFAULT_N_BOOT, confidence_section
from service.analysis.controls import cross_fold, fold_weights, held_out, random_control
from service.analysis.fingerprints import fingerprints
from service.analysis.groups import group_metrics
from service.analysis.interactions import interactions
from service.analysis.overlap import overlap
from service.analysis.saliency import saliency, saliency_weights
from service.analysis.sensitivity import sensitivity
from service.analysis.shapley import shapley
from service.analysis.terms import ScaleTerms
from service.analysis.weighting import hardest_classes, subset_map
from service.descriptors import combine
from service.errors import AnalysisError
from service.retrieval import DEFAULT_RECALL_LEVELS, evaluate, per_class_map

WEIGHTED = "WKS saliency-weighted"
Progress = Callable[[str, float], None]


def _pr(ranking: Any, scored: np.ndarray) -> dict[str, list[float]]:
    precision = ranking.interpolated_pr(DEFAULT_RECALL_LEVELS)[scored].mean(axis=0)
    return {"recall": DEFAULT_RECALL_LEVELS.tolist(), "precision": precision.tolist()}


def _json_safe(node: Any) -> Any:
    """Floats, lists and dicts only; NaN and inf become None."""
    if isinstance(node, dict):
        return {str(k): _json_safe(v) for k, v in node.items()}
    if isinstance(node, (list, tuple)):
        return [_json_safe(v) for v in node]
    if isinstance(node, np.ndarray):
        return _json_safe(node.tolist())
    if isinstance(node, (np.floating, float)):
        return float(node) if math.isfinite(node) else None
    if isinstance(node, (np.integer,)):
        return int(node)
    if isinstance(node, np.bool_):
        return bool(node)
    return node


def run_analysis(
    collection: Collection,
    *,
    K: int = 100,
    T: int = 32,
    hks_c: str = "4pi2",
    seed: int = 0,
    n_random: int = 50,
    n_folds: int = 3,
    n_shapley: int = 200,
    n_boot: int = DEFAULT_N_BOOT,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """The results document (every results.json key except ``config``) for one collection.

    ``n_shapley`` permutations are sampled for the Shapley values (0 skips them); ``n_random`` random weightings;
    ``n_folds`` class-balanced folds; ``n_boot`` bootstrap replicates for the ``confidence`` section and the
    three-way ``claims`` (0 skips both). ``progress(stage, fraction)`` is called as stages finish.
    """
    report = progress or (lambda stage, fraction: None)
    if not isinstance(n_random, (int, np.integer)) or n_random < 1:
        raise AnalysisError(f"n_random must be a positive integer, got {n_random!r}")
    H, W = collection.get("HKS", K, T, hks_c), collection.get("WKS", K, T, hks_c)
    if H.shape[1] != 2 * T or W.shape[1] != 2 * T:
        raise AnalysisError(f"descriptors at T = {T} must have {2 * T} columns, got {H.shape[1]} and {W.shape[1]}")
    labels, codes, classes = collection.labels, collection.codes, collection.classes
    if classes.size < 2:
        raise AnalysisError(f"the analysis needs at least 2 classes, got {classes.size}")
    notes: list[str] = []
    timings: dict[str, float] = {}
    clock = time.perf_counter()

    def lap(stage: str, fraction: float) -> None:
        nonlocal clock
        now = time.perf_counter()
        timings[stage] = timings.get(stage, 0.0) + now - clock
        clock = now
        report(stage, fraction)

    terms = {"HKS": ScaleTerms(H, codes), "WKS": ScaleTerms(W, codes)}
    sinks: dict[str, dict[str, Any]] = {}  # per-query vectors for the bootstrap (notes/per_query.md)
    wks = terms["WKS"]
    lap("terms", 0.05)

    # Baselines, saliency, scale groups.
    retrieval: dict[str, Any] = {}
    pr_curves: dict[str, Any] = {}
    sal, ap_full = {}, {}
    for kind, tm in terms.items():
        ranking = tm.rank(tm.full)
        retrieval[kind], ap_full[kind] = tm.metrics(tm.full, per_query=sinks.setdefault(f"retrieval/{kind}", {}))
        pr_curves[kind] = _pr(ranking, tm.scored)
        sal[kind] = saliency(tm)
    wks_ranking = wks.rank(wks.full)  # kept for the first-tier confusion below
    overlap_doc = overlap(wks_ranking, W, codes, classes)
    both = evaluate(combine(H, W), labels)
    retrieval["HKS+WKS"] = both.metrics()
    pr_curves["HKS+WKS"] = {"recall": both.recall.tolist(), "precision": both.precision.tolist()}
    groups = {kind: group_metrics(tm, per_query=sinks.setdefault(f"group/{kind}", {})) for kind, tm in terms.items()}
    lap("saliency", 0.2)

    n_unscored = int((~wks.scored).sum())
    if n_unscored:
        notes.append(f"{n_unscored} queries had no relevant shape (single-member class) and were left out of "
                     "every mean")

    # Saliency-weighted WKS, hard-5, per class.
    w = saliency_weights(sal["WKS"].global_)
    if not np.any(sal["WKS"].global_ > 0):
        notes.append("no WKS scale has positive saliency: the weighted distance uses uniform weights")
    D_w = wks.weighted(w)
    retrieval[WEIGHTED], ap_w = wks.metrics(D_w, per_query=sinks.setdefault(f"retrieval/{WEIGHTED}", {}))
    pr_curves[WEIGHTED] = _pr(wks.rank(D_w), wks.scored)
    hard5 = hardest_classes(ap_full["WKS"], labels, 5)
    per_hks, per_wks = per_class_map(ap_full["HKS"], labels), per_class_map(ap_full["WKS"], labels)
    per_w = per_class_map(ap_w, labels)
    per_class = {str(c): {"HKS": per_hks[str(c)], "WKS": per_wks[str(c)], "WKS-weighted": per_w[str(c)]}
                 for c in classes}
    class_order = sorted((c for c in per_wks if per_wks[c] is not None), key=lambda c: (per_wks[c], c))
    lap("weighting", 0.25)

    # Controls.
    rnd = random_control(wks, labels, hard5, n_random, seed, per_query=sinks.setdefault("random", {}))
    lap("random", 0.35)
    folds = collection.folds(n_folds)
    weights, unscored = fold_weights(W, codes, folds, n_folds)
    for f, u in enumerate(unscored):
        if u:
            notes.append(f"fold {f}: {u} queries had no relevant shape inside the fold (a class with one member "
                         "there) and were left out of the fold saliency")
    cf = cross_fold(wks, labels, hard5, weights, per_query=sinks.setdefault("cross_fold", {}))
    ho = held_out(W, codes, labels, folds, hard5, weights, per_query=sinks.setdefault("held_out", {}))
    gains = [(per_w[c] - per_wks[c], per_wks[c]) for c in per_wks if per_wks[c] is not None and per_w[c] is not None]
    if len(gains) >= 3 and np.ptp([g[0] for g in gains]) > 0 and np.ptp([g[1] for g in gains]) > 0:
        res = stats.spearmanr([g[0] for g in gains], [g[1] for g in gains])
        gain_rho = {"rho": float(res[0]), "p": float(res[1])}
    else:
        gain_rho = {"rho": None, "p": None}
    robustness = {
        "hard5": hard5,
        "unweighted": {"mAP": retrieval["WKS"]["mAP"], "hard5_mAP": subset_map(ap_full["WKS"], labels, hard5)},
        "random": rnd,
        "cross_fold": cf,
        "saliency_weighted": {"mAP": retrieval[WEIGHTED]["mAP"], "hard5_mAP": subset_map(ap_w, labels, hard5)},
        "held_out": ho,
        "gain_vs_baseline_spearman": gain_rho,
        "weights": w.tolist(),
    }
    lap("controls", 0.45)

    sens, sens_notes = sensitivity(collection, K=K, T=T, hks_c=hks_c, per_query=sinks.setdefault("sensitivity", {}))
    notes += sens_notes
    lap("sensitivity", 0.5)

    inter = {"WKS": interactions(wks, sal["WKS"].map_full, sal["WKS"].map_masked,
                                 progress=lambda f: report("interactions", 0.5 + 0.25 * f))}
    lap("interactions", 0.75)
    shap: dict[str, Any] = {}
    if n_shapley:
        shap["WKS"] = shapley(wks, n_permutations=n_shapley, seed=seed,
                              progress=lambda f: report("shapley", 0.75 + 0.25 * f))
    lap("shapley", 1.0)

    doc = {
        "retrieval": retrieval,
        "saliency": {kind: s.global_.tolist() for kind, s in sal.items()},
        "saliency_per_query": {kind: {"mean": np.nanmean(s.per_query, axis=1).tolist(),
                                      "std": np.nanstd(s.per_query, axis=1).tolist()} for kind, s in sal.items()},
        "scale_groups": groups,
        "fingerprints": {"WKS": fingerprints(sal["WKS"].per_query, codes, classes)},
        "overlap": overlap_doc,
        "robustness": robustness,
        "per_class": per_class,
        "class_order": class_order,
        "sensitivity": sens,
        "interactions": inter,
        "shapley": shap,
        "pr_curves": pr_curves,
        "n_shapes": len(collection),
        "n_classes": int(classes.size),
        "notes": notes,
        "timings": timings,
    }
    if n_boot:  # the confidence section and the three-way claims, from the per-query vectors only
        from service.report.claims import evaluate_claims

        per_query = _per_query(sinks, sal, both)
        doc["confidence"] = confidence_section(per_query, codes, _json_safe(doc), n_boot=n_boot, seed=seed)
        doc["claims"] = [v.as_dict() for v in evaluate_claims(_json_safe(doc))]
        timings["confidence"] = doc["confidence"]["seconds"]
    return _json_safe(doc)


def _per_query(sinks: dict[str, dict[str, Any]], sal: dict[str, Any], both: Any) -> dict[str, np.ndarray]:
    """The per-query vectors of notes/per_query.md from what the stages above left in their sinks."""
    out: dict[str, np.ndarray] = {}
    for key, sink in sinks.items():
        if key.startswith("retrieval/"):
            for metric, v in sink.items():
                out[f"{key}/{metric}"] = v
        elif key.startswith("group/") or key == "sensitivity":
            for name, v in sink.items():
                out[f"{key}/{name}"] = v
    scored = np.isfinite(both.ap)
    out["retrieval/HKS+WKS/AP"] = both.ap
    out["retrieval/HKS+WKS/P@5"] = np.where(scored, both.p5, np.nan)
    out["retrieval/HKS+WKS/Top-1"] = np.where(scored, both.top1_hits, np.nan)
    for kind, s in sal.items():
        for i, v in enumerate(s.ap_masked):
            out[f"masked/{kind}/{i}"] = v
    for j, v in enumerate(sinks["random"]["ap"]):
        out[f"random/{j}"] = v
    out["cross_fold"] = sinks["cross_fold"]["ap"]
    out["held_out"] = sinks["held_out"]["ap"]
    return out
