"""Compiled Lanczos step (numba) for :func:`service.lanczos.full_lanczos` (which documents why).

Private helper; imported on first use, so that importing the spectrum module does not load numba.
"""

from __future__ import annotations

import math

from numba import njit

# reassoc lets LLVM vectorise the dot products (several partial sums); contract allows FMAs. No nnan/ninf: a NaN
# from a failed solve must stay a NaN (the caller's certificate refuses it).
_FASTMATH = {"reassoc", "contract"}


@njit(cache=True, nogil=True, fastmath=_FASTMATH, boundscheck=False)
def _project_out(rows, count, w):
    """w -= rows[:count]^T (rows[:count] w) in place, ``rows`` (>= count, n) orthonormal, ``w`` (n,): 4 rows per
    sweep (one read of each row for its dot product and its update)."""
    n = w.size
    i = 0
    while i + 4 <= count:
        a, b, c, d = rows[i], rows[i + 1], rows[i + 2], rows[i + 3]
        ha = hb = hc = hd = 0.0
        for t in range(n):
            x = w[t]
            ha += a[t] * x
            hb += b[t] * x
            hc += c[t] * x
            hd += d[t] * x
        for t in range(n):
            w[t] -= ha * a[t] + hb * b[t] + hc * c[t] + hd * d[t]
        i += 4
    while i < count:
        v = rows[i]
        h = 0.0
        for t in range(n):
            h += v[t] * w[t]
        for t in range(n):
            w[t] -= h * v[t]
        i += 1


@njit(cache=True, nogil=True, fastmath=_FASTMATH, boundscheck=False)
def _dot(x, y):
    s = 0.0
    for t in range(x.size):
        s += x[t] * y[t]
    return s


@njit(cache=True, nogil=True, fastmath=_FASTMATH, boundscheck=False)
def lanczos_step(basis, j, w, null_rows, beta_prev):
    """Lanczos step j on w = apply(basis[j]) (n,), in place: projected off ``null_rows`` (c, n), minus
    beta_prev basis[j-1] and alpha basis[j], then reorthogonalised against basis[:j+1] (a second pass only when the
    first cancelled more than half of w's norm). Returns (alpha, beta = ||w||)."""
    _project_out(null_rows, null_rows.shape[0], w)
    if j > 0:
        prev = basis[j - 1]
        for t in range(w.size):
            w[t] -= beta_prev * prev[t]
    cur = basis[j]
    alpha = _dot(cur, w)
    for t in range(w.size):
        w[t] -= alpha * cur[t]
    before = math.sqrt(_dot(w, w))
    beta = before
    for _ in range(2):
        _project_out(basis, j + 1, w)
        beta = math.sqrt(_dot(w, w))
        if beta > 0.5 * before:  # little cancellation: one pass reached rounding level
            break
        before = beta
    return alpha, beta
