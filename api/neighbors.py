"""Nearest shapes: weights parsing, the per-(dataset, parameter set) descriptor matrix cache, the k-NN ranking.

The distance is the core's (``service.retrieval.squared_distances``): with weights w (T,),
d_w(x, y) = sum_i w_i [(x_i - y_i)^2 + (x_{T+i} - y_{T+i})^2]; uniform weights are w = 1, the plain squared
Euclidean distance. Ties are broken by collection order (upload order), as in the core's leave-one-out ranking.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from sqlalchemy.orm import Session

from api import queries
from api.problems import Problem
from service import retrieval
from service.descriptors import DescriptorParams
from service.storage.models import Analysis

MAX_CACHED_MATRICES = 32


@dataclass(frozen=True)
class Weights:
    """One weight per scale: ``values`` (T,) float64, non-negative, or None for the plain distance."""

    kind: str  # uniform | saliency | explicit
    values: np.ndarray | None
    analysis_id: int | None = None

    def as_list(self, T: int) -> list[float]:
        return [1.0] * T if self.values is None else [float(x) for x in self.values]


def saliency_weights(saliency: list[float] | np.ndarray) -> np.ndarray:
    """w_i = max(s_i, 0) / sum_j max(s_j, 0): the paper's saliency weighting, (T,) -> (T,)."""
    s = np.asarray(saliency, dtype=np.float64)
    positive = np.where(np.isfinite(s), np.maximum(s, 0.0), 0.0)
    total = positive.sum()
    if not total > 0:
        raise ValueError("no scale has a positive saliency")
    return positive / total


def parse_weights(spec: str, *, T: int, kind: str, session: Session) -> Weights:
    """``uniform`` | ``saliency:<analysis id>`` | ``w0,w1,...`` (exactly T finite non-negative numbers)."""
    spec = spec.strip()
    if spec == "uniform":
        return Weights("uniform", None)
    if spec.startswith("saliency:"):
        raw_id = spec.partition(":")[2].strip()
        if not raw_id.isdigit() or not 0 < int(raw_id) < 2**31:
            raise Problem(400, f"weights={spec!r}: expected saliency:<analysis id>, e.g. saliency:3",
                          code="invalid_weights")
        analysis = session.get(Analysis, int(raw_id))
        if analysis is None:
            raise Problem(404, f"analysis {raw_id} does not exist", code="analysis_not_found")
        if analysis.status != "done" or not analysis.results:
            raise Problem(409, f"analysis {raw_id} has no results yet (status {analysis.status})",
                          code="analysis_not_done")
        saliency = (analysis.results.get("saliency") or {}).get(kind)
        if saliency is None:
            raise Problem(409, f"analysis {raw_id} has no {kind} saliency", code="saliency_missing")
        if len(saliency) != T:
            raise Problem(409, f"analysis {raw_id} has a {kind} saliency over {len(saliency)} scales, "
                               f"the descriptor has T={T}: pass T={len(saliency)}", code="saliency_mismatch")
        try:
            values = saliency_weights(saliency)
        except ValueError as exc:
            raise Problem(409, f"analysis {raw_id}: {exc}, so its weights are undefined",
                          code="saliency_not_positive") from exc
        return Weights("saliency", values, int(raw_id))
    parts = spec.split(",")
    try:
        values = np.array([float(p) for p in parts], dtype=np.float64)
    except ValueError as exc:
        raise Problem(400, f"weights={spec[:80]!r}: expected 'uniform', 'saliency:<analysis id>' or {T} "
                           "comma-separated numbers", code="invalid_weights") from exc
    if values.size != T:
        raise Problem(400, f"weights: {values.size} numbers given, the descriptor has T={T} scales",
                      code="invalid_weights")
    if not np.all(np.isfinite(values)) or np.any(values < 0):
        raise Problem(400, "weights must be finite and non-negative", code="invalid_weights")
    if not values.sum() > 0:
        raise Problem(400, "weights must not all be zero (every distance would be 0)", code="invalid_weights")
    return Weights("explicit", values)


