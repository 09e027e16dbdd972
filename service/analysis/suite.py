"""``run_analysis``: every statistic of the paper (and three beyond it) from the cached global descriptors.

The suite is two rounds of query blocks (:mod:`.engine`), each block ranking its queries under a list of
variants (masks and weight vectors over the descriptor's dimension -> scale map):

1. per descriptor: the full descriptor (P@5, Top-1, PR; first-tier confusion for the primary), each scale
   masked, the three scale groups; for the primary: random weightings, the empty coalition, the pair masks of
   the interactions, the Shapley coalitions, and each fold's leave-one-out saliency; HKS+WKS and the
   sensitivity grid by one BLAS product each;
2. what needs the saliency of round 1: the saliency-weighted primary, the cross-fold weights on the full set,
   and the held-out protocol.

Every statistic is then a reduction of the per-query vectors (``per_query``, see /work/notes/per_query.md):
memory O(block x N) per process plus the matrices, no (S, N, N) term anywhere, the same code for every N.
``runner`` decides where the blocks run (this process, the embedded pool, Celery workers).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import stats

from service.analysis import shapley as shapley_mod
from service.analysis.collection import Collection, descriptor_key
from service.analysis.confidence import DEFAULT_N_BOOT, confidence_section
from service.analysis.controls import cross_fold, held_out, random_control, random_weights
from service.analysis.engine import (
    DEFAULT_BLOCK_ROWS,
    LocalRunner,
    Problem,
    Reduced,
    pooled_scale_map,
    reduce_round,
    row_blocks,
)
from service.analysis.fingerprints import fingerprints
from service.analysis.groups import GROUP_NAMES, scale_groups
from service.analysis.interactions import interactions, pairs
from service.analysis.overlap import PAIRS_LISTED_MAX, overlap, pair_arrays
from service.analysis.saliency import saliency, saliency_weights
from service.analysis.sensitivity import sensitivity_table
from service.analysis.weighting import hardest_classes, subset_map
from service.descriptors import DEFAULT_DESCRIPTORS, KINDS, SENSITIVITY_GRID, combine, resolve
from service.errors import AnalysisError
from service.floats import finite_or_none
from service.retrieval import DEFAULT_RECALL_LEVELS, per_class_map, relevant_counts

WEIGHTED = "WKS saliency-weighted"  # the default primary's weighted entry; "<primary> saliency-weighted" in general
DEFAULT_PRIMARY = "WKS"
# Interactions and Shapley are exact up to this many query x gallery x variant units each, estimated on a seeded
# sample of queries above it. Measured (bench/analysis_scale.py): ~6e7 units per CPU second; the rest of the suite
# at N = 20,000 is ~4e10 units, so 2e10 per study keeps the whole suite near 1,400 CPU seconds there.
DEFAULT_EXACT_BUDGET = 20_000_000_000
Progress = Callable[[str, float], None]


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


def _mean(x: np.ndarray) -> float | None:
    return float(x.mean()) if x.size else None


@dataclass
class SuiteResult:
    """The results document and the per-query vectors it reduces (``per_query``: name -> (N,) float64)."""

    doc: dict[str, Any]
    per_query: dict[str, np.ndarray]
    codes: np.ndarray


def resolve_descriptors(collection: Collection, descriptors: Sequence[str] | None, primary: str | None, *,
                        K: int, T: int, hks_c: str) -> tuple[list[str], str, dict[str, np.ndarray],
                                                             dict[str, np.ndarray]]:
    """(names, primary, matrices, scale maps). HKS / WKS name the built-in sets at (K, T, hks_c); any other name
    is a matrix of the collection (``collection.descriptors[name]``) with ``collection.scales[name]`` (default:
    the pooled layout, dimension d -> scale d mod D/2)."""
    names = list(dict.fromkeys(descriptors or DEFAULT_DESCRIPTORS))
    if not names:
        raise AnalysisError("at least one descriptor is needed")
    if primary is None:
        primary = DEFAULT_PRIMARY if DEFAULT_PRIMARY in names else names[-1]
    if primary not in names:
        raise AnalysisError(f"the primary descriptor {primary!r} is not among the analysed ones ({', '.join(names)})")
    matrices, scale_maps = {}, {}
    for name in names:
        if name in KINDS:
            X, found = collection.get(name, K, T, hks_c), resolve(name, K, T, hks_c=hks_c)
            if X.shape[1] != found.D:
                raise AnalysisError(f"{name} descriptors at T = {T} must have {found.D} columns, got {X.shape[1]}")
            scale_maps[name] = found.scales
        elif name in collection.descriptors:
            X = collection.descriptors[name]
            given = collection.scales.get(name)
            scale_maps[name] = pooled_scale_map(X.shape[1]) if given is None else np.asarray(given)
        else:
            raise AnalysisError(f"the collection has no descriptor {name!r} (has: "
                                f"{', '.join(sorted(set(collection.descriptors) | set(KINDS)))})")
        matrices[name] = X
    return names, primary, matrices, scale_maps


def run_analysis(collection: Collection, **kwargs: Any) -> dict[str, Any]:
    """The results document (every results.json key except ``config``); see :func:`run_suite`."""
    return run_suite(collection, **kwargs).doc


def run_suite(
    collection: Collection,
    *,
    K: int = 100,
    T: int = 32,
    hks_c: str = "4pi2",
    seed: int = 0,
    n_random: int = 50,
    n_folds: int = 3,
    n_shapley: int = 200,
    descriptors: Sequence[str] | None = None,
    primary: str | None = None,
    exact_budget: float = DEFAULT_EXACT_BUDGET,
    block_rows: int = DEFAULT_BLOCK_ROWS,
    runner: Any = None,
    n_boot: int = DEFAULT_N_BOOT,
    pairs_listed_max: int = PAIRS_LISTED_MAX,
    progress: Progress | None = None,
) -> SuiteResult:
    """Run the suite on ``descriptors`` (default HKS and WKS, WKS primary: the paper's analysis).

    ``n_shapley`` permutations are sampled for the Shapley values (0 skips them); ``n_random`` random weightings;
    ``n_folds`` class-balanced folds; ``exact_budget`` query x gallery x variant units of the interactions and of
    the Shapley study each, beyond which they are estimated on a seeded sample of queries (``estimates``);
    ``n_boot`` bootstrap replicates for the ``confidence`` section and the three-way ``claims`` (0 skips both).
    ``pairs_listed_max``: class pairs listed in ``overlap.pairs`` (all up to it; see service.analysis.overlap).
    ``runner.run(problem, tasks, stage, progress)`` computes the blocks (default: this process).
    ``progress(stage, fraction)`` is called as blocks finish.
    """
    report = progress or (lambda stage, fraction: None)
    runner = runner or LocalRunner(1)
    if not isinstance(n_random, (int, np.integer)) or n_random < 1:
        raise AnalysisError(f"n_random must be a positive integer, got {n_random!r}")
    if not isinstance(n_folds, (int, np.integer)) or n_folds < 2:
        raise AnalysisError(f"n_folds must be an integer >= 2, got {n_folds!r}")
    if not (isinstance(exact_budget, (int, float)) and exact_budget > 0):
        raise AnalysisError(f"exact_budget must be a positive number of units, got {exact_budget!r}")
    names, P, matrices, scale_maps = resolve_descriptors(collection, descriptors, primary, K=K, T=T, hks_c=hks_c)
    codes, classes = collection.codes, collection.classes
    if classes.size < 2:
        raise AnalysisError(f"the analysis needs at least 2 classes, got {classes.size}")
    N = len(collection)
    weighted_name = WEIGHTED if P == "WKS" else f"{P} saliency-weighted"
    notes: list[str] = []
    timings: dict[str, float] = {}
    clock = time.perf_counter()

    def lap(stage: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        timings[stage] = timings.get(stage, 0.0) + now - clock
        clock = now

    everyone = np.ones(N, dtype=bool)
    n_rel = relevant_counts(codes, np.arange(N), everyone)
    scored = n_rel > 0
    all_rows = np.arange(N)
    S = {name: int(scale_maps[name].max()) + 1 for name in names}
    for name in names:
        if S[name] < 3:
            raise AnalysisError(f"descriptor {name!r} has {S[name]} scales; the suite needs at least 3")

    # Inputs of every block, shipped once.
    problem_mats = dict(matrices)
    problem_scales = dict(scale_maps)
    with_both = "HKS" in names and "WKS" in names
    if with_both:
        problem_mats["HKS+WKS"] = combine(matrices["HKS"], matrices["WKS"])
    sens_keys: list[str] = []
    with_sensitivity = any(name in KINDS for name in names)
    if with_sensitivity:
        for k, t in SENSITIVITY_GRID + [(K, T)]:
            for kind in KINDS:
                key = descriptor_key(kind, k, t, hks_c)
                if key in collection.descriptors and key not in sens_keys:
                    sens_keys.append(key)
                    problem_mats["sens:" + key] = collection.descriptors[key]
    problem = Problem(problem_mats, problem_scales, codes)

    # ---- round 1 -------------------------------------------------------------------------------------------
    groups = {name: scale_groups(S[name]) for name in names}
    tasks: list[dict[str, Any]] = []
    SP = S[P]
    R = random_weights(SP, n_random, seed)
    I, J = pairs(SP)
    n_scored = int(scored.sum())
    sample_rng = np.random.default_rng([seed, 12])  # the estimates' query sample, independent of other draws
    inter_exact = I.size * n_scored * N <= exact_budget
    inter_rows = np.flatnonzero(scored) if inter_exact else _sample(
        scored, int(exact_budget // max(1, I.size * N)), sample_rng)
    for name in names:
        base = [{"name": f"{name}/full", "full": 1, "metrics": 1, "pr": 1, "tier": int(name == P)}]
        base += [{"name": f"{name}/drop/{i}", "drop": [i]} for i in range(S[name])]
        base += [{"name": f"{name}/group/{g}", "keep": idx.tolist(), "metrics": 1} for g, idx in groups[name].items()]
        if name == P:
            base += [{"name": f"{P}/random/{j}", "weights": R[j].tolist()} for j in range(n_random)]
            if n_shapley:
                base.append({"name": f"{P}/zero", "zero": 1})
        pair_variants = [{"name": f"{P}/pair/{i}/{j}", "drop": [int(i), int(j)]} for i, j in zip(I, J, strict=False)]
        for rows in row_blocks(all_rows, block_rows):
            variants = list(base)
            if name == P and inter_exact:
                variants += pair_variants
            tasks.append({"descriptor": name, "rows": rows.tolist(), "variants": variants})
        if name == P and not inter_exact:
            for rows in row_blocks(np.sort(inter_rows), block_rows):
                tasks.append({"descriptor": P, "rows": rows.tolist(), "variants": pair_variants})
    if with_both:
        for rows in row_blocks(all_rows, block_rows):
            tasks.append({"descriptor": "HKS+WKS", "rows": rows.tolist(),
                          "variants": [{"name": "HKS+WKS", "gemm": 1, "metrics": 1, "pr": 1}]})
    for key in sens_keys:
        for rows in row_blocks(all_rows, block_rows):
            tasks.append({"descriptor": "sens:" + key, "rows": rows.tolist(),
                          "variants": [{"name": "sens:" + key, "gemm": 1}]})
    folds = collection.folds(n_folds)
    for f in range(n_folds):
        members = np.flatnonzero(folds == f)
        member_list = members.tolist()  # one list shared by the fold's tasks (not a copy per task)
        fold_variants = [{"name": f"fold{f}/full", "full": 1}] + [
            {"name": f"fold{f}/drop/{i}", "drop": [i]} for i in range(SP)]
        for rows in row_blocks(members, block_rows):
            tasks.append({"descriptor": P, "rows": rows.tolist(), "members": member_list,
                          "variants": fold_variants})
    shap_plan = None
    if n_shapley:
        shap_cost = n_shapley * (SP - 1) * n_scored * N / max(1, min(20, n_shapley // 2, n_scored))
        shap_sample = None
        if shap_cost > exact_budget:
            n_blocks = max(1, min(20, n_shapley // 2))
            want = int(exact_budget * n_blocks // max(1, n_shapley * (SP - 1) * N))
            shap_sample = _sample(scored, max(want, n_blocks), sample_rng)
        shap_plan = shapley_mod.plan(scored, SP, n_permutations=n_shapley, seed=seed, sample=shap_sample)
        for b, block in enumerate(shap_plan.blocks):
            mine = np.flatnonzero(shap_plan.owner == b)
            variants = [{"name": shapley_mod.variant_name(int(p)), "perm": shap_plan.perms[p].tolist(),
                         "upto": SP - 1} for p in mine]
            for rows in row_blocks(block, block_rows):
                tasks.append({"descriptor": P, "rows": rows.tolist(), "variants": variants})
    lap("plan")
    red1 = reduce_round(N, runner.run(problem, tasks, "blocks: saliency, controls, interactions, Shapley",
                                      lambda stage, fr: report(stage, 0.75 * fr)))
    lap("round1")

    # Saliency and fold weights (round 1 reductions).
    sal = {}
    for name in names:
        ap_masked = np.stack([red1.ap[f"{name}/drop/{i}"] for i in range(S[name])])
        sal[name] = saliency(red1.ap[f"{name}/full"], ap_masked, scored)
    w = saliency_weights(sal[P].global_)
    if not np.any(sal[P].global_ > 0):
        notes.append(f"no {P} scale has positive saliency: the weighted distance uses uniform weights")
    fold_w, fold_unscored = [], []
    for f in range(n_folds):
        members = np.flatnonzero(folds == f)
        f_scored = relevant_counts(codes[members], np.arange(members.size), np.ones(members.size, dtype=bool)) > 0
        ap_f = red1.ap[f"fold{f}/full"][members]
        masked_f = np.stack([red1.ap[f"fold{f}/drop/{i}"][members] for i in range(SP)])
        fs = saliency(ap_f, masked_f, f_scored)
        fold_w.append(saliency_weights(fs.global_))
        fold_unscored.append(fs.n_unscored)

    # ---- round 2 -------------------------------------------------------------------------------------------
    tasks2: list[dict[str, Any]] = []
    weighted_variants = [{"name": f"{P}/weighted", "weights": w.tolist(), "metrics": 1, "pr": 1}] + [
        {"name": f"{P}/crossfold/{f}", "weights": wf.tolist()} for f, wf in enumerate(fold_w)]
    for rows in row_blocks(all_rows, block_rows):
        tasks2.append({"descriptor": P, "rows": rows.tolist(), "variants": weighted_variants})
    for f, wf in enumerate(fold_w):
        outside = np.flatnonzero(folds != f)
        outside_list = outside.tolist()
        for rows in row_blocks(outside, block_rows):
            tasks2.append({"descriptor": P, "rows": rows.tolist(), "members": outside_list,
                           "variants": [{"name": f"heldout{f}/full", "full": 1},
                                        {"name": f"heldout{f}/weighted", "weights": wf.tolist()}]})
    red2 = reduce_round(N, runner.run(problem, tasks2, "blocks: weighting",
                                      lambda stage, fr: report(stage, 0.75 + 0.15 * fr)))
    lap("round2")

    doc, per_query, class_pairs = _assemble(
        collection, names, P, weighted_name, S, groups, red1, red2, sal, w, fold_w, fold_unscored, folds, scored,
        matrices, R, n_random, seed, sens_keys, with_both, with_sensitivity, K, T, hks_c, I, J, inter_rows,
        n_scored, shap_plan, notes, pairs_listed_max)
    del red1, red2, problem, tasks, tasks2  # reduced into per_query and doc: not held through the bootstrap
    lap("reduce")
    doc["timings"] = timings
    # JSON-safe once; overlap.pairs is built JSON-safe (service.analysis.overlap) and not copied (~0.4 kB a pair)
    listed = doc["overlap"]["pairs"]
    doc["overlap"]["pairs"] = []
    doc = _json_safe(doc)
    doc["overlap"]["pairs"] = listed
    if n_boot:  # the confidence section and the three-way claims, from the per-query vectors only
        # imported here: service.report.claims reads service.analysis.confidence, whose package imports this module
        from service.report.claims import evaluate_claims

        doc["confidence"] = confidence_section(per_query, codes, doc, n_boot=n_boot, seed=seed, pairs=class_pairs)
        doc["claims"] = _json_safe([v.as_dict() for v in evaluate_claims(doc)])
        doc["confidence"] = _json_safe(doc["confidence"])
        # a timing: kept with the others, so that the section depends on the data and the seed only
        doc["timings"]["confidence"] = doc["confidence"].pop("seconds")
        doc["timings"]["confidence_overlap"] = doc["confidence"].pop("seconds_overlap", None)
    report("reduce", 1.0)
    return SuiteResult(doc, per_query, codes)


def _sample(scored: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """A seeded uniform sample (sorted) of n scored queries (at least 2, at most all)."""
    pool = np.flatnonzero(scored)
    n = int(min(pool.size, max(2, n)))
    return np.sort(rng.choice(pool, size=n, replace=False))


def _metrics(red: Reduced, key: str, scored: np.ndarray) -> dict[str, float | None]:
    return {"mAP": _mean(red.ap[key][scored]), "P@5": _mean(red.p5[key][scored]),
            "Top-1": _mean(red.top1[key][scored])}


def _pr(red: Reduced, key: str, scored: np.ndarray) -> dict[str, list[float]]:
    return {"recall": DEFAULT_RECALL_LEVELS.tolist(), "precision": red.pr[key][scored].mean(axis=0).tolist()}


def _nanmean(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else float("nan")


def _assemble(collection, names, P, weighted_name, S, groups, red1, red2, sal, w, fold_w, fold_unscored, folds,
              scored, matrices, R, n_random, seed, sens_keys, with_both, with_sensitivity, K, T, hks_c, I, J,
              inter_rows, n_scored, shap_plan, notes, pairs_listed_max):
    labels, codes, classes = collection.labels, collection.codes, collection.classes
    per_query: dict[str, np.ndarray] = {}
    retrieval: dict[str, Any] = {}
    pr_curves: dict[str, Any] = {}
    ap_full = {}
    for name in names:
        key = f"{name}/full"  # (Vectors build a dense array per access: read each once)
        retrieval[name] = _metrics(red1, key, scored)
        ap_full[name] = red1.ap[key]
        pr_curves[name] = _pr(red1, key, scored)
        per_query[f"retrieval/{name}/AP"] = red1.ap[key]
        per_query[f"retrieval/{name}/P@5"] = red1.p5[key]
        per_query[f"retrieval/{name}/Top-1"] = red1.top1[key]
        for i in range(S[name]):
            per_query[f"masked/{name}/{i}"] = red1.ap[f"{name}/drop/{i}"]
    tier = red1.tier if red1.tier is not None else np.zeros((0, 3), dtype=np.int64)
    class_pairs = pair_arrays(tier, matrices[P], codes, classes.size)  # every class pair, compact (the statistics')
    overlap_doc = overlap(tier, matrices[P], codes, classes, pairs=class_pairs, pairs_listed_max=pairs_listed_max)
    if with_both:
        pr_sum, n_pr = red1.pr_sum["HKS+WKS"]
        retrieval["HKS+WKS"] = {"mAP": finite_or_none(_nanmean(red1.ap["HKS+WKS"])),
                                "P@5": finite_or_none(_nanmean(red1.p5["HKS+WKS"])),
                                "Top-1": finite_or_none(_nanmean(red1.top1["HKS+WKS"]))}
        pr_curves["HKS+WKS"] = {"recall": DEFAULT_RECALL_LEVELS.tolist(),
                                "precision": (pr_sum / n_pr if n_pr else np.full(pr_sum.shape, np.nan)).tolist()}
        for metric, store in (("AP", red1.ap), ("P@5", red1.p5), ("Top-1", red1.top1)):
            per_query[f"retrieval/HKS+WKS/{metric}"] = store["HKS+WKS"]
    scale_groups_doc = {}
    for name in names:
        doc_g = {g: _metrics(red1, f"{name}/group/{g}", scored) for g in GROUP_NAMES}
        doc_g["full"] = retrieval[name]
        scale_groups_doc[name] = doc_g
        for g in GROUP_NAMES:
            per_query[f"group/{name}/{g}"] = red1.ap[f"{name}/group/{g}"]

    n_unscored = int((~scored).sum())
    if n_unscored:
        notes.append(f"{n_unscored} queries had no relevant shape (single-member class) and were left out of "
                     "every mean")

    # Saliency-weighted primary, hard-5, per class.
    retrieval[weighted_name] = _metrics(red2, f"{P}/weighted", scored)
    ap_w = red2.ap[f"{P}/weighted"]
    pr_curves[weighted_name] = _pr(red2, f"{P}/weighted", scored)
    for metric, store in (("AP", red2.ap), ("P@5", red2.p5), ("Top-1", red2.top1)):
        per_query[f"retrieval/{weighted_name}/{metric}"] = store[f"{P}/weighted"]
    hard5 = hardest_classes(ap_full[P], labels, 5)
    per_desc = {name: per_class_map(ap_full[name], labels) for name in names}
    per_w = per_class_map(ap_w, labels)
    per_class = {str(c): {**{name: per_desc[name][str(c)] for name in names}, f"{P}-weighted": per_w[str(c)]}
                 for c in classes}
    per_p = per_desc[P]
    class_order = sorted((c for c in per_p if per_p[c] is not None), key=lambda c: (per_p[c], c))

    # Controls.
    ap_random = np.stack([red1.ap[f"{P}/random/{j}"] for j in range(n_random)])
    rnd = random_control(ap_random, scored, labels, hard5, seed)
    for j in range(n_random):
        per_query[f"random/{j}"] = ap_random[j]
    for f, u in enumerate(fold_unscored):
        if u:
            notes.append(f"fold {f}: {u} queries had no relevant shape inside the fold (a class with one member "
                         "there) and were left out of the fold saliency")
    ap_cf = np.stack([red2.ap[f"{P}/crossfold/{f}"] for f in range(len(fold_w))])
    cf = cross_fold(ap_cf, scored, labels, hard5)
    per_query["cross_fold"] = np.where(scored, ap_cf.mean(axis=0), np.nan)
    # held_out per query: its weighted AP in every fold that scores it, each divided by that fold's number of
    # scored queries, times (scored queries / folds): so that its nanmean IS the reported mean of fold means.
    ho_parts, ho_sum, ho_any = [], np.zeros(len(codes)), np.zeros(len(codes), dtype=bool)
    for f in range(len(fold_w)):
        outside = np.flatnonzero(folds != f)
        ap_u, ap_wf = red2.ap[f"heldout{f}/full"][outside], red2.ap[f"heldout{f}/weighted"][outside]
        ho_parts.append((outside, ap_u, ap_wf))
        ok = np.isfinite(ap_wf)
        if ok.any():
            ho_sum[outside[ok]] += ap_wf[ok] / ok.sum()
            ho_any[outside[ok]] = True
    ho = held_out(ho_parts, labels, hard5)
    per_query["held_out"] = np.where(ho_any, ho_sum * ho_any.sum() / len(fold_w), np.nan)
    gains = [(per_w[c] - per_p[c], per_p[c]) for c in per_p if per_p[c] is not None and per_w[c] is not None]
    if len(gains) >= 3 and np.ptp([g[0] for g in gains]) > 0 and np.ptp([g[1] for g in gains]) > 0:
        res = stats.spearmanr([g[0] for g in gains], [g[1] for g in gains])
        gain_rho = {"rho": float(res[0]), "p": float(res[1])}
    else:
        gain_rho = {"rho": None, "p": None}
    robustness = {
        "hard5": hard5,
        "unweighted": {"mAP": retrieval[P]["mAP"], "hard5_mAP": subset_map(ap_full[P], labels, hard5)},
        "random": rnd,
        "cross_fold": cf,
        "saliency_weighted": {"mAP": retrieval[weighted_name]["mAP"], "hard5_mAP": subset_map(ap_w, labels, hard5)},
        "held_out": ho,
        "gain_vs_baseline_spearman": gain_rho,
        "weights": w.tolist(),
    }

    # Sensitivity (built-in spectral families only).
    sens: list[dict[str, Any]] = []
    if with_sensitivity:
        sens_map = {key: _nanmean(red1.ap["sens:" + key]) for key in sens_keys}
        for key in sens_keys:
            kind, k, t = key.split("/")[0], int(key.split("/")[1][1:]), int(key.split("/")[2][1:])
            per_query[f"sensitivity/{kind}/K{k}/T{t}"] = red1.ap["sens:" + key]
        sens, sens_notes = sensitivity_table(sens_map.get, K=K, T=T, hks_c=hks_c)
        notes += sens_notes
    else:
        notes.append("sensitivity: computed for the built-in spectral families (HKS, WKS) only; none was analysed")

    estimates: dict[str, Any] = {}
    pair_ap = np.stack([red1.ap[f"{P}/pair/{i}/{j}"][inter_rows] for i, j in zip(I, J, strict=False)])
    inter_doc, inter_est = interactions(pair_ap, ap_full[P], inter_rows, sal[P].map_full, sal[P].map_masked,
                                        n_scored_total=n_scored)
    if inter_est is not None:
        estimates[f"interactions.{P}"] = inter_est
        notes.append(f"interactions: estimated from {inter_rows.size} of {n_scored} queries (exact budget)")
    shap: dict[str, Any] = {}
    if shap_plan is not None:
        shap[P], shap_est = shapley_mod.shapley(shap_plan, red1.ap, ap_full[P], red1.ap[f"{P}/zero"], scored)
        if shap_est is not None:
            estimates[f"shapley.{P}"] = shap_est
            notes.append(f"shapley: estimated from {shap_est['n_queries']} of {n_scored} queries (exact budget)")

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
        "descriptors": {"analysed": list(names), "primary": P,
                        "n_scales": {name: S[name] for name in names}},
        "estimates": estimates,
        "n_shapes": len(collection),
        "n_classes": int(classes.size),
        "notes": notes,
    }
    return doc, per_query, class_pairs
