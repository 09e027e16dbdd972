"""Ranking by packed sort keys: the older ranking primitives, kept for their callers (the analysis engine's
drop variants, the reference AP of the tests); :mod:`service.retrieval` re-exports them. The ranking rule is
retrieval's: ascending distance, ties by ascending column index.

Each distance is packed with its column index into ONE int64 sort key (a non-negative float64 viewed as an int64
orders like the float; its lowest ``b`` bits are replaced by ``(index << 1) | irrelevant``, b = bit length of N,
plus 1), so distances closer than 2**-(52 - b) relative (about 1e-12 at N = 600) count as ties here (:func:`pack_keys`,
:func:`sort_tags`, :func:`rank_rows`, :class:`SortedRanking`); :func:`rank_relevant` sorts only each row's
survivors (the keys <= its last relevant key), grouped by power-of-two width.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

# Exponent bits all ones: any key OR-ed with this sorts after every finite distance (excluded items).
_EXCLUDED = np.int64(0x7FF0_0000_0000_0000)
# Padding of compacted rows: after every survivor, flagged irrelevant, column 0 (so column lookups stay valid).
PAD_KEY = _EXCLUDED | np.int64(1)
_MIN_WIDTH = 8  # narrowest padded row: P@5 and Top-1 read the first positions of every row


def index_bits(n_columns: int) -> int:
    """Low bits of a sort key that hold ``(column << 1) | irrelevant`` for ``n_columns`` columns."""
    return max(1, int(n_columns - 1).bit_length()) + 1


def sort_tags(codes: np.ndarray, rows: np.ndarray, gallery: np.ndarray,
              columns: np.ndarray | None = None) -> np.ndarray:
    """Low-bit tags (Q, C) for query ``rows`` (Q,) against gallery ``columns`` (C,) (default: all N).

    Tag = (global column index << 1) | (1 if not relevant); excluded items (the query itself, columns outside
    ``gallery`` (N,) bool) also get the exponent bits set so that they sort after every finite distance.
    """
    cols = np.arange(codes.shape[0]) if columns is None else np.asarray(columns)
    base = np.where(gallery[cols], cols.astype(np.int64) << 1, (cols.astype(np.int64) << 1) | 1 | _EXCLUDED)
    tags = np.bitwise_or(base[None, :], codes[rows][:, None] != codes[cols][None, :])
    # The query itself, wherever it is a column: found by binary search in the sorted column positions.
    order = np.argsort(cols, kind="stable")
    at = np.minimum(np.searchsorted(cols[order], rows), cols.shape[0] - 1)
    own = np.flatnonzero(cols[order[at]] == rows)
    tags[own, order[at[own]]] |= _EXCLUDED | 1
    return tags


@dataclass
class SortedRanking:
    """Rows of sorted keys and what AP/P@5/Top-1 need from them. ``keys`` (R, C) int64 sorted per row."""

    keys: np.ndarray
    n_rel: np.ndarray  # (R,)

    @property
    def relevant(self) -> np.ndarray:
        """(R, C) bool: is the item at each rank position relevant (excluded items never are)."""
        return (self.keys & 1) == 0

    def columns(self, width: int, n_columns: int) -> np.ndarray:
        """Global column indices (R, width) of the first ``width`` ranked items."""
        bits = index_bits(n_columns)
        return (self.keys[:, :width] & ((1 << bits) - 1)) >> 1

    def relevant_precisions(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(row, k, precision) of every relevant item: row-major, k = 1..n_rel[row], precision = k / rank."""
        width = self.keys.shape[1]
        pos = np.flatnonzero(self.relevant)
        row = pos // width
        rank = pos - row * width + 1
        starts = np.concatenate([[0], np.cumsum(self.n_rel)[:-1]])
        k = np.arange(pos.shape[0]) - np.repeat(starts, self.n_rel) + 1
        return row, k, k / rank

    def average_precision(self) -> np.ndarray:
        """AP (R,): mean precision at the ranks of the relevant items; NaN when a row has none."""
        row, _, precision = self.relevant_precisions()
        total = np.bincount(row, weights=precision, minlength=self.keys.shape[0])
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.n_rel > 0, total / self.n_rel, np.nan)

    def precision_at(self, k: int) -> np.ndarray:
        """Fraction of relevant items among the first k retrieved (R,); NaN for rows without relevant items."""
        hits = self.relevant[:, :k].sum(axis=1) / k
        return np.where(self.n_rel > 0, hits, np.nan)

    def interpolated_pr(self, levels: np.ndarray) -> np.ndarray:
        """Interpolated precision (R, L) at recall ``levels``: max precision at any recall >= level."""
        n_rows = self.keys.shape[0]
        out = np.full((n_rows, levels.shape[0]), np.nan)
        has = self.n_rel > 0
        if not np.any(has):
            return out
        row, k, precision = self.relevant_precisions()
        width = int(self.n_rel.max())
        table = np.zeros((n_rows, width))
        table[row, k - 1] = precision
        # Running max from the deepest relevant item back: precision interpolated to the right.
        table = np.maximum.accumulate(table[:, ::-1], axis=1)[:, ::-1]
        n_rel = np.maximum(self.n_rel, 1)
        need = np.clip(np.ceil(levels[None, :] * n_rel[:, None] - 1e-9).astype(np.int64), 1, None)  # smallest k
        vals = np.take_along_axis(table, need - 1, axis=1)
        out[has] = vals[has]
        return out


