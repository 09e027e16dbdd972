"""Pairwise interactions and Shapley values against brute-force masking and exact enumeration."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from service.analysis import shapley as shapley_mod
from service.analysis.engine import LocalRunner, Problem, pooled_scale_map, reduce_round, row_blocks
from service.analysis.suite import run_suite
from service.retrieval import average_precision, evaluate
from tests.unit.test_analysis_data import make_collection, masked


@pytest.fixture(scope="module")
def small():
    coll = make_collection(n_classes=4, per_class=5, T=4, seed=9, noise=0.9)
    return coll, coll.get("WKS", T=4)


def shapley(coll, X, *, n_permutations, seed, n_blocks=20):
    """The suite's Shapley computation (plan -> engine blocks -> reduction) on one descriptor matrix."""
    n_rel = np.bincount(coll.codes)[coll.codes] - 1
    scored = n_rel > 0
    T = X.shape[1] // 2
    pl = shapley_mod.plan(scored, T, n_permutations=n_permutations, n_blocks=n_blocks, seed=seed)
    tasks = [{"descriptor": "X", "rows": list(range(len(coll))),
              "variants": [{"name": "full", "full": 1}, {"name": "zero", "zero": 1}]}]
    for b, block in enumerate(pl.blocks):
        variants = [{"name": shapley_mod.variant_name(int(p)), "perm": pl.perms[p].tolist(), "upto": T - 1}
                    for p in np.flatnonzero(pl.owner == b)]
        tasks += [{"descriptor": "X", "rows": rows.tolist(), "variants": variants} for rows in row_blocks(block, 3)]
    problem = Problem({"X": X}, {"X": pooled_scale_map(X.shape[1])}, coll.codes)
    red = reduce_round(len(coll), LocalRunner(1).run(problem, tasks, "shapley"))
    doc, est = shapley_mod.shapley(pl, red.ap, red.ap["full"], red.ap["zero"], scored)
    assert est is None
    return doc


def test_interactions_equal_brute_force_pair_masking(small):
    coll, X = small
    doc = run_suite(coll, T=4, n_random=2, n_shapley=0, descriptors=["WKS"]).doc["interactions"]["WKS"]
    full = evaluate(X, coll.labels).mAP
    single = [full - evaluate(masked(X, [i]), coll.labels).mAP for i in range(4)]
    M = np.array(doc["matrix"])
    assert doc["n_pairs"] == 6 and np.allclose(M, M.T) and np.all(np.diag(M) == 0)
    for i, j in itertools.combinations(range(4), 2):
        pair = full - evaluate(masked(X, [i, j]), coll.labels).mAP
        assert M[i, j] == pytest.approx(pair - single[i] - single[j], abs=1e-12)
        assert doc["pair_drop"][i][j] == pytest.approx(pair, abs=1e-12)


def _exact_shapley(X, labels, codes):
    """Shapley values by enumerating every coalition (T = 4: 16 coalitions)."""
    T = X.shape[1] // 2
    n_rel = np.bincount(codes)[codes] - 1

    def v(S):
        if not S:  # all distances 0: ranking by index
            rel = codes[:, None] == codes[None, :]
            valid = ~np.eye(len(codes), dtype=bool)
            return float(np.mean(average_precision(np.zeros(rel.shape), rel, valid=valid)[n_rel > 0]))
        return evaluate(masked(X, [i for i in range(T) if i not in S]), labels).mAP

    phi = np.zeros(T)
    for i in range(T):
        others = [j for j in range(T) if j != i]
        for r in range(T):
            for S in itertools.combinations(others, r):
                weight = math.factorial(r) * math.factorial(T - r - 1) / math.factorial(T)
                phi[i] += weight * (v(set(S) | {i}) - v(set(S)))
    return phi, v(set(range(T))) - v(set())


def test_shapley_sums_exactly_and_matches_enumeration(small):
    coll, X = small
    exact, total = _exact_shapley(X, coll.labels, coll.codes)
    doc = shapley(coll, X, n_permutations=400, n_blocks=4, seed=1)
    phi, se = np.array(doc["values"]), np.array(doc["stderr"])
    assert doc["sum"] == pytest.approx(total, abs=1e-12)  # efficiency holds exactly, not only on average
    assert abs(doc["sum_check"]) < 1e-12
    assert doc["mAP_full"] - doc["mAP_none"] == pytest.approx(total, abs=1e-12)
    assert np.all(se > 0)
    assert np.all(np.abs(phi - exact) <= 4 * se + 1e-9)
    # One block scores every permutation on every query: a sampling estimate of the same values.
    one = shapley(coll, X, n_permutations=200, n_blocks=1, seed=2)
    assert np.all(np.abs(np.array(one["values"]) - exact) <= 4 * np.array(one["stderr"]) + 1e-9)


def test_shapley_is_deterministic_in_the_seed(small):
    coll, X = small
    a, b = shapley(coll, X, n_permutations=20, seed=5), shapley(coll, X, n_permutations=20, seed=5)
    assert a["values"] == b["values"]
    assert shapley(coll, X, n_permutations=20, seed=6)["values"] != a["values"]
