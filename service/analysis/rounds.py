"""The suite's two rounds of query blocks (:mod:`.engine`): what a run analyses (:class:`SuiteInputs`), the
primary's draws (:class:`StudyPlan`), the tasks of each round, the weights planned between them, and the reduced
rounds (:class:`Rounds`) that :mod:`.assemble` turns into the results document.

A task is ``{"descriptor", "rows", ["members"], "variants"}``: its query rows ranked under each variant (a mask,
a weight vector, a coalition) of that descriptor, among ``members`` (default: every shape).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from service.analysis import shapley as shapley_mod
from service.analysis.collection import Collection
from service.analysis.controls import random_weights
from service.analysis.engine import Reduced, row_blocks
from service.analysis.groups import scale_groups
from service.analysis.interactions import pairs
from service.analysis.saliency import Saliency, saliency, saliency_weights
from service.descriptors import KINDS
from service.retrieval import relevant_counts

WEIGHTED = "WKS saliency-weighted"  # the default primary's weighted entry; "<primary> saliency-weighted" in general


@dataclass(frozen=True)
class SuiteInputs:
    """What one run analyses, checked: the descriptors (``names``, the primary ``P``, their matrices, scale maps
    and scale counts ``S``), the queries that are scored (those with a relevant shape), the class-balanced folds,
    the sensitivity grid's stored keys, and the options of :func:`run_suite`."""

    collection: Collection
    names: list[str]
    P: str
    matrices: dict[str, np.ndarray]
    scale_maps: dict[str, np.ndarray]
    S: dict[str, int]
    scored: np.ndarray  # (N,) bool
    folds: np.ndarray  # (N,) fold of each shape
    sens_keys: list[str]
    K: int
    T: int
    hks_c: str
    seed: int
    n_random: int
    n_folds: int
    n_shapley: int
    exact_budget: float
    block_rows: int
    pairs_listed_max: int

    @property
    def N(self) -> int:
        return len(self.collection)

    @property
    def n_scored(self) -> int:
        return int(self.scored.sum())

    @property
    def weighted_name(self) -> str:
        """The retrieval entry of the saliency-weighted primary."""
        return WEIGHTED if self.P == "WKS" else f"{self.P} saliency-weighted"

    @property
    def with_both(self) -> bool:
        """Whether the HKS+WKS concatenation is evaluated (both built-in sets analysed)."""
        return "HKS" in self.names and "WKS" in self.names

    @property
    def with_sensitivity(self) -> bool:
        """Whether the sensitivity grid is evaluated (a built-in spectral family analysed)."""
        return any(name in KINDS for name in self.names)


@dataclass(frozen=True)
class StudyPlan:
    """Round 1's draws for the primary: ``R`` (n_random, S) random weightings; the scale pairs ``I``, ``J`` of the
    interactions, ranked for the queries ``inter_rows`` (every scored one when ``inter_exact``, else a seeded
    sample within the exact budget); ``shap_plan`` the Shapley coalitions (None: no Shapley study)."""

    R: np.ndarray
    I: np.ndarray
    J: np.ndarray
    inter_rows: np.ndarray
    inter_exact: bool
    shap_plan: shapley_mod.ShapleyPlan | None


@dataclass(frozen=True)
class Rounds:
    """The two reduced rounds and what round 2 was planned from.

    ``red1``: every descriptor's full, masked and group rankings, HKS+WKS, the sensitivity grid, the primary's
    random weightings, pair masks and Shapley coalitions (``studies``), each fold's leave-one-out rankings;
    ``sal`` the saliency of each descriptor and ``w`` the primary's weights from it, ``fold_w`` each fold's
    weights (``fold_unscored``: queries a fold left out); ``red2``: the weighted primary, the cross-fold weights
    on the full set and the held-out protocol."""

    red1: Reduced
    red2: Reduced
    studies: StudyPlan
    sal: dict[str, Saliency]
    w: np.ndarray
    fold_w: list[np.ndarray]
    fold_unscored: list[int]


