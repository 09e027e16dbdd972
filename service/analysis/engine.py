"""The analysis engine: per-query figures of query blocks under lists of variants, mapped and reduced.

Every statistic of the suite is a reduction of per-query vectors ("AP of query q when scale i is masked", ...).
A *problem* holds the inputs once: the (N, D) matrix and the dimension -> scale map of each descriptor, the class
codes (N,). A *task* is one block of queries of one descriptor (optionally inside a subset of the shapes: a
fold's leave-one-out, the held-out gallery) with a list of *variants*; :func:`compute_block` returns, for each
variant, the per-query AP (and P@5, Top-1, interpolated PR, first-tier confusion counts where asked). The same
function runs in the calling process, in the embedded pool and on Celery workers (``workers/rounds.py``).

Distances of a variant are sums of per-scale terms D_s(x, y) = sum_{d in scale s} (x_d - y_d)^2, computed for
the block's rows only -- (S, q, C) for q rows of the block at a time, q chosen so that the terms stay within
:data:`CHUNK_BYTES` -- never (S, N, N). Variant kinds (JSON dicts, ``name`` unique within a task):

- ``{"full": 1}``: sum of every term (the descriptor itself);
- ``{"drop": [i, j, ...]}``: the full distance minus the terms of the listed scales, subtracted in order
  (masking: every dimension of those scales zeroed);
- ``{"keep": [...]}``: the sum of only those terms (scale groups);
- ``{"weights": [w_0, ..., w_{S-1}]}``: sum_s w_s D_s (saliency weighting, random and fold weights);
- ``{"perm": [p_0, ..., p_{S-1}], "upto": k}``: prefix sums D_{p_0} + ... + D_{p_j}, j = 0..k-1 in that
  order (Shapley coalitions; the variant yields k per-query rows named ``name/j``);
- ``{"zero": 1}``: every distance 0 (ranking by index: the empty Shapley coalition);
- ``{"gemm": 1}``: squared distances of the descriptor by one BLAS product (:func:`service.retrieval.evaluate`;
  the concatenated HKS+WKS and the sensitivity grid, exactly as the suite always computed them).

The arithmetic of every kind is the one of the (T, N, N) implementation it replaces, element by element, so the
numbers are the same to the last bits wherever both run (tests/integration/test_analysis_engine_equality.py).
Flags on a variant: ``"metrics": 1`` (P@5 and Top-1 too), ``"pr": 1`` (per-query interpolated PR), ``"tier": 1``
(first-tier confusion counts: for every query of class A, the classes of its |A| - 1 nearest shapes).
"""

from __future__ import annotations

import io
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from service import descriptors
from service.errors import AnalysisError
from service.retrieval import DEFAULT_RECALL_LEVELS, block_metrics, evaluate, index_bits, pack_keys, sort_tags

CHUNK_BYTES = 64 * 1024 * 1024  # per-scale terms (S, q, C) float64 of one chunk of rows
STACK_BYTES = 32 * 1024 * 1024  # distance rows of the variants ranked in one block_metrics call
DEFAULT_BLOCK_ROWS = 256  # queries per task: seconds of work at N = 20,000, fine-grained enough to balance


@dataclass
class Problem:
    """The inputs of every block: descriptor matrices (N, D_k), their scale maps (D_k,) and the codes (N,)."""

    matrices: dict[str, np.ndarray]
    scales: dict[str, np.ndarray]
    codes: np.ndarray
    _cache: dict = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        self.codes = np.ascontiguousarray(self.codes, dtype=np.int64)
        n = self.codes.shape[0]
        for name, X in self.matrices.items():
            X = np.ascontiguousarray(X, dtype=np.float64)
            if X.ndim != 2 or X.shape[0] != n:
                raise AnalysisError(f"descriptor {name!r}: expected ({n}, D), got shape {X.shape}")
            self.matrices[name] = X
            if name in self.scales:
                self.scales[name] = check_scale_map(self.scales[name], X.shape[1], name)

    @property
    def n(self) -> int:
        return int(self.codes.shape[0])

    def columns_by_scale(self, name: str) -> list[np.ndarray]:
        """(transposed) columns (n_dims_s, N) of each scale, dimensions in ascending order."""
        key = ("by_scale", name)
        if key not in self._cache:
            X, scale_of = self.matrices[name], self.scales[name]
            self._cache[key] = [np.ascontiguousarray(X[:, scale_of == s].T) for s in range(int(scale_of.max()) + 1)]
        return self._cache[key]

    def to_bytes(self) -> bytes:
        """One npz (the Celery path stores it once per analysis; workers read it once per process)."""
        buf = io.BytesIO()
        arrays = {"codes": self.codes}
        for i, name in enumerate(self.matrices):
            arrays[f"X{i}"] = self.matrices[name]
            if name in self.scales:
                arrays[f"S{i}"] = self.scales[name]
        np.savez(buf, names=np.array(list(self.matrices), dtype=str), **arrays)
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> Problem:
        with np.load(io.BytesIO(data)) as z:
            names = [str(x) for x in z["names"]]
            matrices = {name: z[f"X{i}"] for i, name in enumerate(names)}
            scales = {name: z[f"S{i}"] for i, name in enumerate(names) if f"S{i}" in z.files}
            return cls(matrices, scales, z["codes"])


