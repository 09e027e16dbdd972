"""SI-HKS numerics (Bronstein and Kokkinos, CVPR 2010): the heat kernel with its constant mode, log, difference
in log-time, DFT magnitude; a direct reference and the fast path the workers use (same values to ~1e-12).

The heat kernel diagonal is the published one, the sum over EVERY eigenpair including the constant mode:

    h(x, t) = phi_0(x)^2 + sum_{k=1..K} exp(-lambda_k t) phi_k(x)^2,   phi_0(x)^2 = 1 / area(C(x))

(phi_0 is the M-normalised constant of the connected component C(x) of x; one per component). h > 0 at every t,
and log h tends to log phi_0^2 at large t, so the difference in tau ends at 0 by itself: no floor, and a
vertex that no kept mode reaches (a small separate component) has a constant h and the SI-HKS 0 instead of 0/0.
Scaling a shape by beta multiplies every phi^2 (phi_0^2 included) by beta^-2 and divides the eigenvalues by
beta^2: a constant in log h and a shift in tau, removed by the difference and the DFT magnitude as before.

Grid: t_j = alpha^tau_j / lambda_1 (``anchor="lambda1"``) or alpha^tau_j (``"absolute"``, the paper's), tau_j =
tau_min + j step. Per vertex, x_j = log(h(x, t_j) / phi_0(x)^2) = log1p(r_j), r_j = sum_k exp(-lambda_k t_j)
phi_k^2 / phi_0^2; the kept output is |sum_j x_j D_j| at frequencies 0..T-1 with D the DFT of the forward
difference (:func:`difference_dft`). The fast path (:func:`sihks_sets`) evaluates the same sum in three parts:

- the tail, where r_j < ``TAIL_R`` (1e-17) at every vertex (bounded by exp(-lambda_1 t_j) max_x sum_k phi_k^2 /
  phi_0^2): x_j = r_j to within 1e-34, and its contribution is below 1e-15: dropped;
- the head, where lambda_K t_j <= ``HEAD_LAMBDA_T`` (0.3): log h is the cumulant series of the weights
  p_k = phi_k^2 / h(x, 0) over the eigenvalues, log h(t) = log h(0) + sum_r kappa_r (-t)^r / r!, truncated at
  ``HEAD_ORDER`` (12) terms (remainder ~ (lambda_K t / pi)^13: < 1e-13), so the whole head is one (n, R) @ (R, 2T)
  product of the per-vertex cumulants instead of a log per vertex and sample;
- the middle, computed directly (one product and one log1p per vertex and sample).

On FAUST-5k at K = 150 the head and the tail hold ~220 and ~170 of the 641 samples; the middle's log is
log(1 + r) (absolute error <= 1.2e-16 per sample; cheaper than log1p). The fast path and the direct definition
(:func:`sihks_direct`) agree to ~1e-15; what it costs is in bench/README.md (item 9).
"""

from __future__ import annotations

import functools
import math

import numpy as np
from scipy.special import comb, factorial

TAIL_R = 1e-17
HEAD_LAMBDA_T = 0.3
HEAD_ORDER = 12


def tau_grid(tau_min: float, tau_max: float, step: float) -> np.ndarray:
    """(L,) ``tau_min + j * step`` up to ``tau_max``."""
    n = int(round((tau_max - tau_min) / step)) + 1
    if n < 3:
        raise ValueError("the SI-HKS tau grid needs at least 3 samples")
    return tau_min + step * np.arange(n)


@functools.lru_cache(maxsize=16)
def difference_dft(L: int, T: int) -> np.ndarray:
    """(L, 2T) real matrix D with x @ D = [Re, Im] of DFT_N(diff(x))[:T], N = L - 1 (numpy.fft's convention).

    Linear in x: only the T kept frequencies are formed. Its rows sum to zero (the difference of a constant)."""
    N = L - 1
    W = np.exp(-2j * np.pi * np.outer(np.arange(N), np.arange(T)) / N)  # (N, T)
    M = np.zeros((L, T), dtype=np.complex128)
    M[1:] += W  # sum_n x_{n+1} W_n
    M[:-1] -= W  # - sum_n x_n W_n
    out = np.concatenate([M.real, M.imag], axis=1)
    out.setflags(write=False)
    return out


def sihks_direct(lam: np.ndarray, phi2: np.ndarray, zero: np.ndarray, t: np.ndarray, T: int) -> np.ndarray:
    """Reference SI-HKS (n, T) at every sample: ``lam`` (K,) > 0, ``phi2`` (n, K) squared M-orthonormal
    eigenvectors, ``zero`` (n,) phi_0^2 > 0, ``t`` (L,) ascending times."""
    ratio = (phi2 / zero[:, None]) @ np.exp(-np.outer(lam, t))  # (n, L) r_j
    parts = np.log1p(ratio) @ difference_dft(t.size, T)
    return np.hypot(parts[:, :T], parts[:, T:])


