"""Compiled passes over a projection file's int8 row codes (numba), for :mod:`service.neighbors.codes`.

Private helper; imported on first use, so that importing the neighbour index does not load numba. Why compiled:
NumPy has no int8 product (``codes @ v`` would convert all n x D codes to a float temporary first); here each row's
64 bytes are converted and multiplied in registers, so the pass reads a quarter of the float32 matrix's bytes.
The bound each pass applies is derived in :mod:`service.neighbors.codes`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# reassoc lets LLVM vectorise the row's dot product (several partial sums; the bound holds for any order of the D
# float32 additions); contract allows FMAs (one rounding fewer). No nnan/ninf.
_FASTMATH = {"reassoc", "contract"}


@njit(cache=True, nogil=True, fastmath=_FASTMATH, boundscheck=False, inline="always")
def _dot(codes, r, v):
    """sum_d v[d] codes[r, d] in float32 (codes exact in float32: |c| <= 127)."""
    acc = np.float32(0.0)
    for d in range(codes.shape[1]):
        acc += np.float32(codes[r, d]) * v[d]
    return acc


@njit(cache=True, nogil=True, fastmath=_FASTMATH, boundscheck=False)
def code_scan(codes, info, alive, v, Aq, kap, margin, st, rq, start, stop, out):
    """Rows r of [start, stop) (ascending) whose lower bound is within tau, written to ``out``; returns how many
    there are (more than ``out.size``: only the first ``out.size`` are written).

    Row r passes when max(a - E, 0) <= (st + rho_r + rq)^2, a - E = (1 - kap) (Aq + b_r) + v . c_r - margin, with
    st = sqrt(tau) rounded up, rho_r = info[r, 1]; dead rows (alive[r] == 0) never pass.
    """
    count = 0
    lim = out.size
    for r in range(start, stop):
        low = (1.0 - kap) * (Aq + np.float64(info[r, 0])) + np.float64(_dot(codes, r, v)) - margin
        t = st + np.float64(info[r, 1]) + rq
        if low <= t * t and alive[r] != 0:
            if count < lim:
                out[count] = r
            count += 1
    return count


@njit(cache=True, nogil=True, fastmath=_FASTMATH, boundscheck=False)
def code_bounds(codes, info, rows, v, Aq, kap, margin, rq, low, up):
    """Lower and upper bounds (float64, before the caller's relative widening) of the y-space distance of
    ``rows``: low = max(sqrt(max(a - E, 0)) - rho, 0)^2, up = (sqrt(a + E) + rho)^2, rho = rho_r + rq."""
    for i in range(rows.size):
        r = rows[i]
        bb = Aq + np.float64(info[r, 0])
        g = np.float64(_dot(codes, r, v))
        rho = np.float64(info[r, 1]) + rq
        s = math.sqrt(max((1.0 - kap) * bb + g - margin, 0.0)) - rho
        low[i] = s * s if s > 0.0 else 0.0
        s = math.sqrt(max((1.0 + kap) * bb + g + margin, 0.0)) + rho
        up[i] = s * s
