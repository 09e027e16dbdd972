"""The int8 row codes of a projection file: a full pass over a quarter of the float32 matrix's bytes (issue 27).

Where the projection filter cannot prune (structureless rows: every direction carries about the same variance),
a reused weight vector's query used to take the full float32 pass, bound by memory bandwidth (256 MB per query at
1M x 64). The projection file (:class:`~service.neighbors.projection.Projection`) therefore also holds every row
quantised: with y(x) = sqrt(wd) (x - mu) (the projection's centred, weighted coordinates, in which d_w(q, x) =
||y(q) - y(x)||^2), row r is stored as int8 codes c_r (D,) with y^_r = scale * c_r (scale (D,) per dimension, from
the rows the axes were estimated from, with room to spare), plus two float32: b_r = ||y^_r||^2 and
rho_r >= ||y(x_r) - y^_r||, the row's own distance to its code (clipped rows, appended later beyond the scale,
have a large rho_r: they stay correct, only less pruned). rho_r also covers x -> x32 (the codes are made from
the float32 rows: ||sqrt(wd) (x - x32)|| <= u / (1 - u) ||sqrt(wd) x32||) and the float64 rounding of y.

For a query, with v = -2 scale * y(q) in float32 and Aq = ||y(q)||^2, the compiled pass (:mod:`._code_kernel`)
forms a_r = Aq + b_r + v . c_r, which approximates ||y(q) - y^_r||^2 within E_r = kappa (Aq + b_r) + ABS_MARGIN
(v's rounding and the D float32 products and sums err by <= (D + 1) u sum |v_d c_d| <= (D + 1) u (Aq + b_r) by
Cauchy-Schwarz, b_r's rounding by u b_r: all inside kappa = (4 D + 32) u). By the triangle inequality,
sqrt(d(q, x_r)) is within rho_r + rq of ||y(q) - y^_r|| (rq: the float64 rounding of y(q)), so

    L_r = max(sqrt(max(a_r - E_r, 0)) - rho_r - rq, 0)^2 <= d(q, x_r) <= (sqrt(a_r + E_r) + rho_r + rq)^2 = U_r,

both widened by 1e-12 relative, which covers the float64 arithmetic here, sqrt(wd)^2 against wd, and the reference
:func:`~service.neighbors.bounds.exact_distances`' own rounding (relative to d, (D + 4) 2^-53). Then as the float32
pass: tau0 = the kk-th smallest U over every SAMPLE_STRIDE-th live row; one pass keeps the rows with L <= tau0
(every row with d <= d_kk, the true top kk and its ties); tau1 = the kk-th smallest U among them, keep L <= tau1.
The caller narrows the rest by their float32 rows and ranks their float64 rows (:mod:`service.neighbors.passes`).
"""

from __future__ import annotations

import os
import threading

import numpy as np

from service.neighbors.bounds import ABS_MARGIN, U32, kappa

CODE_MAX = 127  # int8 codes in [-127, 127]
CODE_ROOM = 1.25  # the scale leaves this much room beyond the sampled rows' largest |y_d|
CODE_WIDEN = 1e-12  # relative widening of L and U (see the module docstring)


def code_scale(Y: np.ndarray) -> np.ndarray:
    """The per-dimension scale (D,) of sampled rows Y (s, D) in y coordinates: their largest |y_d| with room to
    spare maps to CODE_MAX (a dimension with no spread, e.g. a zero weight, gets scale 1: its codes are 0)."""
    top = np.abs(Y).max(axis=0, initial=0.0) * CODE_ROOM
    return np.where(top > 0, top / CODE_MAX, 1.0)