def pack_keys(distances: np.ndarray, tags: np.ndarray, n_columns: int, *, out: np.ndarray | None = None,
              non_negative: bool = False) -> np.ndarray:
    """Sort keys (..., C) int64 of ``distances`` (..., C) with their low-bit ``tags`` (broadcastable).

    Negative rounding residue (e.g. D_full - D_i) and -0.0 rank as distance 0; ``non_negative=True`` promises
    there is none (sums of squares), which saves a pass. ``out``: optional int64 buffer of the same size
    (reused across calls to avoid page-faulting fresh memory).
    """
    D = np.ascontiguousarray(distances, dtype=np.float64)
    clear = ~np.int64((1 << index_bits(n_columns)) - 1)
    keys = np.empty(D.shape, dtype=np.int64) if out is None else out.reshape(D.shape)
    np.bitwise_and(D.view(np.int64), clear, out=keys)
    if not non_negative:
        np.maximum(keys, 0, out=keys)  # the sign bit makes negative residue a negative int64
    np.bitwise_or(keys, tags, out=keys)
    return keys


def relevant_index(codes: np.ndarray, rows: np.ndarray, gallery: np.ndarray, columns: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Positions (Q, R) in ``columns`` of each query row's relevant items and their validity mask (Q, R).

    R = the largest class in the gallery; rows with fewer relevant items are padded (mask False) with a valid
    position. Used to read the relevant keys of a row without scanning or sorting it.
    """
    cols = np.arange(codes.shape[0]) if columns is None else np.asarray(columns)
    inside = gallery[cols]
    pos = np.flatnonzero(inside)  # positions of gallery columns
    col_codes = codes[cols[pos]]
    by_class = pos[np.argsort(col_codes, kind="stable")]
    n_classes = int(codes.max()) + 1
    counts = np.bincount(col_codes, minlength=n_classes)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    width = max(1, int(counts.max()) if counts.size else 1)
    q_codes = codes[rows]
    k = np.arange(width)[None, :]
    valid = k < counts[q_codes][:, None]
    idx = np.minimum(starts[q_codes][:, None] + k, max(0, by_class.size - 1))
    found = by_class[idx] if by_class.size else np.zeros(idx.shape, dtype=np.int64)
    valid &= cols[found] != rows[:, None]  # the query itself is never relevant
    return found.astype(np.int64), valid


def _group_widths(counts: np.ndarray, n_columns: int) -> np.ndarray:
    """Padded width of each row: the next power of two >= its survivor count (at least _MIN_WIDTH), capped
    at the row length (a wider pad would only add sorting work)."""
    c = np.maximum(counts, _MIN_WIDTH)
    return np.minimum(np.left_shift(1, np.ceil(np.log2(c)).astype(np.int64)), max(n_columns, _MIN_WIDTH))


def rank_relevant(keys: np.ndarray, rel_flat: np.ndarray, rel_valid: np.ndarray, n_rel: np.ndarray, *,
                  single: bool = False):
    """Sorted survivor rows of ``keys`` (Q, C) int64: what AP/P@k/Top-1/PR need, without sorting whole rows.

    ``rel_flat`` (Q, R) flat indices into ``keys`` of each row's relevant items (``rel_valid`` (Q, R) marks the
    real ones), ``n_rel`` (Q,) their number. Yields ``(rows, SortedRanking)`` groups covering every row that has
    a relevant item; rows of one group share a padded width. ``single=True``: one group of the largest width
    (a plain ranking of every row, e.g. for the confusion matrix).
    """
    n_rows, width = keys.shape
    flat = keys.reshape(-1)
    last = np.where(rel_valid, np.take(flat, rel_flat), -1).max(axis=1)  # largest relevant key per row (Q,)
    # Survivors: rows without relevant items have last = -1, nothing survives. Flat positions are row-major,
    # so each row's count is a difference of two binary searches (cheaper than a second pass over the rows).
    where = np.flatnonzero(keys <= last[:, None])
    counts = np.diff(np.searchsorted(where, np.arange(n_rows + 1) * width))
    has = counts > 0
    if single:
        w = max(_MIN_WIDTH, int(counts.max()) if n_rows else 0)
        widths = np.where(has, w, 0)
    else:
        widths = np.where(has, _group_widths(counts, width), 0)
    order = np.argsort(widths, kind="stable")  # rows grouped by width, dataset order inside a group
    starts = np.zeros(n_rows, dtype=np.int64)
    starts[order] = np.concatenate([[0], np.cumsum(widths[order])[:-1]])  # each row's offset in the buffer
    buf = np.full(int(widths.sum()), PAD_KEY, dtype=np.int64)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    dest = np.repeat(starts - first, counts) + np.arange(where.size)  # row offset + position within the row
    buf[dest] = np.take(flat, where)
    bounds = np.flatnonzero(np.diff(widths[order])) + 1
    for group in np.split(order, bounds):
        w = int(widths[group[0]]) if group.size else 0
        if w == 0:
            continue
        start = int(starts[group[0]])
        rows_keys = buf[start:start + w * group.size].reshape(group.size, w)
        rows_keys.sort(axis=1)
        yield group, SortedRanking(rows_keys, n_rel[group])


def rank_rows(distances: np.ndarray, tags: np.ndarray, n_rel: np.ndarray, n_columns: int, *,
              out: np.ndarray | None = None) -> SortedRanking:
    """Sort rows of ``distances`` (..., C) float64 with their ``tags`` (broadcastable to it) into keys.

    ``n_rel`` (Q,) relevant counts of the Q rows of one matrix (a stack (S, Q, C) repeats them); ``n_columns``
    the number N of global column indices the tags can hold (see :func:`index_bits`).

    ``distances`` may carry tiny negative rounding residue (e.g. D_full - D_i): it ranks as 0. ``out`` is an
    optional int64 buffer of the same shape (reused across calls to avoid page-faulting fresh memory).
    """
    keys = pack_keys(distances, tags, n_columns, out=out)
    width = keys.shape[-1]
    keys.sort(axis=-1)
    keys2 = keys.reshape(-1, width)
    reps = keys2.shape[0] // n_rel.shape[0]
    return SortedRanking(keys2, np.tile(n_rel, reps))


def average_precision(distances: Any, relevant: Any, *, valid: Any = None) -> np.ndarray:
    """AP of each row of ``distances`` (Q, N) given ``relevant`` (Q, N) bool; ``valid`` (Q, N) bool marks the
    retrievable items (default all). Ties broken by column index. Rows without a relevant item get NaN.
    """
    D = np.asarray(distances, dtype=np.float64)
    rel = np.asarray(relevant, dtype=bool)
    if D.ndim != 2 or rel.shape != D.shape:
        raise ValueError(f"distances and relevant must be (Q, N) of the same shape, got {D.shape} and {rel.shape}")
    ok = np.ones_like(rel) if valid is None else np.asarray(valid, dtype=bool)
    if ok.shape != D.shape:
        raise ValueError(f"valid must have shape {D.shape}, got {ok.shape}")
    if not np.all(np.isfinite(D[ok])):
        raise ValueError("distances of retrievable items must be finite")
    rel = rel & ok
    cols = np.arange(D.shape[1], dtype=np.int64)
    tags = (cols << 1)[None, :] | ~rel
    tags = np.where(ok, tags, tags | _EXCLUDED)
    return rank_rows(D, tags, rel.sum(axis=1), D.shape[1]).average_precision()