def check_scale_map(scales: Any, n_dims: int, name: str = "descriptor") -> np.ndarray:
    """(D,) int scale of each dimension, every scale 0..S-1 owning at least one dimension."""
    s = np.asarray(scales)
    if s.shape != (n_dims,) or not np.issubdtype(s.dtype, np.integer):
        raise AnalysisError(f"{name}: the scale map must be {n_dims} integers, got {s.dtype} {s.shape}")
    s = s.astype(np.int64)
    if s.size == 0 or s.min() < 0:
        raise AnalysisError(f"{name}: scale indices must be >= 0")
    empty = np.setdiff1d(np.arange(int(s.max()) + 1), s)
    if empty.size:
        raise AnalysisError(f"{name}: scales {empty.tolist()} own no dimension")
    return s


def pooled_scale_map(n_dims: int) -> np.ndarray:
    """:func:`service.descriptors.pooled_scale_map` (dimension d belongs to scale d mod D/2), AnalysisError for an
    odd D."""
    try:
        return descriptors.pooled_scale_map(n_dims)
    except ValueError as exc:
        raise AnalysisError(str(exc)) from None


# ------------------------------------------------------------------------------------------------ one block


def _terms(cols_by_scale: list[np.ndarray], rows: np.ndarray, cols: np.ndarray | None) -> np.ndarray:
    """Per-scale terms (S, q, C) of query ``rows`` (global) against ``cols`` (global; None: all), one scale at a time.

    Each term is built exactly as the (T, N, N) implementation did: the first dimension's squared difference,
    then each further dimension's added in ascending order (element by element, so bit-identical).
    """
    S = len(cols_by_scale)
    width = cols_by_scale[0].shape[1] if cols is None else cols.shape[0]
    out = np.empty((S, rows.shape[0], width))
    scratch = np.empty((rows.shape[0], width))
    for s, dims in enumerate(cols_by_scale):
        for k in range(dims.shape[0]):
            gallery = dims[k] if cols is None else dims[k][cols]
            target = out[s] if k == 0 else scratch
            np.subtract.outer(dims[k][rows], gallery, out=target)
            np.square(target, out=target)
            if k:
                out[s] += scratch
    return out


def _expand(variants: Sequence[Mapping[str, Any]]) -> list[tuple[str, Mapping[str, Any], int | None]]:
    """(row name, variant, prefix index) of every per-query row a variant list produces."""
    out = []
    for v in variants:
        if "perm" in v:
            out += [(f"{v['name']}/{j}", v, j) for j in range(int(v["upto"]))]
        else:
            out.append((str(v["name"]), v, None))
    return out


def _distance_rows(v: Mapping[str, Any], j: int | None, terms: np.ndarray, full: np.ndarray, out: np.ndarray,
                   perm_state: dict) -> bool:
    """Write the (q, C) distances of one variant row into ``out``; True when they are sums of squares only."""
    if "full" in v:
        out[...] = full
        return True
    if "drop" in v:
        drop = list(v["drop"])
        np.subtract(full, terms[drop[0]], out=out)
        for i in drop[1:]:
            np.subtract(out, terms[i], out=out)  # (D_full - D_i) - D_j: the order of the old pair masks
        return False
    if "keep" in v:
        out[...] = terms[list(v["keep"])].sum(axis=0)
        return True
    if "weights" in v:
        w = np.asarray(v["weights"], dtype=np.float64)
        out[...] = np.tensordot(w, terms, axes=([0], [0]))
        return bool(np.all(w >= 0))
    if "perm" in v:
        key = v["name"]
        acc = perm_state.get(key)
        if acc is None or j == 0:
            acc = perm_state[key] = np.zeros(full.shape)
        acc += terms[int(v["perm"][j])]  # 0 + D_p0 + D_p1 + ...: the order of the old coalition sums
        out[...] = acc
        return True
    if "zero" in v:
        out[...] = 0.0
        return True
    raise AnalysisError(f"unknown variant {dict(v)!r}")


