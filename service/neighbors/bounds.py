"""The bounds maths of the neighbour index: the weighted distance, its float32 error bound and the reference ranking.

d_w(x, y) = sum_d wd_d (x_d - y_d)^2 with one weight per dimension ``wd`` (D,); the float32 pass approximates it
by a(x) = A + B(x) - 2 G(x) within E(x) = kappa (A + B(x)) + ABS_MARGIN (the derivation: :mod:`service.neighbors`).
"""

from __future__ import annotations

import numpy as np

from service.descriptors import pooled_scale_map as pooled_scales  # noqa: F401  (the package exports it)

U32 = 2.0**-24
FLOAT32_SAFE_ABS = 1e18  # beyond this the float32 squares (and the bound) could overflow
# absolute part of the float32 bound: products and conversions that underflow err by <= 2^-150 each, which relative
# margins do not cover; with |x|, |q| < 1e18 and weights in [2^-100, 1] (see normalised_weights) the sum over D <= 2^10
# dimensions stays far below this
ABS_MARGIN = 2.0**-80
TINY_WEIGHT = 2.0**-100  # a positive weight below this (relative to the largest) is not trusted to float32


def kappa(D: int) -> float:
    """The relative error bound of the float32 pass (see the package docstring): E(x) = kappa (A + B(x))."""
    return (4 * D + 32) * U32


def upper_bound(low: np.ndarray, A, Blow: np.ndarray, kap: float) -> np.ndarray:
    """a + E from a - E (float64): E = kappa (A + B(x)) + ABS_MARGIN, with ``Blow`` = (1 - kappa) B(x) as the
    float32 pass computes it, so a + E = (a - E) + 2 kappa (A + Blow / (1 - kappa)) + 2 ABS_MARGIN."""
    return low + 2 * kap * (A + Blow.astype(np.float64) / (1 - kap)) + 2 * ABS_MARGIN


def bounds32(X: np.ndarray, qw32: np.ndarray, wd: np.ndarray, A: float) -> tuple[np.ndarray, np.ndarray]:
    """a - E and a + E (float64 (r,)) of the float32 rows X (r, D) for one query (the package docstring)."""
    kap = kappa(X.shape[1])
    Blow = np.square(X) @ (wd * (1 - kap)).astype(np.float32)
    low32 = X @ qw32
    low32 *= np.float32(-2.0)
    low32 += Blow
    low = low32.astype(np.float64) + A * (1 - kap) - ABS_MARGIN
    return low, upper_bound(low, A, Blow, kap)


def near_bounds(X32: np.ndarray, q: np.ndarray, wd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds (float64 (r,)) of the reference distance :func:`exact_distances` (q, x) of the rows
    whose float32 copies are X32 (r, D), for one float64 query q (D,).

    d~ = sum wd (x32 - q)^2 in float64. Rounding x to x32 moves sqrt(d) by at most rho = ||x - x32||_w <= u ||x||_w
    + 2^-150 sqrt(sum wd) (triangle inequality in the w-norm; the absolute term covers subnormals), with ||x||_w <=
    ||x32||_w / (1 - u); d~ and the reference each err by at most (D + 4) 2^-53 relative (D terms, all >= 0), as do
    the square roots and squares here, all inside eps = (2 D + 32) 2^-53. Unlike a -+ E their width is relative to
    the distance, not to the rows' norms: rows far from the origin but close to the query (replicated or jittered
    shapes) are told apart without reading their float64 rows.
    """
    D = X32.shape[1]
    X = X32.astype(np.float64)
    dt = np.square(X - q) @ wd
    rho = (U32 / (1 - U32)) * np.sqrt(np.square(X) @ wd) * (1 + 2.0**-40) + 2.0**-149 * np.sqrt(wd.sum())
    eps = (2 * D + 32) * 2.0**-53
    low = np.square(np.maximum(np.sqrt(dt * (1 - eps)) - rho, 0.0)) * (1 - eps)
    up = np.square(np.sqrt(dt * (1 + eps)) + rho) * (1 + eps)
    return low, up


def normalised_weights(wd: np.ndarray) -> tuple[np.ndarray, int]:
    """(wd 2^-e, e): rankings do not change when every weight is multiplied by one number, so the index ranks with
    weights whose largest is in (2^-16, 1] (1e39 overflows float32, 1e-45 underflows it) and multiplies the
    distances back by 2^e. A power of two keeps every product exact: the distances are the same bits as in the
    original scale. Weights already in that range (uniform, saliency) are kept as they are (e = 0)."""
    top = float(wd.max(initial=0.0))
    if top == 0.0 or 2.0**-16 < top <= 1.0:
        return wd, 0
    mant, e = np.frexp(top)
    e = int(e) - 1 if mant == 0.5 else int(e)  # top 2^-e in (0.5, 1]
    return np.ldexp(wd, -e), e


def dimension_weights(weights: np.ndarray | None, scales: np.ndarray) -> np.ndarray:
    """Per-scale weights (S,) (None: uniform) -> per-dimension weights wd (D,) = w[scales], float64."""
    scales = np.asarray(scales, dtype=np.int64)
    if weights is None:
        return np.ones(scales.shape[0], dtype=np.float64)
    return np.asarray(weights, dtype=np.float64)[scales]


def exact_distances(Q: np.ndarray, X: np.ndarray, wd: np.ndarray) -> np.ndarray:
    """d_w between queries Q (B, D) and rows X (M, D): float64 (B, M), sum_d wd_d (q_d - x_d)^2.

    The elementwise form, not the core's |x|^2 + |y|^2 - 2 x.y expansion (``retrieval.squared_distances``, equal
    to ~1e-16 (A + B)): each row's value depends on that row alone, so equal rows tie exactly whichever subset of
    rows is ranked (a BLAS product may sum the columns of one call in different orders).
    """
    Q = np.atleast_2d(np.asarray(Q, dtype=np.float64))
    X = np.asarray(X, dtype=np.float64)
    out = np.empty((Q.shape[0], X.shape[0]), dtype=np.float64)
    used = np.flatnonzero(wd)  # a zero weight times an overflowed square would be NaN, not the 0 it is
    if used.size < wd.shape[0]:
        Q, X, wd = Q[:, used], X[:, used], wd[used]
    step = max(1, (1 << 21) // max(X.shape[1], 1))  # 16 MB temporaries
    with np.errstate(over="ignore"):  # beyond ~1.8e308 a distance is +inf: ranked last, refused if answered
        for j in range(Q.shape[0]):
            for s in range(0, X.shape[0], step):
                diff = X[s:s + step] - Q[j]
                np.square(diff, out=diff)
                out[j, s:s + step] = (diff * wd).sum(axis=1)
    return out


def brute_force(Q: np.ndarray, X: np.ndarray, positions: np.ndarray, wd: np.ndarray, k: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """The reference: float64 distances to every row, ranked by (distance, position); (B, k) rows and distances."""
    D = exact_distances(Q, X, wd)
    k = min(k, X.shape[0])
    rows = np.empty((D.shape[0], k), dtype=np.int64)
    for j in range(D.shape[0]):
        rows[j] = np.lexsort((positions, D[j]))[:k]
    return rows, np.take_along_axis(D, rows, axis=1)