def plan_studies(inputs: SuiteInputs) -> StudyPlan:
    """The primary's random weightings, interaction pairs and Shapley coalitions; the queries of the interactions
    and of Shapley sampled (one seeded generator, in that order) when their cost passes the exact budget."""
    SP, N, n_scored, budget = inputs.S[inputs.P], inputs.N, inputs.n_scored, inputs.exact_budget
    n_shapley = inputs.n_shapley
    R = random_weights(SP, inputs.n_random, inputs.seed)
    I, J = pairs(SP)
    sample_rng = np.random.default_rng([inputs.seed, 12])  # the estimates' query sample, independent of other draws
    inter_exact = I.size * n_scored * N <= budget
    inter_rows = np.flatnonzero(inputs.scored) if inter_exact else _sample(
        inputs.scored, int(budget // max(1, I.size * N)), sample_rng)
    shap_plan = None
    if n_shapley:
        shap_cost = n_shapley * (SP - 1) * n_scored * N / max(1, min(20, n_shapley // 2, n_scored))
        shap_sample = None
        if shap_cost > budget:
            n_blocks = max(1, min(20, n_shapley // 2))
            want = int(budget * n_blocks // max(1, n_shapley * (SP - 1) * N))
            shap_sample = _sample(inputs.scored, max(want, n_blocks), sample_rng)
        shap_plan = shapley_mod.plan(inputs.scored, SP, n_permutations=n_shapley, seed=inputs.seed,
                                     sample=shap_sample)
    return StudyPlan(R, I, J, inter_rows, inter_exact, shap_plan)


def _blocks(descriptor: str, rows: np.ndarray, block_rows: int, variants: list[dict[str, Any]],
            **extra: Any) -> list[dict[str, Any]]:
    """One task per block of ``rows``, each ranking its queries under ``variants``."""
    return [{"descriptor": descriptor, "rows": block.tolist(), **extra, "variants": variants}
            for block in row_blocks(rows, block_rows)]


def round1_tasks(inputs: SuiteInputs, studies: StudyPlan) -> list[dict[str, Any]]:
    """Round 1: every descriptor's variants (the primary's studies with them), HKS+WKS, the sensitivity grid,
    each fold's leave-one-out variants, the Shapley coalitions."""
    P, SP, block_rows, all_rows = inputs.P, inputs.S[inputs.P], inputs.block_rows, np.arange(inputs.N)
    tasks: list[dict[str, Any]] = []
    for name in inputs.names:
        tasks += _descriptor_tasks(inputs, name, studies)
    if inputs.with_both:
        tasks += _blocks("HKS+WKS", all_rows, block_rows, [{"name": "HKS+WKS", "gemm": 1, "metrics": 1, "pr": 1}])
    for key in inputs.sens_keys:
        tasks += _blocks("sens:" + key, all_rows, block_rows, [{"name": "sens:" + key, "gemm": 1}])
    for f in range(inputs.n_folds):
        members = np.flatnonzero(inputs.folds == f)
        fold_variants = [{"name": f"fold{f}/full", "full": 1}] + [
            {"name": f"fold{f}/drop/{i}", "drop": [i]} for i in range(SP)]
        # one member list shared by the fold's tasks (not a copy per task)
        tasks += _blocks(P, members, block_rows, fold_variants, members=members.tolist())
    plan = studies.shap_plan
    if plan is not None:
        for b, block in enumerate(plan.blocks):
            variants = [{"name": shapley_mod.variant_name(int(p)), "perm": plan.perms[p].tolist(), "upto": SP - 1}
                        for p in np.flatnonzero(plan.owner == b)]
            tasks += _blocks(P, block, block_rows, variants)
    return tasks


def _descriptor_tasks(inputs: SuiteInputs, name: str, studies: StudyPlan) -> list[dict[str, Any]]:
    """The full descriptor, each scale masked, the three scale groups; for the primary also the random
    weightings, the empty coalition (with Shapley) and the pair masks (with its own query blocks when sampled)."""
    P, S, block_rows = inputs.P, inputs.S[name], inputs.block_rows
    base = [{"name": f"{name}/full", "full": 1, "metrics": 1, "pr": 1, "tier": int(name == P)}]
    base += [{"name": f"{name}/drop/{i}", "drop": [i]} for i in range(S)]
    base += [{"name": f"{name}/group/{g}", "keep": idx.tolist(), "metrics": 1} for g, idx in scale_groups(S).items()]
    if name != P:
        return _blocks(name, np.arange(inputs.N), block_rows, base)
    base += [{"name": f"{P}/random/{j}", "weights": studies.R[j].tolist()} for j in range(inputs.n_random)]
    if inputs.n_shapley:
        base.append({"name": f"{P}/zero", "zero": 1})
    pair_variants = [{"name": f"{P}/pair/{i}/{j}", "drop": [int(i), int(j)]}
                     for i, j in zip(studies.I, studies.J, strict=False)]
    if studies.inter_exact:  # the pair masks ride with the other variants
        return _blocks(name, np.arange(inputs.N), block_rows, base + pair_variants)
    return (_blocks(name, np.arange(inputs.N), block_rows, base)
            + _blocks(P, np.sort(studies.inter_rows), block_rows, pair_variants))


def descriptor_saliency(inputs: SuiteInputs, red1: Reduced, name: str) -> Saliency:
    """The saliency of descriptor ``name`` from its full and scale-masked rankings of round 1."""
    ap_masked = np.stack([red1.ap[f"{name}/drop/{i}"] for i in range(inputs.S[name])])
    return saliency(red1.ap[f"{name}/full"], ap_masked, inputs.scored)


def fold_weights(inputs: SuiteInputs, red1: Reduced) -> tuple[list[np.ndarray], list[int]]:
    """Each fold's saliency weights (from its leave-one-out rankings inside the fold) and its unscored queries."""
    codes, SP = inputs.collection.codes, inputs.S[inputs.P]
    fold_w, fold_unscored = [], []
    for f in range(inputs.n_folds):
        members = np.flatnonzero(inputs.folds == f)
        f_scored = relevant_counts(codes[members], np.arange(members.size), np.ones(members.size, dtype=bool)) > 0
        ap_f = red1.ap[f"fold{f}/full"][members]
        masked_f = np.stack([red1.ap[f"fold{f}/drop/{i}"][members] for i in range(SP)])
        fs = saliency(ap_f, masked_f, f_scored)
        fold_w.append(saliency_weights(fs.global_))
        fold_unscored.append(fs.n_unscored)
    return fold_w, fold_unscored


def round2_tasks(inputs: SuiteInputs, w: np.ndarray, fold_w: list[np.ndarray]) -> list[dict[str, Any]]:
    """Round 2: the saliency-weighted primary and each fold's weights on the full set; the held-out protocol
    (each fold's weights on the shapes outside it, beside the unweighted ranking there)."""
    P, block_rows = inputs.P, inputs.block_rows
    weighted_variants = [{"name": f"{P}/weighted", "weights": w.tolist(), "metrics": 1, "pr": 1}] + [
        {"name": f"{P}/crossfold/{f}", "weights": wf.tolist()} for f, wf in enumerate(fold_w)]
    tasks = _blocks(P, np.arange(inputs.N), block_rows, weighted_variants)
    for f, wf in enumerate(fold_w):
        outside = np.flatnonzero(inputs.folds != f)
        tasks += _blocks(P, outside, block_rows, [{"name": f"heldout{f}/full", "full": 1},
                                                  {"name": f"heldout{f}/weighted", "weights": wf.tolist()}],
                         members=outside.tolist())
    return tasks


def _sample(scored: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """A seeded uniform sample (sorted) of n scored queries (at least 2, at most all)."""
    pool = np.flatnonzero(scored)
    n = int(min(pool.size, max(2, n)))
    return np.sort(rng.choice(pool, size=n, replace=False))
