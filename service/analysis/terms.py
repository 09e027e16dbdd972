"""Per-scale distance terms: the structure every ablation of the suite is built from.

For a single-kind descriptor matrix X (N, 2T), the squared distance splits into T per-scale terms
D_i(x, y) = (x_i - y_i)^2 + (x_{T+i} - y_{T+i})^2. Masking scale i (zeroing dims i and T + i of every descriptor)
removes exactly D_i, keeping only a subset S of scales gives sum_{i in S} D_i and a weighted distance is
sum_i w_i D_i. So the T matrices are computed once and every mask, group, weighting, interaction and Shapley
coalition is a sum of them followed by one ranking -- never a recomputation from the descriptors.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import numpy as np

from service.errors import AnalysisError
from service.retrieval import SortedRanking, rank_rows, relevant_counts, sort_tags

# Rows ranked per call when a stack of distance matrices is evaluated: bounds the int64 key buffer
# (rows x N x 8 bytes, about 23 MB at N = 600) while keeping numpy's per-call overhead negligible.
_ROWS_PER_CALL = 4800


class ScaleTerms:
    """Leave-one-out retrieval among the N shapes of X (N, 2T), as per-scale terms (T, N, N) float64.

    ``codes`` (N,) integer class codes. Every shape is both a query and a gallery item (restrict a protocol by
    building ScaleTerms on the subset of rows). Memory: 8 T N^2 bytes (92 MB at N = 600, T = 32).
    """

    def __init__(self, X: np.ndarray, codes: np.ndarray):
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] % 2 or X.shape[1] < 2:
            raise AnalysisError(f"descriptors must be (N, 2T) single-kind HKS or WKS, got shape {X.shape}")
        if X.shape[0] != codes.shape[0]:
            raise AnalysisError(f"{X.shape[0]} descriptors but {codes.shape[0]} labels")
        self.N, self.T = X.shape[0], X.shape[1] // 2
        self.codes = codes
        mean_part, max_part = X[:, : self.T].T, X[:, self.T:].T  # (T, N) each
        terms = np.square(mean_part[:, :, None] - mean_part[:, None, :])
        terms += np.square(max_part[:, :, None] - max_part[:, None, :])
        self.terms = terms  # (T, N, N)
        self.full = terms.sum(axis=0)  # (N, N)
        rows = np.arange(self.N)
        gallery = np.ones(self.N, dtype=bool)
        self.tags = sort_tags(codes, rows, gallery)  # (N, N)
        self.n_rel = relevant_counts(codes, rows, gallery)  # (N,)
        self.scored = self.n_rel > 0
        self._buffer = np.empty(0, dtype=np.int64)

    # -- distance matrices -------------------------------------------------------------------------------

    def masked(self, drop: Sequence[int]) -> np.ndarray:
        """Distances (N, N) with the scales ``drop`` masked: D_full - sum of their terms (the fast path)."""
        return self.full - self.terms[list(drop)].sum(axis=0)

    def only(self, keep: Sequence[int]) -> np.ndarray:
        """Distances (N, N) using only the scales ``keep``."""
        return self.terms[list(keep)].sum(axis=0)

    def weighted(self, weights: np.ndarray) -> np.ndarray:
        """Weighted distances: (T,) -> (N, N), or a stack (S, T) -> (S, N, N)."""
        w = np.asarray(weights, dtype=np.float64)
        return np.tensordot(w, self.terms, axes=([w.ndim - 1], [0]))

    # -- ranking -----------------------------------------------------------------------------------------

    def rank(self, D: np.ndarray) -> SortedRanking:
        """Rank one distance matrix (N, N) (or a small stack (S, N, N)) with the leave-one-out tags."""
        size = D.size
        if self._buffer.size < size:
            self._buffer = np.empty(size, dtype=np.int64)
        return rank_rows(D, self.tags, self.n_rel, self.N, out=self._buffer[:size])

    def ap(self, D: np.ndarray) -> np.ndarray:
        """Per-query AP of a distance matrix (N, N) -> (N,) or a stack (S, N, N) -> (S, N); NaN if unscored."""
        lead = D.shape[:-2]
        flat = D.reshape(-1, self.N, self.N)
        out = np.empty((flat.shape[0], self.N))
        for start, stop in self._chunks(flat.shape[0]):
            out[start:stop] = self.rank(flat[start:stop]).average_precision().reshape(stop - start, self.N)
        return out.reshape(*lead, self.N)

    def ap_rows(self, D: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Per-query AP of a stack (S, Q, N) of distance rows for the queries ``rows`` (Q,) -> (S, Q)."""
        out = np.empty(D.shape[:2])
        step = max(1, _ROWS_PER_CALL // max(1, rows.size))
        need = min(D.shape[0], step) * rows.size * self.N
        if self._buffer.size < need:
            self._buffer = np.empty(need, dtype=np.int64)
        for start in range(0, D.shape[0], step):
            chunk = D[start:start + step]
            ranking = rank_rows(chunk, self.tags[rows], self.n_rel[rows], self.N, out=self._buffer[:chunk.size])
            out[start:start + step] = ranking.average_precision().reshape(chunk.shape[0], rows.size)
        return out

    def mean_ap(self, ap: np.ndarray) -> np.ndarray:
        """mAP over the scored queries (last axis) of per-query AP arrays."""
        if not np.any(self.scored):
            return np.full(ap.shape[:-1], np.nan)
        return ap[..., self.scored].mean(axis=-1)

    def metrics(self, D: np.ndarray) -> tuple[dict[str, float | None], np.ndarray]:
        """({"mAP", "P@5", "Top-1"}, per-query AP (N,)) of one distance matrix (N, N)."""
        ranking = self.rank(D)
        ap = ranking.average_precision()
        k5 = min(5, self.N - 1)
        out = {
            "mAP": _mean(ap[self.scored]),
            "P@5": _mean(ranking.precision_at(k5)[self.scored]),
            "Top-1": _mean(ranking.precision_at(1)[self.scored]),
        }
        return out, ap

    def _chunks(self, n_mats: int) -> Iterator[tuple[int, int]]:
        step = max(1, _ROWS_PER_CALL // max(1, self.N))
        for start in range(0, n_mats, step):
            yield start, min(n_mats, start + step)


def _mean(x: np.ndarray) -> float | None:
    return float(x.mean()) if x.size else None
