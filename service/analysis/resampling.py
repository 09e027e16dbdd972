"""Within-class resampling of the queries and the small statistics of the bootstrap.

Resampling unit: the *queries*, drawn with replacement *within their class* (every class keeps its number of
queries); the gallery stays the whole collection, so the per-query vectors of the analysis are reused and nothing
is re-ranked. Replicate b of a mean over queries is ``sum_x W[b, x] v(x) / sum_x W[b, x] [v(x) scored]`` with W
(n_boot, N) the multinomial counts of the resample, so every resampled mean of every vector is one GEMM
``W @ V.T`` (plus one for the scored indicator of each distinct NaN pattern). W is drawn once per analysis and
reused for every vector and every class mean.

Intervals are percentile 95% intervals. Paired differences carry a two-sided bootstrap p-value: the fraction of
replicates on the other side of zero from the estimate, doubled, floored at 1 / n_boot, capped at 1. Per-scale
significance uses Holm's step-down.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
from scipy import stats

from service.errors import AnalysisError
from service.floats import finite_or_none

LEVEL = 0.95
ALPHA = 0.05  # Holm's family-wise level over the S scales
STREAM = 14  # second entropy word of the bootstrap's random stream
W_ROWS = 64  # replicates per float64 slice of the count matrix (W_ROWS x N x 8 bytes: 26 MB at N = 50,000)


def bootstrap_rng(seed: int) -> np.random.Generator:
    """The bootstrap's random stream for an analysis seed."""
    return np.random.default_rng([int(seed), STREAM])


class Resampler:
    """Within-class query resampling as a count matrix W (n_boot, N), drawn once.

    ``codes`` (N,) int class codes. W holds the counts in the smallest unsigned type that holds the largest class
    (uint8 up to 255 members: n_boot N bytes, 50 MB at N = 50,000, n_boot = 1000); the products run on float64
    slices of :data:`W_ROWS` replicates (``W_ROWS`` x N x 8 bytes), never on a float64 copy of all of W.
    """

    def __init__(self, codes: np.ndarray, n_boot: int, rng: np.random.Generator):
        codes = np.asarray(codes)
        if codes.ndim != 1 or codes.size == 0:
            raise AnalysisError(f"codes must be a non-empty 1-D array, got shape {codes.shape}")
        if not isinstance(n_boot, (int, np.integer)) or n_boot < 10:
            raise AnalysisError(f"n_boot must be an integer >= 10, got {n_boot!r}")
        self.codes, self.n_boot, self.N = codes, int(n_boot), codes.size
        self.classes = np.unique(codes)
        self.members = [np.flatnonzero(codes == c) for c in self.classes]
        largest = max(m.size for m in self.members)
        W = np.zeros((self.n_boot, self.N), dtype=np.min_scalar_type(largest))
        rows = np.arange(self.n_boot)[:, None]
        for members in self.members:
            n_c = members.size
            draw = rng.integers(0, n_c, size=(self.n_boot, n_c))
            # counts of each member in each replicate (one bincount), into the class's columns of W
            flat = (rows * n_c + draw).ravel()
            W[:, members] = np.bincount(flat, minlength=self.n_boot * n_c).reshape(self.n_boot, n_c)
        self.W = W

    def _product(self, M: np.ndarray) -> np.ndarray:
        """W @ M (N, K) float64 -> (n_boot, K), on float64 slices of the replicates.

        Every slice has at least W_ROWS rows (the remainder joins the last one): BLAS then computes each output
        element in the same order as one product over all of W (a slice of a few rows may take another path)."""
        bounds = list(range(0, self.n_boot, W_ROWS))[: max(1, self.n_boot // W_ROWS)] + [self.n_boot]
        out = np.empty((self.n_boot, M.shape[1]))
        for lo, hi in zip(bounds[:-1], bounds[1:], strict=False):
            out[lo:hi] = self.W[lo:hi].astype(np.float64) @ M
        return out

    def means(self, V: np.ndarray, *, overwrite: bool = False) -> np.ndarray:
        """Resampled means over the scored (finite) queries of each row of V (M, N) -> (n_boot, M).

        NaN entries are unscored queries: they get weight 0 (indicator weights), so a replicate averages the
        scored queries it drew. A replicate that drew no scored query is NaN. ``overwrite``: V (float64) may be
        zeroed in place at its NaNs (no (M, N) copy)."""
        V = np.atleast_2d(np.asarray(V, dtype=np.float64))
        finite = np.isfinite(V)
        if overwrite:
            V[~finite] = 0.0
        else:
            V = np.where(finite, V, 0.0)
        num = self._product(V.T)  # (B, M)
        patterns, inverse = np.unique(finite, axis=0, return_inverse=True)  # few distinct NaN patterns
        den = self._product(patterns.T.astype(np.float64))[:, np.ravel(inverse)]
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)

    def class_means(self, V: np.ndarray, classes: np.ndarray) -> np.ndarray:
        """Resampled per-class means (n_boot, k, M) of the rows of V (M, N) for the class codes ``classes`` (k,)."""
        V = np.atleast_2d(np.asarray(V, dtype=np.float64))
        finite = np.isfinite(V)
        out = np.full((self.n_boot, len(classes), V.shape[0]), np.nan)
        index = {int(c): k for k, c in enumerate(self.classes)}
        for j, c in enumerate(classes):
            m = self.members[index[int(c)]]
            Wc = self.W[:, m].astype(np.float64)
            num = Wc @ np.where(finite[:, m], V[:, m], 0.0).T
            den = Wc @ finite[:, m].T.astype(np.float64)
            with np.errstate(invalid="ignore", divide="ignore"):
                out[:, j, :] = np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)
        return out