def compute_block(problem: Problem, task: Mapping[str, Any]) -> dict[str, Any]:
    """Per-query figures of one task: ``{"rows": (Q,) global, "ap": {row name: (Q,)}, "p5", "top1", "pr",
    "tier": (k, 3) [query class, retrieved class, count]}``.

    ``task``: ``descriptor``, ``rows`` (global query indices), optional ``members`` (sorted global indices of
    a subset: leave-one-out among them only, ranked as a collection of its own), ``variants``.
    """
    name = task["descriptor"]
    rows = np.asarray(task["rows"], dtype=np.int64)
    members = None if task.get("members") is None else np.asarray(task["members"], dtype=np.int64)
    variants = list(task["variants"])
    out: dict[str, Any] = {"rows": rows, "ap": {}, "p5": {}, "top1": {}, "pr": {}, "tier": None}
    if rows.size == 0:
        return out
    if any("gemm" in v for v in variants):
        if len(variants) != 1 or members is not None:
            raise AnalysisError("a gemm variant is computed alone, on the whole collection")
        return _gemm_block(problem, name, rows, variants[0], out)

    codes = problem.codes if members is None else problem.codes[members]
    local = rows if members is None else np.searchsorted(members, rows)
    if members is not None and not np.array_equal(members[local], rows):
        raise AnalysisError("block rows must be members of the task's subset")
    cols_by_scale = problem.columns_by_scale(name)
    width = problem.n if members is None else members.shape[0]
    S = len(cols_by_scale)
    expanded = _expand(variants)
    q_step = max(1, min(rows.size, CHUNK_BYTES // (8 * S * width)))
    v_step = max(1, STACK_BYTES // (8 * q_step * width))
    ap = {r: np.empty(rows.size) for r, _, _ in expanded}
    tiers = []
    for q0 in range(0, rows.size, q_step):
        sl = slice(q0, q0 + q_step)
        q_rows = local[sl]  # the block's queries in the (sub)collection's own indexing
        terms = _terms(cols_by_scale, rows[sl], members)
        full = terms.sum(axis=0)
        perm_state: dict = {}
        stack = np.empty((min(v_step, len(expanded)), q_rows.size, width))
        for v0 in range(0, len(expanded), v_step):
            group = expanded[v0:v0 + v_step]
            D = stack[:len(group)]
            nonneg = all([_distance_rows(v, j, terms, full, D[k], perm_state) for k, (_, v, j) in enumerate(group)])
            want_pr = any(v.get("pr") for _, v, _ in group)
            m = block_metrics(D, codes, q_rows, non_negative=nonneg,
                              recall_levels=DEFAULT_RECALL_LEVELS if want_pr else None)
            for k, (r, v, _) in enumerate(group):
                ap[r][sl] = m.ap[k]
                if v.get("metrics"):
                    out["p5"].setdefault(r, np.empty(rows.size))[sl] = m.p5[k]
                    out["top1"].setdefault(r, np.empty(rows.size))[sl] = m.top1[k]
                if v.get("pr"):
                    out["pr"].setdefault(r, np.empty((rows.size, DEFAULT_RECALL_LEVELS.size)))[sl] = m.pr[k]
                if v.get("tier"):
                    tiers.append(first_tier_counts(D[k], codes, q_rows))
    out["ap"] = ap
    if tiers:
        out["tier"] = _merge_tiers(tiers)
    return out


def _gemm_block(problem: Problem, name: str, rows: np.ndarray, v: Mapping[str, Any], out: dict) -> dict:
    mask = np.zeros(problem.n, dtype=bool)
    mask[rows] = True
    res = evaluate(problem.matrices[name], problem.codes, query_mask=mask)
    r = str(v["name"])
    out["ap"][r] = res.ap[rows]
    if v.get("metrics"):
        out["p5"][r], out["top1"][r] = res.p5[rows], res.top1_hits[rows]
    if v.get("pr"):  # evaluate averages the block's PR rows; kept as the block's sum (x its scored count)
        n_scored = int(np.isfinite(res.ap[rows]).sum())
        out["pr"][r] = {"sum": res.precision * n_scored if n_scored else np.zeros(res.precision.shape),
                        "n": n_scored}
    return out


def first_tier_counts(D: np.ndarray, codes: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """(k, 3) int64 [query class, retrieved class, count] over the first tiers of ``rows`` (Q,) from their
    distance rows D (Q, C) (C = len(codes)); tier of a query of class A = its |A| - 1 nearest shapes, ranked by
    the project's rule (ties by index, the query itself excluded)."""
    n = codes.shape[0]
    tier = np.bincount(codes, minlength=int(codes.max()) + 1)[codes[rows]] - 1
    width = int(tier.max()) if tier.size else 0
    if width <= 0:
        return np.zeros((0, 3), dtype=np.int64)
    keys = pack_keys(D, sort_tags(codes, rows, np.ones(n, dtype=bool)), n)
    if width < n:
        keys = np.partition(keys, width - 1, axis=1)[:, :width]
    keys.sort(axis=1)
    retrieved = codes[(keys & ((1 << index_bits(n)) - 1)) >> 1]  # (Q, width) class of each ranked item
    inside = np.arange(width)[None, :] < tier[:, None]
    n_classes = int(codes.max()) + 1
    flat = (codes[rows][:, None] * n_classes + retrieved)[inside]
    pairs, counts = np.unique(flat, return_counts=True)
    return np.stack([pairs // n_classes, pairs % n_classes, counts], axis=1).astype(np.int64)


def _merge_tiers(parts: Iterable[np.ndarray]) -> np.ndarray:
    parts = [p for p in parts if p.size]
    if not parts:
        return np.zeros((0, 3), dtype=np.int64)
    allp = np.concatenate(parts)
    key = allp[:, 0] * (int(allp[:, 1].max()) + 1) + allp[:, 1]
    uniq, inv = np.unique(key, return_inverse=True)
    counts = np.bincount(inv, weights=allp[:, 2]).astype(np.int64)
    first = np.zeros(uniq.size, dtype=np.int64)
    first[inv[::-1]] = np.arange(allp.shape[0])[::-1]
    return np.stack([allp[first, 0], allp[first, 1], counts], axis=1)


# ------------------------------------------------------------------------------------------------ serialisation


def encode_block(result: Mapping[str, Any]) -> bytes:
    """One block's result as npz bytes (what a Celery worker stores)."""
    arrays: dict[str, np.ndarray] = {"rows": np.asarray(result["rows"])}
    for part in ("ap", "p5", "top1"):
        for r, vec in result[part].items():
            arrays[f"{part}|{r}"] = np.asarray(vec)
    for r, val in result["pr"].items():
        if isinstance(val, dict):
            arrays[f"prsum|{r}"] = np.asarray(val["sum"])
            arrays[f"prn|{r}"] = np.asarray(val["n"])
        else:
            arrays[f"pr|{r}"] = np.asarray(val)
    if result.get("tier") is not None:
        arrays["tier"] = np.asarray(result["tier"])
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def decode_block(data: bytes) -> dict[str, Any]:
    out: dict[str, Any] = {"ap": {}, "p5": {}, "top1": {}, "pr": {}, "tier": None}
    with np.load(io.BytesIO(data)) as z:
        for key in z.files:
            arr = z[key]
            if key == "rows":
                out["rows"] = arr
            elif key == "tier":
                out["tier"] = arr
            else:
                part, r = key.split("|", 1)
                if part == "prsum":
                    out["pr"].setdefault(r, {})["sum"] = arr
                elif part == "prn":
                    out["pr"].setdefault(r, {})["n"] = int(arr)
                else:
                    out[part][r] = arr
    return out


# ------------------------------------------------------------------------------------------------ runners


class LocalRunner:
    """Runs a round's tasks in this process (``processes=1``) or in a forked process pool (the embedded path).

    The problem is handed to the pool by fork (never pickled); results come back as dicts of arrays.
    """

    def __init__(self, processes: int = 1):
        self.processes = max(1, int(processes))

    def run(self, problem: Problem, tasks: Sequence[Mapping[str, Any]], stage: str,
            progress: Callable[[str, float], None] | None = None) -> list[dict[str, Any]]:
        results: list[dict[str, Any] | None] = [None] * len(tasks)
        if self.processes == 1 or len(tasks) == 1:
            for i, task in enumerate(tasks):
                results[i] = compute_block(problem, task)
                if progress:
                    progress(stage, (i + 1) / len(tasks))
            return results  # type: ignore[return-value]
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        global _POOL_PROBLEM
        _POOL_PROBLEM = problem
        try:
            with ProcessPoolExecutor(self.processes, mp_context=multiprocessing.get_context("fork"),
                                     initializer=_pool_init) as pool:
                futures = {pool.submit(_pool_block, task): i for i, task in enumerate(tasks)}
                for done, future in enumerate(as_completed(futures), 1):
                    results[futures[future]] = future.result()
                    if progress:
                        progress(stage, done / len(tasks))
        finally:
            _POOL_PROBLEM = None
        return results  # type: ignore[return-value]


_POOL_PROBLEM: Problem | None = None


def _pool_init() -> None:
    import os

    from threadpoolctl import threadpool_limits

    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    threadpool_limits(1)


def _pool_block(task: Mapping[str, Any]) -> dict[str, Any]:
    assert _POOL_PROBLEM is not None
    return compute_block(_POOL_PROBLEM, task)


# ------------------------------------------------------------------------------------------------ reduction


class Vectors(Mapping):
    """Per-query vectors by row name, stored as the (rows, values) pieces the blocks returned; ``vectors[name]``
    is the dense (N,) (or (N, L)) array, NaN where no block covered a query. Rows that only a few queries have
    (a Shapley coalition is scored on one query block) so cost their pieces, not N floats each."""

    def __init__(self, n: int):
        self.n = n
        self._pieces: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}

    def add(self, name: str, rows: np.ndarray, values: np.ndarray) -> None:
        self._pieces.setdefault(name, []).append((rows, np.asarray(values)))

    def __getitem__(self, name: str) -> np.ndarray:
        pieces = self._pieces[name]
        out = np.full((self.n,) + pieces[0][1].shape[1:], np.nan)
        for rows, values in pieces:
            out[rows] = values
        return out

    def __iter__(self):
        return iter(self._pieces)

    def __len__(self) -> int:
        return len(self._pieces)

    def coverage(self, name: str) -> np.ndarray:
        seen = np.zeros(self.n, dtype=np.int64)
        for rows, _ in self._pieces[name]:
            np.add.at(seen, rows, 1)
        return seen


class Reduced:
    """Per-query vectors (N,) of every row name of a round, NaN where a query was not in any block."""

    def __init__(self, n: int):
        self.n = n
        self.ap = Vectors(n)
        self.p5 = Vectors(n)
        self.top1 = Vectors(n)
        self.pr = Vectors(n)  # (N, L) per-query PR
        self.pr_sum: dict[str, list] = {}  # gemm variants: [sum (L,), n]
        self.tier: np.ndarray | None = None

    def add(self, result: Mapping[str, Any]) -> None:
        rows = np.asarray(result["rows"], dtype=np.int64)
        for part, store in (("ap", self.ap), ("p5", self.p5), ("top1", self.top1)):
            for r, vec in result[part].items():
                store.add(r, rows, vec)
        for r, val in result["pr"].items():
            if isinstance(val, dict):
                acc = self.pr_sum.setdefault(r, [np.zeros(np.asarray(val["sum"]).shape), 0])
                acc[0] = acc[0] + val["sum"]
                acc[1] += int(val["n"])
            else:
                self.pr.add(r, rows, val)
        if result.get("tier") is not None:
            self.tier = result["tier"] if self.tier is None else _merge_tiers([self.tier, result["tier"]])

    def check_once(self) -> None:
        """Every row name covered each query at most once (a block counted twice would be a bug)."""
        for r in self.ap:
            seen = self.ap.coverage(r)
            if seen.max(initial=0) > 1:
                raise AnalysisError(f"per-query rows {r!r}: {int((seen > 1).sum())} queries were counted twice")


def reduce_round(n: int, results: Iterable[Mapping[str, Any]]) -> Reduced:
    """Reduce a round's block results (any iterable: a runner may load them one at a time)."""
    red = Reduced(n)
    for res in results:
        red.add(res)
    red.check_once()
    return red


def row_blocks(rows: np.ndarray, block_rows: int = DEFAULT_BLOCK_ROWS) -> list[np.ndarray]:
    """Consecutive blocks of ``rows`` of at most ``block_rows`` queries."""
    if not isinstance(block_rows, (int, np.integer)) or block_rows < 1:
        raise AnalysisError(f"block_rows must be a positive integer, got {block_rows!r}")
    rows = np.asarray(rows, dtype=np.int64)
    return [rows[s:s + block_rows] for s in range(0, rows.size, block_rows)]
