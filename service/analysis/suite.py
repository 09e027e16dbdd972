"""``run_analysis``: every statistic of the paper (and three beyond it) from the cached global descriptors.

The suite is two rounds of query blocks (planned in :mod:`.rounds`, computed by :mod:`.engine`), each block
ranking its queries under a list of variants (masks and weight vectors over the descriptor's dimension -> scale
map):

1. per descriptor: the full descriptor (P@5, Top-1, PR; first-tier confusion for the primary), each scale
   masked, the three scale groups; for the primary: random weightings, the empty coalition, the pair masks of
   the interactions, the Shapley coalitions, and each fold's leave-one-out saliency; HKS+WKS and the
   sensitivity grid by one BLAS product each;
2. what needs the saliency of round 1: the saliency-weighted primary, the cross-fold weights on the full set,
   and the held-out protocol.

Every statistic is then a reduction of the per-query vectors (:mod:`.assemble`; ``per_query``, see
docs/ARCHITECTURE.md):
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

from service.analysis.assemble import assemble
from service.analysis.collection import Collection, descriptor_key
from service.analysis.confidence import confidence_section
from service.analysis.engine import (
    DEFAULT_BLOCK_ROWS,
    LocalRunner,
    Problem,
    pooled_scale_map,
    reduce_round,
)
from service.analysis.overlap import PAIRS_LISTED_MAX
from service.analysis.request import DEFAULT_EXACT_BUDGET, DEFAULTS
from service.analysis.rounds import (
    Rounds,
    SuiteInputs,
    descriptor_saliency,
    fold_weights,
    plan_studies,
    round1_tasks,
    round2_tasks,
)
from service.analysis.saliency import saliency_weights
from service.descriptors import DEFAULT_DESCRIPTORS, KINDS, SENSITIVITY_GRID, combine, resolve
from service.errors import AnalysisError
from service.retrieval import relevant_counts

DEFAULT_PRIMARY = "WKS"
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


class _Clock:
    """Seconds per stage (``timings``), each :meth:`lap` closing the stage that ran since the previous one."""

    def __init__(self) -> None:
        self.timings: dict[str, float] = {}
        self._last = time.perf_counter()

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.timings[stage] = self.timings.get(stage, 0.0) + now - self._last
        self._last = now


def run_suite(
    collection: Collection,
    *,
    K: int = DEFAULTS.K,
    T: int = DEFAULTS.T,
    hks_c: str = DEFAULTS.hks_c,
    seed: int = DEFAULTS.seed,
    n_random: int = DEFAULTS.n_random,
    n_folds: int = 3,
    n_shapley: int = 200,
    descriptors: Sequence[str] | None = None,
    primary: str | None = None,
    exact_budget: float = DEFAULT_EXACT_BUDGET,
    block_rows: int = DEFAULT_BLOCK_ROWS,
    runner: Any = None,
    n_boot: int = DEFAULTS.n_boot,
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
    inputs = _inputs(collection, K=K, T=T, hks_c=hks_c, seed=seed, n_random=n_random, n_folds=n_folds,
                     n_shapley=n_shapley, descriptors=descriptors, primary=primary, exact_budget=exact_budget,
                     block_rows=block_rows, pairs_listed_max=pairs_listed_max)
    clock = _Clock()
    doc, per_query, class_pairs = _analyse(inputs, runner, report, clock)  # the rounds are let go on return
    clock.lap("reduce")
    doc["timings"] = clock.timings
    doc = _finish(doc, per_query, collection.codes, class_pairs, n_boot=n_boot, seed=seed)
    report("reduce", 1.0)
    return SuiteResult(doc, per_query, collection.codes)


def _inputs(collection: Collection, *, K: int, T: int, hks_c: str, seed: int, n_random: int, n_folds: int,
            n_shapley: int, descriptors: Sequence[str] | None, primary: str | None, exact_budget: float,
            block_rows: int, pairs_listed_max: int) -> SuiteInputs:
    """The checked inputs of :func:`run_suite` (``AnalysisError`` for what it cannot analyse)."""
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
    scored = relevant_counts(codes, np.arange(N), np.ones(N, dtype=bool)) > 0
    S = {name: int(scale_maps[name].max()) + 1 for name in names}
    for name in names:
        if S[name] < 3:
            raise AnalysisError(f"descriptor {name!r} has {S[name]} scales; the suite needs at least 3")
    sens_keys: list[str] = []
    if any(name in KINDS for name in names):
        for k, t in SENSITIVITY_GRID + [(K, T)]:
            for kind in KINDS:
                key = descriptor_key(kind, k, t, hks_c)
                if key in collection.descriptors and key not in sens_keys:
                    sens_keys.append(key)
    return SuiteInputs(collection, names, P, matrices, scale_maps, S, scored, collection.folds(n_folds), sens_keys,
                       K=K, T=T, hks_c=hks_c, seed=seed, n_random=n_random, n_folds=n_folds, n_shapley=n_shapley,
                       exact_budget=exact_budget, block_rows=block_rows, pairs_listed_max=pairs_listed_max)


def _analyse(inputs: SuiteInputs, runner: Any, report: Progress, clock: _Clock
             ) -> tuple[dict[str, Any], dict[str, np.ndarray], Any]:
    """Both rounds of blocks, then their reduction: (the document, the per-query vectors, the class pairs)."""
    problem = _problem(inputs)
    studies = plan_studies(inputs)
    tasks = round1_tasks(inputs, studies)
    clock.lap("plan")
    red1 = reduce_round(inputs.N, runner.run(problem, tasks, "blocks: saliency, controls, interactions, Shapley",
                                             lambda stage, fr: report(stage, 0.75 * fr)))
    del tasks
    clock.lap("round1")
    sal = {name: descriptor_saliency(inputs, red1, name) for name in inputs.names}
    w = saliency_weights(sal[inputs.P].global_)
    fold_w, fold_unscored = fold_weights(inputs, red1)
    red2 = reduce_round(inputs.N, runner.run(problem, round2_tasks(inputs, w, fold_w), "blocks: weighting",
                                             lambda stage, fr: report(stage, 0.75 + 0.15 * fr)))
    clock.lap("round2")
    return assemble(inputs, Rounds(red1, red2, studies, sal, w, fold_w, fold_unscored))


def _problem(inputs: SuiteInputs) -> Problem:
    """The inputs of every block, shipped once: the matrices (HKS+WKS and the sensitivity grid's as well)."""
    mats = dict(inputs.matrices)
    if inputs.with_both:
        mats["HKS+WKS"] = combine(inputs.matrices["HKS"], inputs.matrices["WKS"])
    for key in inputs.sens_keys:
        mats["sens:" + key] = inputs.collection.descriptors[key]
    return Problem(mats, dict(inputs.scale_maps), inputs.collection.codes)


def _finish(doc: dict[str, Any], per_query: dict[str, np.ndarray], codes: np.ndarray, class_pairs: Any, *,
            n_boot: int, seed: int) -> dict[str, Any]:
    """The document JSON-safe, with the confidence section and the three-way claims when ``n_boot``."""
    # JSON-safe once; overlap.pairs is built JSON-safe (service.analysis.overlap) and not copied (~0.4 kB a pair)
    listed = doc["overlap"]["pairs"]
    doc["overlap"]["pairs"] = []
    doc = _json_safe(doc)
    doc["overlap"]["pairs"] = listed
    if n_boot:  # the confidence section and the three-way claims, from the per-query vectors only
        # imported on use: the claims' rules live in the report layer (service.report), above this one
        from service.report.claims import evaluate_claims

        doc["confidence"] = confidence_section(per_query, codes, doc, n_boot=n_boot, seed=seed, pairs=class_pairs)
        doc["claims"] = _json_safe([v.as_dict() for v in evaluate_claims(doc)])
        doc["confidence"] = _json_safe(doc["confidence"])
        # a timing: kept with the others, so that the section depends on the data and the seed only
        doc["timings"]["confidence"] = doc["confidence"].pop("seconds")
        doc["timings"]["confidence_overlap"] = doc["confidence"].pop("seconds_overlap", None)
    return doc
