"""Compiled solve with a symmetric LDL^T factor (numba): the inner loop of every shift-invert Lanczos step.

Private helper of :mod:`service.spectrum` (which documents the factorisation it comes from). Why compiled: SuperLU's
own ``solve`` runs two triangular solves over L and U, reading 2 nnz(L) stored values; for a symmetric matrix
factorised without pivoting U = D L^T, so one stored triangle, read once forwards (scatter by columns) and once
backwards (a dot product per column), gives the same solve from half the values, and SciPy has no compiled
triangular solve for sparse factors (``spsolve_triangular`` is 2.4 ms at 5k vertices against SuperLU's 0.4 ms).
Measured on FAUST-5k: 0.27 ms against SuperLU's 0.40 ms per solve (``bench/README.md``, section 5).
"""

from __future__ import annotations

import numpy as np
from numba import njit


# Compiled (or loaded from numba's cache) at import, so that a process that imports this module before forking
# (workers/local.py PRELOAD, the Celery worker's start-up) hands its children a ready kernel.
@njit("float64[::1](int32[::1], int32[::1], float64[::1], float64[::1], int32[::1], float64[::1], float64[::1])",
      cache=True, nogil=True, boundscheck=False)
def ldl_solve(indptr, indices, lower, pivots, perm, b, out):
    """out = A^-1 b for P A P^T = L D L^T, L unit lower triangular.

    indptr (n + 1,), indices (int32), lower : the strictly lower part of L in CSC (rows ascending within a
    column). pivots (n,) : D. perm (n,) int32 : row i of A is row perm[i] of P A. b, out (n,) float64.
    Returns out.
    """
    n = b.size
    y = np.empty(n)
    for i in range(n):
        y[perm[i]] = b[i]
    for j in range(n):  # L y = P b, by columns
        yj = y[j]
        if yj != 0.0:
            for p in range(indptr[j], indptr[j + 1]):
                y[indices[p]] -= lower[p] * yj
    for j in range(n):
        y[j] /= pivots[j]
    for j in range(n - 1, -1, -1):  # L^T z = y: row j of L^T is column j of L
        s = y[j]
        for p in range(indptr[j], indptr[j + 1]):
            s -= lower[p] * y[indices[p]]
        y[j] = s
    for i in range(n):
        out[i] = y[perm[i]]
    return out
