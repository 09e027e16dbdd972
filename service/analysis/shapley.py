"""Shapley values of the scales for mAP, by permutation sampling stratified over query blocks.

Value of a coalition S of scales: v(S) = mAP of retrieval with only the scales in S (distance sum_{i in S} D_i).
v(empty) = mAP_none: every distance is 0, so each ranking is by index (the stable tie rule); it is computed,
not assumed. Shapley values are linear in v, and v = sum_b v_b where v_b(S) = (sum of the APs of the scored
queries of block b) / (number of scored queries). Each sampled permutation is scored on one block (round-robin,
so every block gets the same number of permutations): the estimate sum_b mean_{perms of b} of the marginal
contributions is unbiased, sums exactly to mAP_full - mAP_none (each permutation telescopes to
v_b(full) - v_b(empty)), and costs 1/B of scoring every permutation on every query. Standard error:
sqrt(sum_b var_b / n_b) with var_b the sample variance of the marginals of block b.

Above the cost budget the blocks partition a seeded uniform sample of the scored queries instead of all of
them (v normalised by the sample size); the estimates entry then adds the query-sampling error, the standard
error over the sampled queries of their per-query contribution (finite-population corrected), in quadrature.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from service.errors import AnalysisError


@dataclass
class ShapleyPlan:
    """Query blocks (random partition of the scored or sampled queries), permutations (P, S), owner (P,)."""

    blocks: list[np.ndarray]
    perms: np.ndarray
    owner: np.ndarray
    n_permutations: int
    seed: int


def plan(scored: np.ndarray, S: int, *, n_permutations: int = 200, n_blocks: int = 20, seed: int = 0,
         sample: np.ndarray | None = None) -> ShapleyPlan:
    """The blocks and permutations (the random draws are those of the (T, N, N) implementation)."""
    if not isinstance(n_permutations, (int, np.integer)) or n_permutations < 2:
        raise AnalysisError(f"Shapley sampling needs at least 2 permutations, got {n_permutations!r}")
    rng = np.random.default_rng(seed)
    pool = np.flatnonzero(scored) if sample is None else np.asarray(sample)
    if pool.size == 0:
        raise AnalysisError("no query has a relevant shape: Shapley values of mAP are undefined")
    n_blocks = int(max(1, min(n_blocks, n_permutations // 2, pool.size)))
    blocks = np.array_split(rng.permutation(pool), n_blocks)
    perms = np.argsort(rng.random((n_permutations, S)), axis=1)  # (P, S) uniform random permutations
    owner = np.arange(n_permutations) % n_blocks
    return ShapleyPlan(blocks, perms, owner, int(n_permutations), int(seed))


def variant_name(p: int) -> str:
    return f"shapley/{p}"


def shapley(pl: ShapleyPlan, prefix_ap: Mapping[str, np.ndarray], ap_full: np.ndarray, ap_none: np.ndarray,
            scored: np.ndarray) -> tuple[dict[str, Any], dict | None]:
    """Shapley values (S,) with standard errors and the efficiency check, from the per-query APs of every
    coalition prefix (``prefix_ap["shapley/p/k"]`` (N,), prefixes k = 0..S-2) and of the full / empty ones."""
    S = pl.perms.shape[1]
    pool = np.concatenate(pl.blocks)
    n_total = int(scored.sum())
    n_norm = pool.size  # = n_total when exact
    marginals = np.empty((pl.n_permutations, S))
    per_query = np.zeros((S, pool.size)) if n_norm < n_total else None
    offsets = np.concatenate([[0], np.cumsum([b.size for b in pl.blocks])])
    for b, rows in enumerate(pl.blocks):
        mine = np.flatnonzero(pl.owner == b)
        full_b = float(ap_full[rows].sum() / n_norm)
        prev = np.full(mine.size, float(ap_none[rows].sum() / n_norm))
        prev_q = np.tile(ap_none[rows], (mine.size, 1))
        for k in range(S):
            if k == S - 1:
                value = np.full(mine.size, full_b)  # the full coalition: exact, so the sum check is exact
                vq = np.tile(ap_full[rows], (mine.size, 1))
            else:
                vq = np.stack([prefix_ap[f"{variant_name(p)}/{k}"][rows] for p in mine])  # (n_b, Q_b)
                value = vq.sum(axis=1) / n_norm
            marginals[mine, pl.perms[mine, k]] = value - prev
            if per_query is not None:  # per-query contribution, averaged over the block's permutations
                np.add.at(per_query[:, offsets[b]:offsets[b + 1]], pl.perms[mine, k], (vq - prev_q) / mine.size)
            prev, prev_q = value, vq

    n_blocks = len(pl.blocks)
    phi = np.zeros(S)
    var = np.zeros(S)
    for b in range(n_blocks):
        m = marginals[pl.owner == b]
        phi += m.mean(axis=0)
        var += m.var(axis=0, ddof=1) / m.shape[0] if m.shape[0] > 1 else 0.0
    among = scored if per_query is None else np.isin(np.arange(scored.size), pool)  # exact: every scored query
    map_full = float(ap_full[among].mean())
    map_none = float(ap_none[among].mean())
    doc = {
        "values": phi.tolist(),
        "stderr": np.sqrt(var).tolist(),
        "n_permutations": int(pl.n_permutations),
        "n_query_blocks": n_blocks,
        "seed": int(pl.seed),
        "sum": float(phi.sum()),
        "mAP_full": map_full,
        "mAP_none": map_none,
        "sum_check": float(phi.sum() - (map_full - map_none)),
        "definition": "v(S) = mAP with only the scales in S; mAP_none = v(empty) = every distance 0, ranking by "
                      "index; permutations stratified over query blocks (see service.analysis.shapley)",
    }
    if per_query is None:
        return doc, None
    fpc = max(0.0, 1.0 - pool.size / n_total)
    se_query = per_query.std(axis=1, ddof=1) / np.sqrt(pool.size) * np.sqrt(fpc)
    return doc, {"n_queries": int(pool.size), "N": n_total, "values": np.sqrt(var + se_query ** 2).tolist()}
