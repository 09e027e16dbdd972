"""Shapley values of the scales for mAP, by permutation sampling stratified over query blocks.

Value of a coalition S of scales: v(S) = mAP of retrieval with only the scales in S (distance sum_{i in S} D_i).
v(empty) = mAP_none: every distance is 0, so each ranking is by index (the stable tie rule); it is computed,
not assumed. Shapley values are linear in v, and v = sum_b v_b where v_b(S) = (sum of the APs of the scored
queries of block b) / (number of scored queries). Each sampled permutation is scored on one block (round-robin,
so every block gets the same number of permutations): the estimate sum_b mean_{perms of b} of the marginal
contributions is unbiased, sums exactly to mAP_full - mAP_none (each permutation telescopes to
v_b(full) - v_b(empty)), and costs 1/B of scoring every permutation on every query. Standard error:
sqrt(sum_b var_b / n_b) with var_b the sample variance of the marginals of block b.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from service.analysis.terms import ScaleTerms
from service.errors import AnalysisError


def shapley(terms: ScaleTerms, *, n_permutations: int = 200, n_blocks: int = 20, seed: int = 0,
            progress: Callable[[float], None] | None = None) -> dict[str, Any]:
    """Shapley values (T,) of the scales with standard errors and the efficiency check."""
    if not isinstance(n_permutations, (int, np.integer)) or n_permutations < 2:
        raise AnalysisError(f"Shapley sampling needs at least 2 permutations, got {n_permutations!r}")
    T = terms.T
    rng = np.random.default_rng(seed)
    scored = np.flatnonzero(terms.scored)
    if scored.size == 0:
        raise AnalysisError("no query has a relevant shape: Shapley values of mAP are undefined")
    n_blocks = int(max(1, min(n_blocks, n_permutations // 2, scored.size)))
    blocks = np.array_split(rng.permutation(scored), n_blocks)
    perms = np.argsort(rng.random((n_permutations, T)), axis=1)  # (P, T) uniform random permutations
    owner = np.arange(n_permutations) % n_blocks
    n_scored = scored.size

    v_full = terms.ap(terms.full)
    v_none = terms.ap(np.zeros((terms.N, terms.N)))
    marginals = np.empty((n_permutations, T))
    done = 0
    for b, rows in enumerate(blocks):
        mine = np.flatnonzero(owner == b)
        P = perms[mine]  # (n_b, T)
        full_b = float(v_full[rows].sum() / n_scored)
        prev = np.full(mine.size, float(v_none[rows].sum() / n_scored))
        sub = terms.terms[:, rows, :]  # (T, Q_b, N): this block's rows of every term
        acc = np.zeros((mine.size, rows.size, terms.N))
        for k in range(T):
            acc += sub[P[:, k]]
            if k == T - 1:
                value = np.full(mine.size, full_b)  # the full coalition: exact, so the sum check is exact
            else:
                value = terms.ap_rows(acc, rows, non_negative=True).sum(axis=1) / n_scored
            marginals[mine, P[:, k]] = value - prev
            prev = value
        done += mine.size
        if progress is not None:
            progress(done / n_permutations)

    phi = np.zeros(T)
    var = np.zeros(T)
    for b in range(n_blocks):
        m = marginals[owner == b]
        phi += m.mean(axis=0)
        var += m.var(axis=0, ddof=1) / m.shape[0] if m.shape[0] > 1 else 0.0
    map_full = float(terms.mean_ap(v_full))
    map_none = float(terms.mean_ap(v_none))
    return {
        "values": phi.tolist(),
        "stderr": np.sqrt(var).tolist(),
        "n_permutations": int(n_permutations),
        "n_query_blocks": n_blocks,
        "seed": int(seed),
        "sum": float(phi.sum()),
        "mAP_full": map_full,
        "mAP_none": map_none,
        "sum_check": float(phi.sum() - (map_full - map_none)),
        "definition": "v(S) = mAP with only the scales in S; mAP_none = v(empty) = every distance 0, ranking by "
                      "index; permutations stratified over query blocks (see service.analysis.shapley)",
    }