def quantise(X: np.ndarray, Y: np.ndarray, sw: np.ndarray, scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Codes (r, D) int8 and (b, rho) (r, 2) float32 of float32 rows X (r, D) (as float64) with y coordinates
    Y (r, D): b = ||scale c||^2 (nearest float32; E covers it), rho rounded up (see the module docstring). Any
    integer code would do (rho is measured, not assumed), so the codes are rounded from Y times 1 / scale."""
    ones = np.ones(Y.shape[1])
    C = np.rint(Y * (1.0 / scale))
    np.clip(C, -CODE_MAX, CODE_MAX, out=C)
    codes = C.astype(np.int8)
    C *= scale  # y^ = scale c
    info = np.empty((X.shape[0], 2), dtype=np.float32)
    info[:, 0] = np.square(C) @ ones
    np.subtract(Y, C, out=C)
    resid = np.sqrt(np.square(C, out=C) @ ones) * (1 + 2.0**-40)
    norm_w = np.sqrt(np.square(X) @ np.square(sw))  # ||sqrt(wd) x32||
    # x -> x32, the float64 rounding of Y = (x - mu) sw (<= 2^-51 (|x| + |mu|) sw per element, loosely), subnormals
    rho = resid + (U32 / (1 - U32)) * norm_w * (1 + 2.0**-40) + 2.0**-48 * (norm_w + np.sqrt(np.square(Y) @ ones))
    rho += 2.0**-149 * float(np.sqrt(np.square(sw).sum()))
    info[:, 1] = np.nextafter(rho.astype(np.float32), np.float32(np.inf))
    return codes, info


_kernel = None  # the compiled module once loaded in this process
_loading = threading.Lock()
_loader: tuple[int, threading.Thread] | None = None  # (pid, thread): a fork's child loads its own


def kernel(wait: bool = False):
    """The compiled passes (:mod:`._code_kernel`), or None while a background thread is still loading them (the
    first time in a process: importing numba and loading or compiling the kernels takes 0.5 s to seconds, which
    no request waits for: until then the full float32 pass answers). ``wait``: block until loaded (tests)."""
    global _loader
    if _kernel is not None:
        return _kernel
    with _loading:
        if _loader is None or _loader[0] != os.getpid():
            _loader = (os.getpid(), threading.Thread(target=_load, daemon=True, name="neighbors-codes-load"))
            _loader[1].start()
        thread = _loader[1]
    if wait:
        thread.join()
    return _kernel


def _load() -> None:
    """Import the kernels and run each once on arrays of the types a pass gives them (writable, C-contiguous, as
    the mapped files' views), so that their machine code is loaded (or compiled) here, not in a request."""
    global _kernel
    from service.neighbors import _code_kernel as k

    codes, info, v = np.zeros((1, 8), dtype=np.int8), np.zeros((1, 2), dtype=np.float32), np.zeros(8, np.float32)
    k.code_scan(codes, info, np.ones(1, dtype=np.uint8), v, 0.0, 0.0, 0.0, 0.0, 0.0, 0, 1, np.empty(1, np.int64))
    k.code_bounds(codes, info, np.zeros(1, dtype=np.int64), v, 0.0, 0.0, 0.0, 0.0, np.empty(1), np.empty(1))
    _kernel = k


class CodedQuery:
    """One query's operands for the compiled passes over a projection's codes (q float64 (D,))."""

    def __init__(self, mu: np.ndarray, sw: np.ndarray, scale: np.ndarray, q: np.ndarray):
        yq = (q - mu) * sw
        self.Aq = float(np.square(yq).sum())
        self.v = (-2.0 * scale * yq).astype(np.float32)
        self.kap = kappa(q.shape[0])
        self.margin = ABS_MARGIN
        self.rq = 2.0**-48 * (float(np.sqrt(np.square(q * sw).sum())) + float(np.sqrt(np.square(mu * sw).sum())))

    def bounds(self, codes: np.ndarray, info: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """L and U (float64 (r,)) of ``rows`` (widened; :func:`kernel` loaded)."""
        low, up = np.empty(rows.size), np.empty(rows.size)
        _kernel.code_bounds(codes, info, rows, self.v, self.Aq, self.kap, self.margin, self.rq, low, up)
        return low * (1 - CODE_WIDEN), up * (1 + CODE_WIDEN)

    def scan(self, codes: np.ndarray, info: np.ndarray, alive: np.ndarray, tau: float, start: int, stop: int,
             limit: int) -> np.ndarray | None:
        """Rows of [start, stop) (ascending, live) with L <= tau; None when more than ``limit``."""
        st = float(np.sqrt(tau * (1 + 4 * CODE_WIDEN))) * (1 + CODE_WIDEN) if np.isfinite(tau) else np.inf
        out = np.empty(limit, dtype=np.int64)
        count = _kernel.code_scan(codes, info, alive, self.v, self.Aq, self.kap, self.margin, st, self.rq, start,
                                  stop, out)
        return out[:count] if count <= limit else None


def kth(values: np.ndarray, kk: int) -> float:
    """The kk-th smallest of ``values`` (+inf when there are fewer)."""
    return float(np.partition(values, kk - 1)[kk - 1]) if values.size >= kk else np.inf
