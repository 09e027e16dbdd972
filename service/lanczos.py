"""Unrestarted Lanczos with full reorthogonalisation, the core of :mod:`service.spectrum`'s shift-invert solver.

Why a compiled step: at K_max = 150 on a FAUST-5k mesh the basis grows to ~270 rows of 5,000 doubles (11 MB, past
this machine's 8 MiB L3), and the reorthogonalisation w -= V^T (V w) done as two BLAS GEMVs reads the whole basis
twice per step; it was about half of a solve. :func:`service._lanczos_kernel.lanczos_step` (numba) reads each
group of 4 basis rows once for both products (their 4 dot products with w in one sweep, then w -= their
combination while the rows are still in L2) and does the step's other vector work (zero-mode projection,
three-term recurrence, norms) in the same call. Within a group this is classical Gram-Schmidt, across groups
modified Gram-Schmidt (at least as stable as the one classical pass it replaces). ``GRAM_SCHMIDT`` selects it
("compiled") or the two-GEMV step ("blas", kept for the benchmark bench/eigensolver.py); the Krylov recurrence
is the same, so both give the same eigenpairs to rounding. Measurements, and what was tried and not kept (block
Lanczos): bench/README.md, section 1.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg as la

LANCZOS_TOL = 1e-8
# Stopping test on the certificate's own quantity: every Ritz pair's ||A psi - lambda psi|| / lambda_K (exact from the
# Lanczos relation, see full_lanczos) at most this, 100x inside service.spectrum.RESIDUAL_BOUND.
LANCZOS_RESIDUAL = 1e-8
# "blas": the two-GEMV step (the default: the compiled one took 0.83x its CPU on FAUST-5k, K = 150, 1 and 2
# processes, under the 1.3x speed-up asked to switch; bench/README.md section 1); "compiled": the numba step.
GRAM_SCHMIDT = "blas"


def _blas_step(basis, j, w, null, beta_prev):
    """:func:`service._lanczos_kernel.lanczos_step` with two GEMVs per Gram-Schmidt pass, ``null`` (n, c): the
    previous implementation, operation for operation."""
    w -= null @ (w @ null)
    if j:
        w -= beta_prev * basis[j - 1]
    alpha = basis[j] @ w
    w -= alpha * basis[j]
    before = math.sqrt(w @ w)
    for _ in range(2):
        w -= (basis[: j + 1] @ w) @ basis[: j + 1]
        beta = math.sqrt(w @ w)
        if beta > 0.5 * before:  # little cancellation: one pass reached rounding level
            break
        before = beta
    return alpha, beta


def full_lanczos(
    apply, k: int, null: np.ndarray, v0: np.ndarray, max_steps: int, *, absolute: bool = False, residual=None
) -> tuple[np.ndarray, np.ndarray] | None:
    """The k eigenpairs of largest theta (largest |theta| if ``absolute``) of the symmetric x -> apply(x) on the
    complement of ``null`` (n, c), by Lanczos without restarts and with full reorthogonalisation.

    One Gram-Schmidt pass against all previous vectors per step (a second only on heavy cancellation, never seen)
    keeps the basis orthonormal to ~1e-15, so the Ritz vectors need no further orthogonalisation (without it the
    basis loses orthogonality within a few steps; partial reorthogonalisation was measured and not kept:
    bench/README.md, section 5). Against ARPACK this drops the implicit restarts and the Ritz vectors come from one
    GEMM. Converged when every wanted Ritz pair has residual |beta_m s_mi| <= LANCZOS_TOL |theta_i| (ARPACK's
    criterion) and, when ``residual`` = (s, x -> (A - s) x) is given (apply = (A - s)^-1), the eigenpair
    lambda_i = s + 1 / theta_i of A has ||A psi_i - lambda_i psi_i|| <= LANCZOS_RESIDUAL max_i |lambda_i|: from
    apply(psi_i) = theta_i psi_i + beta_m s_mi v_{m+1}, that norm is exactly |beta_m s_mi| ||(A - s) v_{m+1}|| /
    |theta_i| (one product with A per check). Returns (theta (k,), psi (n, k)), or None when ``max_steps``
    (memory: max_steps x n doubles, touched only as used) is reached or the space is invariant.
    """
    n = v0.size
    max_steps = min(max_steps, n - null.shape[1])
    if max_steps <= k:
        return None
    if GRAM_SCHMIDT == "compiled":
        from service._lanczos_kernel import lanczos_step  # numba: compiled or loaded from its cache on first use

        null_rows = np.ascontiguousarray(null.T)  # (c, n)
        step = lambda basis, j, w, beta_prev: lanczos_step(basis, j, w, null_rows, beta_prev)  # noqa: E731
    else:
        step = lambda basis, j, w, beta_prev: _blas_step(basis, j, w, null, beta_prev)  # noqa: E731
    basis = np.empty((max_steps + 1, n))  # rows are the Lanczos vectors (contiguous for the sweeps)
    alpha, beta = np.empty(max_steps), np.empty(max_steps)
    v = v0 - null @ (v0 @ null)
    basis[0] = v / np.linalg.norm(v)
    # Convergence takes ~1.8-2 k steps with the interior shift (~2.4 k below the spectrum), the last pairs about one
    # per 1.5 steps; a check (tridiagonal eigh) costs about two late steps, so the first comes at 1.75 k and the next
    # after 1.5 steps per pair still unconverged (3 .. ``every`` steps).
    check, every = min(max_steps, -(-7 * k // 4)), max(5, k // 10)
    for j in range(max_steps):
        w = np.ascontiguousarray(apply(basis[j]), dtype=np.float64)
        alpha[j], beta[j] = step(basis, j, w, beta[j - 1] if j else 0.0)
        invariant = beta[j] <= 1e-13 * np.abs(alpha[: j + 1]).max()
        if j + 1 >= check or invariant:
            found, unconverged = _ritz_check(alpha[: j + 1], beta[: j + 1], basis, w, k, absolute, residual,
                                             invariant)
            if found is not None or invariant:
                return found
            check = j + 1 + min(every, max(3, -(-3 * unconverged // 2)))
        basis[j + 1] = w / beta[j]
    return None


def _ritz_check(alpha, beta, basis, w, k, absolute, residual, invariant):
    """Rayleigh-Ritz on the tridiagonal (alpha (m,), beta[:m-1]) with the next residual w (n,) of norm beta[m-1]:
    ((theta (k,), psi (n, k)), 0) when every wanted pair passes :func:`full_lanczos`'s tests, else (None, the number
    of wanted pairs not yet converged)."""
    m = alpha.size
    theta, s = la.eigh_tridiagonal(alpha, beta[: m - 1])
    top = np.argsort(np.abs(theta) if absolute else theta)[::-1][:k]
    ritz = np.abs(beta[m - 1] * s[-1, top])
    converged = ritz <= LANCZOS_TOL * np.abs(theta[top])
    if residual is not None and not invariant:
        shift, shifted = residual
        next_residual = shifted(w / beta[m - 1])
        amplification = math.sqrt(next_residual @ next_residual)
        converged &= ritz * amplification <= (LANCZOS_RESIDUAL * np.abs(shift + 1.0 / theta[top]).max()
                                              * np.abs(theta[top]))
    if top.size == k and np.all(converged):
        return (theta[top], (s[:, top].T @ basis[:m]).T), 0
    return None, int(k - converged.sum())