# ---- small statistics ---------------------------------------------------------------------------------------------
def percentile_interval(boot: np.ndarray, level: float = LEVEL, *, method: str = "linear") -> tuple[Any, Any]:
    """Percentile interval over axis 0 of replicates (B, ...) (NaN replicates ignored) -> (lo, hi)."""
    tail = 100 * (1 - level) / 2
    with np.errstate(invalid="ignore"):
        if np.all(np.isnan(boot)):
            shape = boot.shape[1:]
            return np.full(shape, np.nan), np.full(shape, np.nan)
        lo, hi = np.nanpercentile(boot, [tail, 100 - tail], axis=0, method=method)
    return lo, hi


def bootstrap_p(estimate: float, boot: np.ndarray) -> float | None:
    """Two-sided bootstrap p of ``estimate`` against 0: twice the fraction of replicates on the other side of zero
    (zero itself counts as the other side), floored at 1 / n_boot and capped at 1."""
    b = boot[np.isfinite(boot)]
    if not np.isfinite(estimate) or b.size == 0:
        return None
    if estimate == 0:
        return 1.0
    other = np.mean(b <= 0) if estimate > 0 else np.mean(b >= 0)
    return float(min(1.0, max(2.0 * other, 1.0 / b.size)))


def holm(p: np.ndarray, alpha: float = ALPHA) -> tuple[np.ndarray, np.ndarray]:
    """Holm's step-down: (rejected (S,) bool, adjusted p (S,)) for p-values (S,)."""
    p = np.asarray(p, dtype=float)
    S = p.size
    order = np.argsort(p, kind="stable")
    adjusted_sorted = np.minimum(1.0, np.maximum.accumulate((S - np.arange(S)) * p[order]))
    adjusted = np.empty(S)
    adjusted[order] = adjusted_sorted
    return adjusted <= alpha, adjusted


def _rank_rows(x: np.ndarray) -> np.ndarray:
    return stats.rankdata(x, axis=-1)


def row_pearson(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Pearson r of each row pair of x, y (..., n) -> (...); NaN where a row is constant."""
    xc = x - x.mean(axis=-1, keepdims=True)
    yc = y - y.mean(axis=-1, keepdims=True)
    den = np.sqrt((xc * xc).sum(axis=-1) * (yc * yc).sum(axis=-1))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, (xc * yc).sum(axis=-1) / np.where(den > 0, den, 1.0), np.nan)


def row_spearman(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Spearman rho (average ranks for ties) of each row pair (..., n) -> (...)."""
    return row_pearson(_rank_rows(x), _rank_rows(y))


def sign_changes(F: np.ndarray, tol: float = 1e-12) -> np.ndarray:
    """Sign changes along the last axis of F (..., S), entries with |F| <= tol skipped (they have no sign)."""
    s = np.where(np.abs(F) > tol, np.sign(F), 0.0)
    idx = np.where(s != 0, np.arange(s.shape[-1]), -1)
    last = np.maximum.accumulate(idx, axis=-1)  # index of the last signed entry at or before each position
    prev = np.concatenate([np.full(s.shape[:-1] + (1,), -1), last[..., :-1]], axis=-1)
    prev_sign = np.take_along_axis(s, np.maximum(prev, 0), axis=-1)
    change = (s != 0) & (prev >= 0) & (prev_sign != 0) & (prev_sign != s)
    return change.sum(axis=-1).astype(float)


def interval_doc(estimate: Any, boot: np.ndarray, *, with_p: bool = False, method: str = "linear"
                 ) -> dict[str, Any]:
    """{estimate, lo, hi} (None where not finite) of an estimate and its replicates; ``with_p``: and its bootstrap p."""
    lo, hi = percentile_interval(boot, method=method)
    out = {"estimate": finite_or_none(estimate), "lo": finite_or_none(lo), "hi": finite_or_none(hi)}
    if with_p:
        out["p"] = bootstrap_p(float(estimate), boot)
    return out


class quiet:
    """Silence numpy's 'mean of empty slice' warnings (all-NaN vectors give NaN, which we report as None)."""

    def __enter__(self):
        self._w = warnings.catch_warnings()
        self._w.__enter__()
        warnings.simplefilter("ignore", RuntimeWarning)

    def __exit__(self, *exc):
        self._w.__exit__(*exc)


class MeanTable:
    """Named per-query vectors, their point means (``est``) and resampled means (``boot``, (n_boot,) each),
    filled once by :meth:`run`."""

    def __init__(self) -> None:
        self.names: list[str] = []
        self.rows: list[np.ndarray] = []
        self.est: dict[str, Any] = {}
        self.boot: dict[str, np.ndarray] = {}

    def add(self, name: str, v: np.ndarray) -> None:
        self.names.append(name)
        self.rows.append(np.asarray(v, dtype=np.float64))

    def row(self, name: str) -> np.ndarray:
        """The vector added as ``name`` (before :meth:`run`)."""
        return self.rows[self.names.index(name)]

    def run(self, rs: Resampler) -> None:
        V = np.stack(self.rows) if self.rows else np.empty((0, rs.N))
        self.rows = []  # (M, N) once, not twice, while the products run
        with np.errstate(invalid="ignore"), quiet():
            self.est = dict(zip(self.names, np.nanmean(V, axis=1) if len(V) else [], strict=False))
        boot = rs.means(V, overwrite=True) if len(V) else np.empty((rs.n_boot, 0))
        self.boot = {n: boot[:, k] for k, n in enumerate(self.names)}

    def __contains__(self, name: str) -> bool:
        return name in self.names

    def both(self, fn: Callable[[Mapping[str, Any]], Any]) -> tuple[Any, Any]:
        """A derived quantity at the point estimate and on every replicate (the same formula on both)."""
        with np.errstate(invalid="ignore", divide="ignore"), quiet():
            return fn(self.est), fn(self.boot)