def sample_split(lam_max: np.ndarray, phi2: np.ndarray, zero: np.ndarray, t: np.ndarray) -> tuple[int, int]:
    """(head, stop): samples [0, head) take the cumulant series (lambda_K t <= HEAD_LAMBDA_T at the largest K),
    [head, stop) are computed directly, [stop, L) are the tail (r < TAIL_R at every vertex, see the module)."""
    head = int(np.searchsorted(lam_max[-1] * t, HEAD_LAMBDA_T, side="right"))
    reach = float((phi2.sum(axis=1) / zero).max())  # r_j <= exp(-lambda_1 t_j) * reach
    with np.errstate(divide="ignore"):
        limit = (math.log(reach) - math.log(TAIL_R)) / lam_max[0] if reach > 0 else 0.0
    stop = int(np.searchsorted(t, limit, side="right"))
    stop = min(t.size, max(stop, head))
    return head, stop


@functools.lru_cache(maxsize=16)
def _cumulant_rows(t_head: tuple[float, ...], scale: float, L: int, T: int) -> np.ndarray:
    """(R, 2T): row r-1 = sum_j (-scale t_j)^r / r! D_j over the head samples (r = 1..HEAD_ORDER)."""
    u = -scale * np.asarray(t_head)
    r = np.arange(1, HEAD_ORDER + 1)
    powers = u[None, :] ** r[:, None] / factorial(r)[:, None]  # (R, H)
    return powers @ difference_dft(L, T)[: len(t_head)]


def cumulants(moments: np.ndarray) -> np.ndarray:
    """(n, R) cumulants kappa_1..kappa_R from raw moments mu_1..mu_R (n, R) of per-vertex distributions:
    kappa_r = mu_r - sum_{m=1}^{r-1} C(r-1, m-1) kappa_m mu_{r-m}."""
    kappa = np.empty_like(moments)
    for r in range(1, moments.shape[1] + 1):
        acc = moments[:, r - 1].copy()
        for m in range(1, r):
            acc -= comb(r - 1, m - 1) * kappa[:, m - 1] * moments[:, r - m - 1]
        kappa[:, r - 1] = acc
    return kappa


class SihksAccumulator:
    """SI-HKS of increasing K from one spectrum: ``add(K)`` takes eigenpairs up to K (a prefix of the largest
    K's), ``value()`` is the (n, T) SI-HKS of the pairs added so far (the fast path of the module docstring).

    ``lam`` (K_max,), ``phi2`` (n, K_max) Fortran-ordered squared eigenvectors, ``zero`` (n,) phi_0^2, ``t`` (L,).
    """

    def __init__(self, lam: np.ndarray, phi2: np.ndarray, zero: np.ndarray, t: np.ndarray, T: int):
        from scipy.linalg.blas import dgemm

        self._dgemm = dgemm
        self.lam, self.zero, self.t, self.T = lam, zero, t, T
        self.weights = phi2 / zero[:, None]  # r = weights @ kernel; Fortran order is kept by the division
        self.head, self.stop = sample_split(lam, phi2, zero, t)
        self.scale = float(lam[-1])  # moments of lambda / lambda_K_max in [0, 1]: no overflow, no cancellation
        self.kernel = np.exp(-np.outer(lam, t[self.head:self.stop]))  # (K_max, middle)
        powers = (lam / self.scale)[:, None] ** np.arange(HEAD_ORDER + 1)[None, :]  # (K_max, R + 1)
        self.powers = powers
        n = phi2.shape[0]
        self.ratio = np.zeros((n, self.stop - self.head))  # r at the middle samples
        self._buffer = np.empty_like(self.ratio)
        self.moments = np.zeros((n, HEAD_ORDER + 1))  # sum_k w_k (lambda_k / scale)^r, r = 0..R (w = phi^2/phi_0^2)
        self.done = 0

    def add(self, K: int) -> None:
        block = self.weights[:, self.done:K]
        if block.shape[1]:
            # C = A B + C on the transpose, which is Fortran-ordered: accumulated in place by BLAS
            self.ratio = self._dgemm(1.0, self.kernel[self.done:K].T, block, trans_b=1, beta=1.0,
                                     c=self.ratio.T, overwrite_c=1).T
            self.moments += block @ self.powers[self.done:K]
        self.done = K

    def value(self) -> np.ndarray:
        L, T = self.t.size, self.T
        dft = difference_dft(L, T)
        # log(1 + r) rather than log1p(r): 2.5x faster, and its absolute error (<= 1.2e-16 per sample) is what
        # matters in a linear combination of the samples with O(1) weights
        x = np.add(self.ratio, 1.0, out=self._buffer)
        parts = np.log(x, out=x) @ dft[self.head:self.stop]
        if self.head:
            # p_0 = phi_0^2 / h(0) at lambda = 0, p_k = phi_k^2 / h(0): mu_r = sum_k w_k s_k^r / (1 + sum_k w_k)
            # x_j = log(h(0) / phi_0^2) + sum_r kappa_r (-t_j)^r / r! over the head samples
            moments = self.moments[:, 1:] / (1.0 + self.moments[:, :1])
            rows = _cumulant_rows(tuple(self.t[:self.head].tolist()), self.scale, L, T)
            parts += cumulants(moments) @ rows
            parts += np.log1p(self.moments[:, :1]) * dft[:self.head].sum(axis=0)
        return np.hypot(parts[:, :T], parts[:, T:])