def rank(distances: np.ndarray, k: int) -> np.ndarray:
    """Indices of the k smallest distances, nearest first, ties by index; (N,) -> (min(k, N),).

    argpartition keeps it O(N) for large collections; every candidate tied with the k-th value is kept before
    the exact lexicographic sort, so the result equals a stable full argsort's first k.
    """
    n = distances.shape[0]
    k = min(k, n)
    if k == 0:
        return np.empty(0, dtype=np.int64)
    if k < n:
        kth = np.partition(distances, k - 1)[k - 1]
        candidates = np.flatnonzero(distances <= kth)
    else:
        candidates = np.arange(n)
    order = np.lexsort((candidates, distances[candidates]))
    return candidates[order[:k]]


def query_distances(X: np.ndarray, q: np.ndarray, weights: Weights) -> np.ndarray:
    """Distances of the query q (2T,) to every row of X (N, 2T): (N,) through the core's distance."""
    D = retrieval.squared_distances(q[None, :], X, weights=weights.values)
    return np.asarray(D, dtype=np.float64).reshape(-1)


def neighbor_rows(matrix: queries.DescriptorMatrix, q: np.ndarray, weights: Weights, k: int,
                  exclude_row: int | None) -> list[dict]:
    """The k nearest shapes of ``matrix`` to q other than ``exclude_row``, as response items."""
    d = query_distances(matrix.X, q, weights)
    if exclude_row is not None:
        d = d.copy()
        d[exclude_row] = math.inf  # the query itself; +inf sorts last and k is capped at N - 1 below
        k = min(k, d.shape[0] - 1)
    rows = rank(d, k)
    return [
        {"rank": i + 1, "id": int(matrix.ids[r]), "name": matrix.names[r], "label": matrix.labels[r],
         "distance": float(d[r])}
        for i, r in enumerate(rows)
    ]


class MatrixCache:
    """Descriptor matrices per (dataset, parameter key), reloaded when the dataset's version changes.

    Every request pays one cheap aggregate query (:func:`api.queries.collection_version`); the matrix is
    reloaded only after meshes were added, deleted or updated. LRU-bounded; thread-safe for gunicorn threads.
    """

    def __init__(self, max_entries: int = MAX_CACHED_MATRICES):
        self.max_entries = max_entries
        self._entries: OrderedDict[tuple[int, str], tuple[tuple, queries.DescriptorMatrix]] = OrderedDict()
        self._lock = threading.Lock()
        self.loads = 0  # how many times a matrix was read from the database (observable in tests)

    def get(self, session: Session, dataset_id: int, params: DescriptorParams) -> queries.DescriptorMatrix:
        version = queries.collection_version(session, dataset_id)
        cache_key = (dataset_id, params.key)
        with self._lock:
            hit = self._entries.get(cache_key)
            if hit is not None and hit[0] == version:
                self._entries.move_to_end(cache_key)
                return hit[1]
        matrix = queries.descriptor_matrix(session, dataset_id, params.key, 2 * params.T)
        with self._lock:
            self.loads += 1
            self._entries[cache_key] = (version, matrix)
            self._entries.move_to_end(cache_key)
            while len(self._entries) > self.max_entries:
                self._entries.popitem(last=False)
        return matrix

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()


def descriptor_params(args: dict, K_default: int, T_default: int) -> DescriptorParams:
    """The parameter set of a neighbours/search request (400 for an impossible one)."""
    try:
        return DescriptorParams(args["descriptor"], args.get("K") or K_default, args.get("T") or T_default,
                                hks_c=args.get("hks_c", "4pi2"), wks_sigma=args.get("wks_sigma", "paper"))
    except ValueError as exc:
        raise Problem(400, str(exc), code="invalid_descriptor_parameters") from exc


def response_doc(*, query: dict, dataset_id: int, params: DescriptorParams, weights: Weights,
                 matrix: queries.DescriptorMatrix, neighbors: list[dict]) -> dict:
    return {
        "query": query,
        "dataset_id": dataset_id,
        "descriptor": params.kind,
        "parameters": params.key,
        "weights": {"kind": weights.kind, "analysis_id": weights.analysis_id, "values": weights.as_list(params.T)},
        "collection_size": int(matrix.ids.shape[0]),
        "neighbors": neighbors,
    }
