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
from service.retrieval import PAD_KEY, SortedRanking, pack_keys, rank_relevant, relevant_counts, relevant_index, sort_tags

# Rows ranked per call when a stack of distance matrices is evaluated: the int64 keys (rows x N x 8 bytes,
# 4.6 MB at N = 600) stay in cache across the passes of one call, and numpy's per-call overhead stays small.
_ROWS_PER_CALL = 1200


class ScaleTerms:
    """Leave-one-out retrieval among the N shapes of X (N, 2T), as per-scale terms (T, N, N) float64.

    ``codes`` (N,) integer class codes. Every shape is both a query and a gallery item (restrict a protocol by
    building ScaleTerms on the subset of rows). Memory: 8 T N^2 bytes (92 MB at N = 600, T = 32), C-contiguous
    so that each term D_i is one contiguous (N, N) block (a strided layout makes every sum of terms 30x slower).
    """

    def __init__(self, X: np.ndarray, codes: np.ndarray):
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] % 2 or X.shape[1] < 2:
            raise AnalysisError(f"descriptors must be (N, 2T) single-kind HKS or WKS, got shape {X.shape}")
        if X.shape[0] != codes.shape[0]:
            raise AnalysisError(f"{X.shape[0]} descriptors but {codes.shape[0]} labels")
        self.N, self.T = X.shape[0], X.shape[1] // 2
        self.codes = codes
        mean_part = np.ascontiguousarray(X[:, : self.T].T)  # (T, N)
        max_part = np.ascontiguousarray(X[:, self.T:].T)
        terms = np.empty((self.T, self.N, self.N))
        scratch = np.empty((self.N, self.N))
        for i in range(self.T):  # one scale at a time: no (T, N, N) temporary besides the result
            np.subtract.outer(mean_part[i], mean_part[i], out=terms[i])
            np.square(terms[i], out=terms[i])
            np.subtract.outer(max_part[i], max_part[i], out=scratch)
            np.square(scratch, out=scratch)
            terms[i] += scratch
        self.terms = terms  # (T, N, N)
        self.full = terms.sum(axis=0)  # (N, N)
        rows = np.arange(self.N)
        gallery = np.ones(self.N, dtype=bool)
        self.tags = sort_tags(codes, rows, gallery)  # (N, N)
        self.n_rel = relevant_counts(codes, rows, gallery)  # (N,)
        self.scored = self.n_rel > 0
        self.rel_pos, self.rel_valid = relevant_index(codes, rows, gallery)  # (N, R) each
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

    def _keys(self, D: np.ndarray, rows: np.ndarray | None, non_negative: bool = False) -> np.ndarray:
        """Sort keys (S * Q, N) of a stack of distance rows, in a reused buffer."""
        tags = self.tags if rows is None else self.tags[rows]
        if self._buffer.size < D.size:
            self._buffer = np.empty(D.size, dtype=np.int64)
        return pack_keys(D, tags, self.N, out=self._buffer[:D.size], non_negative=non_negative).reshape(-1, self.N)

    def _relevant(self, n_mats: int, rows: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Flat key indices (S * Q, R) of the relevant items of a stack of S matrices of Q rows, validity, n_rel."""
        pos = self.rel_pos if rows is None else self.rel_pos[rows]
        valid = self.rel_valid if rows is None else self.rel_valid[rows]
        n_rel = self.n_rel if rows is None else self.n_rel[rows]
        q = pos.shape[0]
        offsets = (np.arange(n_mats * q) * self.N).reshape(n_mats, q, 1)
        flat = (pos[None, :, :] + offsets).reshape(n_mats * q, -1)
        return flat, np.tile(valid, (n_mats, 1)), np.tile(n_rel, n_mats)

    def _ap_block(self, D: np.ndarray, rows: np.ndarray | None, non_negative: bool) -> np.ndarray:
        """AP (S * Q,) of a stack (S, Q, N) (rows: the query of each of the Q rows, None = all N)."""
        keys = self._keys(D, rows, non_negative)
        flat, valid, n_rel = self._relevant(keys.shape[0] // (self.N if rows is None else rows.size), rows)
        out = np.full(keys.shape[0], np.nan)
        for group, ranking in rank_relevant(keys, flat, valid, n_rel):
            out[group] = ranking.average_precision()
        return out

    def rank(self, D: np.ndarray) -> SortedRanking:
        """Ranking of one distance matrix (N, N) with the leave-one-out tags: every row, truncated after its last
        relevant item (later positions hold padding flagged irrelevant; unscored rows hold padding only)."""
        keys = self._keys(D, None)
        flat, valid, n_rel = self._relevant(1, None)
        width = 8
        out = None
        for group, ranking in rank_relevant(keys, flat, valid, n_rel, single=True):
            width = ranking.keys.shape[1]
            out = np.full((self.N, width), PAD_KEY, dtype=np.int64)
            out[group] = ranking.keys
        if out is None:
            out = np.full((self.N, width), PAD_KEY, dtype=np.int64)
        return SortedRanking(out, self.n_rel)

    def ap(self, D: np.ndarray, *, non_negative: bool = False) -> np.ndarray:
        """Per-query AP of a distance matrix (N, N) -> (N,) or a stack (S, N, N) -> (S, N); NaN if unscored.

        ``non_negative=True``: D is a sum of terms (no subtraction residue to clamp), one pass cheaper."""
        lead = D.shape[:-2]
        flat = D.reshape(-1, self.N, self.N)
        out = np.empty((flat.shape[0], self.N))
        for start, stop in self._chunks(flat.shape[0]):
            out[start:stop] = self._ap_block(flat[start:stop], None, non_negative).reshape(stop - start, self.N)
        return out.reshape(*lead, self.N)

    def ap_rows(self, D: np.ndarray, rows: np.ndarray, *, non_negative: bool = False) -> np.ndarray:
        """Per-query AP of a stack (S, Q, N) of distance rows for the queries ``rows`` (Q,) -> (S, Q)."""
        out = np.empty(D.shape[:2])
        step = max(1, _ROWS_PER_CALL // max(1, rows.size))
        for start in range(0, D.shape[0], step):
            chunk = D[start:start + step]
            out[start:start + step] = self._ap_block(chunk, rows, non_negative).reshape(chunk.shape[0], rows.size)
        return out

    def mean_ap(self, ap: np.ndarray) -> np.ndarray:
        """mAP over the scored queries (last axis) of per-query AP arrays."""
        if not np.any(self.scored):
            return np.full(ap.shape[:-1], np.nan)
        return ap[..., self.scored].mean(axis=-1)

    def metrics(self, D: np.ndarray, per_query: dict[str, np.ndarray] | None = None
                ) -> tuple[dict[str, float | None], np.ndarray]:
        """({"mAP", "P@5", "Top-1"}, per-query AP (N,)) of one distance matrix (N, N).

        ``per_query``: if given, receives the per-query vectors {"AP", "P@5", "Top-1"} (N,), NaN if unscored."""
        ranking = self.rank(D)
        ap = ranking.average_precision()
        k5 = min(5, self.N - 1)
        p5, top1 = ranking.precision_at(k5), ranking.precision_at(1)
        out = {
            "mAP": _mean(ap[self.scored]),
            "P@5": _mean(p5[self.scored]),
            "Top-1": _mean(top1[self.scored]),
        }
        if per_query is not None:  # for the bootstrap (service.analysis.confidence)
            per_query.update({"AP": np.where(self.scored, ap, np.nan), "P@5": np.where(self.scored, p5, np.nan),
                              "Top-1": np.where(self.scored, top1, np.nan)})
        return out, ap

    def _chunks(self, n_mats: int) -> Iterator[tuple[int, int]]:
        step = max(1, _ROWS_PER_CALL // max(1, self.N))
        for start in range(0, n_mats, step):
            yield start, min(n_mats, start + step)


def _mean(x: np.ndarray) -> float | None:
    return float(x.mean()) if x.size else None
