"""Spectral descriptor families: HKS, WKS (the paper's), SI-HKS and ShapeDNA, and their global descriptors.

Defaults follow the paper to the letter (see ``/work/shared/paper``):

- HKS(x, t) = sum_k exp(-lambda_k t) phi_k(x)^2 at T times ``geomspace(c / lambda_K, c / lambda_1, T)``,
  c = 4 pi^2 (the paper, ``hks_c="4pi2"``) or 4 ln 10 (Sun et al., ``hks_c="4ln10"``).
- WKS(x, e) = C_e^-1 sum_k exp(-(e - log lambda_k)^2 / (2 sigma^2)) phi_k(x)^2 at T energies
  ``linspace(log lambda_1, log lambda_K, T)``, sigma = 7 (e_max - e_min) / T, C_e the sum of the Gaussians
  (``wks_sigma="paper"``). ``wks_sigma="pyfm"`` is pyFM's variant: same sigma, then the energy range is shrunk
  by 2 sigma at each end.
- Global descriptor: [vertex mean over scales 0..T-1, vertex max over scales 0..T-1] / L2 norm, shape (2T,):
  scale i owns dimensions i and T + i.
- SI-HKS (Bronstein and Kokkinos, CVPR 2010): the HKS sampled at t = alpha^tau / lambda_1, alpha = 2, tau on
  the grid ``SIHKS_TAU_MIN + j / 16`` up to ``SIHKS_TAU_MAX`` (-24 to 16: 641 samples, lambda_1 t from 6e-8 to
  65536), log, forward difference in tau, magnitude of the DFT along tau, the T lowest frequencies kept (default
  ``SIHKS_T`` = 16) as the scales; pooled and unit-normalised like HKS, shape (2T,). Scaling a shape by beta
  divides its eigenvalues by beta^2 (a shift of tau by 2 log_alpha beta) and its phi^2 by beta^2 (a constant in
  log): the difference removes the constant, the DFT magnitude the shift. Named deviation (``anchor="lambda1"``,
  the default): the grid starts at a fixed multiple of 1 / lambda_1, like this module's HKS times start from the
  spectrum, so the whole signal stays inside the window for meshes in any unit (a shape scaled by 10^-6 or 10^6
  gives the same descriptor, as every stored descriptor must); the DFT magnitude still absorbs local changes of
  scale that move only part of the signal. ``anchor="absolute"`` is the paper's fixed grid t = alpha^tau, valid
  while the signal fits in it: lambda_1 > 745 / 2^16 ~ 0.011 (mesh area below ~10^3 square units); scaling by 0.5
  or 2 then changes the descriptor by < 1e-3 (tests/test_families.py). At large t the log-HKS falls like
  log phi_1^2 - lambda_1 t: its difference follows the shape-wide ramp -lambda_1 t (alpha^(1/16) - 1) until the
  log, taken relative to its value at the first sample (a per-vertex constant, which the difference removes),
  reaches ``SIHKS_LOG_FLOOR`` = -700 (just above float64 exp underflow at ~ -745), where the signal ends inside
  the grid (lambda_1 t ~ 700); the floor is explicit so that it sits at the same place for a shape in any unit.
  Named option
  ``decay="lambda1"``: the HKS times exp(lambda_1 t) before the log, which tends to the constant log phi_1^2 at
  large t without relying on underflow; as scale invariant, but it retrieves far worse once pooled (the vertex
  maximum is then dominated by vertices near the nodal set of phi_1, where log phi_1^2 is very negative;
  bench/README.md item 8).
- ShapeDNA (Reuter et al. 2006): the K positive eigenvalues times the surface area (sum of the lumped mass),
  each divided by its 1-based index (LaPy's ``normalize_ev`` + ``reweight_ev``), shape (K,), not normalised;
  global only. Its T scales (default ``SHAPEDNA_T`` = 20) are bands of consecutive eigenvalues.

Every family's dimension-to-scale map is :func:`scale_map`.

Every descriptor of a shape is a linear map of ``phi**2`` (n, K): per-vertex descriptors are ``phi**2 @ F``
with a filter matrix F (K, T) that depends only on the eigenvalues, which is what makes one spectrum at K_max
serve the whole sensitivity grid cheaply.

Spectrum objects are duck-typed: anything with ``eigenvalues`` (K,) ascending positive and ``eigenvectors``
(n, K) M-orthonormal (``service.spectrum.Spectrum``).
"""

from __future__ import annotations

import functools
import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.linalg.blas import dgemm

KINDS = ("HKS", "WKS")  # the paper's families: the sensitivity grid and HKS+WKS are computed for these
FAMILIES = ("HKS", "WKS", "SIHKS", "ShapeDNA")  # every built-in family (stored by the workers)
_FAMILY_BY_UPPER = {f.upper(): f for f in FAMILIES}
# SI-HKS grid: t = alpha^tau, tau = SIHKS_TAU_MIN + j * SIHKS_TAU_STEP, j = 0 .. (max - min) / step
SIHKS_ALPHA = 2.0
SIHKS_TAU_STEP = 1.0 / 16.0
SIHKS_TAU_MIN, SIHKS_TAU_MAX = -24.0, 16.0
SIHKS_DECAY_RULES = ("none", "lambda1")  # "none": the paper's log-HKS; "lambda1": times exp(lambda_1 t)
SIHKS_DECAY = "none"
SIHKS_ANCHORS = ("lambda1", "absolute")  # "lambda1": t = alpha^tau / lambda_1; "absolute": the paper's t = alpha^tau
SIHKS_ANCHOR = "lambda1"
SIHKS_LOG_FLOOR = -700.0  # log h - log h(first sample) is floored here (float64 exp underflows near -745)
SIHKS_T = 16  # frequencies kept (scales) of the stored SI-HKS
SHAPEDNA_T = 20  # eigenvalue bands (scales) of the stored ShapeDNA


def stored_T(kind: str, K: int) -> int | None:
    """The number of scales the workers store a beyond-the-paper family with, whatever an analysis' or request's
    T: SIHKS ``SIHKS_T``, ShapeDNA ``min(SHAPEDNA_T, K)``; None for HKS and WKS (their T is a parameter) and any
    other name. ``kind`` is case-insensitive."""
    kind = kind.upper()
    return SIHKS_T if kind == "SIHKS" else min(SHAPEDNA_T, K) if kind == "SHAPEDNA" else None
# Names of the HKS time-range constant c in t in [c / lambda_K, c / lambda_1].
HKS_CONSTANTS: dict[str, float] = {"4pi2": 4.0 * math.pi**2, "4ln10": 4.0 * math.log(10.0)}
WKS_SIGMA_RULES = ("paper", "pyfm")
# The paper's sensitivity study (Table 1): every (K, T) pair, computed from one spectrum at K = 150.
SENSITIVITY_GRID: list[tuple[int, int]] = [(K, T) for K in (50, 100, 150) for T in (16, 32, 64)]

_KEY_RE = re.compile(r"^(HKS|WKS)/K(\d+)/T(\d+)/(c|sigma)=([A-Za-z0-9_]+)$")
_PLAIN_KEY_RE = re.compile(r"^(SIHKS|ShapeDNA)/K(\d+)/T(\d+)$")


def _check_int(name: str, value: Any, minimum: int) -> int:
    # bool is an int subclass: K=True must not pass as K=1.
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


@dataclass(frozen=True)
class DescriptorParams:
    """One descriptor configuration: kind, number of eigenpairs K, number of scales T and the range options.

    ``kind`` is one of :data:`FAMILIES` (case-insensitive). For SIHKS, T is the number of DFT frequencies kept;
    for ShapeDNA the number of eigenvalue bands (T <= K). The option that does not apply to ``kind`` is reset
    to its default (a WKS does not depend on ``hks_c``; SIHKS and ShapeDNA on neither), so equal descriptors
    compare and hash equal and :attr:`key` round-trips through :meth:`from_key`.
    """

    kind: str
    K: int = 100
    T: int = 32
    hks_c: str = "4pi2"
    wks_sigma: str = "paper"

    def __post_init__(self) -> None:
        kind = _FAMILY_BY_UPPER.get(self.kind.upper()) if isinstance(self.kind, str) else None
        if kind is None:
            raise ValueError(f"descriptor kind must be one of {', '.join(FAMILIES)}, got {self.kind!r}")
        # K >= 2: WKS needs a non-empty energy range [log lambda_1, log lambda_K]; T >= 2: a grid, not a point.
        K = _check_int("K (number of eigenpairs)", self.K, 2)
        T = _check_int("T (number of scales)", self.T, 2)
        if self.hks_c not in HKS_CONSTANTS:
            raise ValueError(f"hks_c must be one of {', '.join(HKS_CONSTANTS)}, got {self.hks_c!r}")
        if self.wks_sigma not in WKS_SIGMA_RULES:
            raise ValueError(f"wks_sigma must be one of {', '.join(WKS_SIGMA_RULES)}, got {self.wks_sigma!r}")
        if kind == "ShapeDNA" and T > K:
            raise ValueError(f"ShapeDNA has K = {K} eigenvalues: at most {K} bands (T), got T = {T}")
        if kind == "SIHKS" and T > _sihks_n_freq():
            raise ValueError(f"SI-HKS has {_sihks_n_freq()} frequencies on its grid: T <= {_sihks_n_freq()}")
        object.__setattr__(self, "kind", kind)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "T", T)
        if kind != "WKS":
            object.__setattr__(self, "wks_sigma", "paper")
        if kind != "HKS":
            object.__setattr__(self, "hks_c", "4pi2")

    @property
    def key(self) -> str:
        """Stable string: ``HKS/K100/T32/c=4pi2``, ``WKS/K100/T32/sigma=paper``, ``SIHKS/K100/T16``,
        ``ShapeDNA/K100/T20``."""
        if self.kind in ("SIHKS", "ShapeDNA"):
            return f"{self.kind}/K{self.K}/T{self.T}"
        option = f"c={self.hks_c}" if self.kind == "HKS" else f"sigma={self.wks_sigma}"
        return f"{self.kind}/K{self.K}/T{self.T}/{option}"

    @property
    def n_dims(self) -> int:
        """D, the length of the global descriptor: 2T (pooled families) or K (ShapeDNA)."""
        return self.K if self.kind == "ShapeDNA" else 2 * self.T

    @classmethod
    def from_key(cls, key: str) -> DescriptorParams:
        """Inverse of :attr:`key`; ValueError for anything else."""
        plain = _PLAIN_KEY_RE.match(key) if isinstance(key, str) else None
        if plain is not None:
            kind, K, T = plain.groups()
            return cls(kind, int(K), int(T))
        match = _KEY_RE.match(key) if isinstance(key, str) else None
        if match is None:
            raise ValueError(
                f"not a descriptor key: {key!r} (expected e.g. 'HKS/K100/T32/c=4pi2', 'WKS/K100/T32/sigma=paper', "
                "'SIHKS/K100/T16' or 'ShapeDNA/K100/T20')"
            )
        kind, K, T, option, value = match.groups()
        if (kind == "HKS") != (option == "c"):
            raise ValueError(f"descriptor key {key!r}: HKS takes 'c=', WKS takes 'sigma='")
        extra = {"hks_c": value} if kind == "HKS" else {"wks_sigma": value}
        return cls(kind, int(K), int(T), **extra)


# ---------------------------------------------------------------------------------------------------------------
# Input checks


def _check_evals(evals: Any) -> np.ndarray:
    lam = np.asarray(evals, dtype=np.float64)
    if lam.ndim != 1 or lam.size < 2:
        raise ValueError(f"eigenvalues must be a 1-D array of at least 2 values, got shape {lam.shape}")
    if not np.all(np.isfinite(lam)) or np.any(lam <= 0):
        raise ValueError("eigenvalues must be finite and strictly positive (drop the constant mode first)")
    if np.any(np.diff(lam) < 0):
        raise ValueError("eigenvalues must be sorted ascending")
    return lam


def _check_pairs(evals: Any, evecs: Any) -> tuple[np.ndarray, np.ndarray]:
    lam = _check_evals(evals)
    phi = np.asarray(evecs, dtype=np.float64)
    if phi.ndim != 2 or phi.shape[1] != lam.size:
        raise ValueError(f"eigenvectors must have shape (n, {lam.size}) to match the eigenvalues, got {phi.shape}")
    if not np.all(np.isfinite(phi)):
        raise ValueError("eigenvectors contain NaN or inf")
    return lam, phi


def _check_T(T: Any) -> int:
    return _check_int("T (number of scales)", T, 2)


def _hks_constant(c: str | float) -> float:
    if isinstance(c, str):
        if c not in HKS_CONSTANTS:
            raise ValueError(f"hks_c must be one of {', '.join(HKS_CONSTANTS)} or a positive number, got {c!r}")
        return HKS_CONSTANTS[c]
    value = float(c)
    if not math.isfinite(value) or value <= 0:
        raise ValueError(f"the HKS constant c must be positive, got {c!r}")
    return value


# ---------------------------------------------------------------------------------------------------------------
# Scale grids and filters (K, T): per-vertex descriptor = phi**2 @ filter


def hks_times(evals: Any, T: int, c: str | float = "4pi2") -> np.ndarray:
    """Diffusion times (T,), ``geomspace(c / lambda_K, c / lambda_1, T)`` (units: 1 / eigenvalue units)."""
    lam = _check_evals(evals)
    cc = _hks_constant(c)
    return np.geomspace(cc / lam[-1], cc / lam[0], _check_T(T))


def wks_energies(evals: Any, T: int, sigma_rule: str = "paper") -> tuple[np.ndarray, float]:
    """Energies (T,) in log-eigenvalue units and the Gaussian bandwidth sigma.

    ``"paper"``: ``linspace(log lambda_1, log lambda_K, T)``, sigma = 7 (e_max - e_min) / T.
    ``"pyfm"``: same sigma, range shrunk to [e_min + 2 sigma, e_max - 2 sigma]; for T <= 28 the shrunk range is
    inverted (2 sigma exceeds half the range) and the energies run downwards, as in pyFM.
    """
    lam = _check_evals(evals)
    T = _check_T(T)
    if sigma_rule not in WKS_SIGMA_RULES:
        raise ValueError(f"wks_sigma must be one of {', '.join(WKS_SIGMA_RULES)}, got {sigma_rule!r}")
    e_min, e_max = math.log(lam[0]), math.log(lam[-1])
    if e_max <= e_min:
        raise ValueError("WKS needs lambda_K > lambda_1 (the energy range is empty)")
    sigma = 7.0 * (e_max - e_min) / T
    if sigma_rule == "pyfm":
        e_min, e_max = e_min + 2.0 * sigma, e_max - 2.0 * sigma
    return np.linspace(e_min, e_max, T), sigma


def hks_filters(evals: Any, T: int, c: str | float = "4pi2") -> np.ndarray:
    """(K, T) heat filters exp(-lambda_k t_j)."""
    lam = _check_evals(evals)
    return np.exp(-np.outer(lam, hks_times(lam, T, c)))


def wks_filters(evals: Any, T: int, sigma_rule: str = "paper") -> np.ndarray:
    """(K, T) Gaussian band filters in log-eigenvalue, each column divided by its sum C_e (so it sums to 1)."""
    lam = _check_evals(evals)
    energies, sigma = wks_energies(lam, T, sigma_rule)
    g = np.exp(-((energies[None, :] - np.log(lam)[:, None]) ** 2) / (2.0 * sigma**2))
    # Every energy lies within a few sigma of some log-eigenvalue, so C_e > 0; normalising the filter column is
    # the same as dividing the descriptor by C_e.
    return g / g.sum(axis=0, keepdims=True)


# ---------------------------------------------------------------------------------------------------------------
# Per-vertex descriptors (n, T)


def hks(evals: Any, evecs: Any, T: int, c: str | float = "4pi2") -> np.ndarray:
    """Heat Kernel Signature (n, T) from eigenvalues (K,) and M-orthonormal eigenvectors (n, K)."""
    lam, phi = _check_pairs(evals, evecs)
    return np.square(phi) @ hks_filters(lam, T, c)


def wks(evals: Any, evecs: Any, T: int, sigma_rule: str = "paper") -> np.ndarray:
    """Wave Kernel Signature (n, T) from eigenvalues (K,) and M-orthonormal eigenvectors (n, K)."""
    lam, phi = _check_pairs(evals, evecs)
    return np.square(phi) @ wks_filters(lam, T, sigma_rule)


def sihks_taus(tau_min: float = SIHKS_TAU_MIN, tau_max: float = SIHKS_TAU_MAX,
               step: float = SIHKS_TAU_STEP) -> np.ndarray:
    """The SI-HKS grid of log-times tau (L,): ``tau_min + j * step`` up to ``tau_max`` (641 samples by default)."""
    n = int(round((tau_max - tau_min) / step)) + 1
    if n < 3:
        raise ValueError("the SI-HKS tau grid needs at least 3 samples")
    return tau_min + step * np.arange(n)


def _sihks_n_freq() -> int:
    # frequencies of the real DFT of the (L - 1) differences of the default grid
    return (sihks_taus().size - 1) // 2 + 1


def sihks(evals: Any, evecs: Any, T: int = SIHKS_T, *, alpha: float = SIHKS_ALPHA,
          tau_min: float = SIHKS_TAU_MIN, tau_max: float = SIHKS_TAU_MAX, step: float = SIHKS_TAU_STEP,
          decay: str = SIHKS_DECAY, anchor: str = SIHKS_ANCHOR) -> np.ndarray:
    """Scale-invariant HKS (n, T): |DFT_tau(d/dtau log HKS(x, alpha^tau))| at the T lowest frequencies.

    ``evals`` (K,) positive ascending, ``evecs`` (n, K) M-orthonormal. The grid and the ``decay`` option are in
    the module docstring. h (n, L) = phi^2 @ exp(-lambda t) (``decay="lambda1"``: exp(-(lambda - lambda_1) t),
    floored at the smallest normal float64 where it underflows); the forward difference of log h (n, L - 1) goes through
    the DFT along tau (numpy.fft's convention, only the T kept frequencies formed) and the magnitudes of frequencies
    0..T-1 are kept (frequency 0 = log h(end) - log h(start)). Dimensionless.
    """
    lam, phi = _check_pairs(evals, evecs)
    T = _check_T(T)
    if decay not in SIHKS_DECAY_RULES:
        raise ValueError(f"decay must be one of {', '.join(SIHKS_DECAY_RULES)}, got {decay!r}")
    if anchor not in SIHKS_ANCHORS:
        raise ValueError(f"anchor must be one of {', '.join(SIHKS_ANCHORS)}, got {anchor!r}")
    if not (alpha > 1.0 and math.isfinite(alpha)):
        raise ValueError(f"alpha must be a finite number > 1, got {alpha!r}")
    t = alpha ** sihks_taus(tau_min, tau_max, step) / (lam[0] if anchor == "lambda1" else 1.0)
    n_freq = (t.size - 1) // 2 + 1
    if T > n_freq:
        raise ValueError(f"the tau grid has {t.size} samples: at most {n_freq} frequencies, got T = {T}")
    phi2 = np.square(phi)
    start = phi2.sum(axis=1)  # (n,) h at t -> 0: the per-vertex level the log is taken relative to
    active = _sihks_unfloored(lam, t, decay)
    heat = (phi2 / start[:, None]) @ _sihks_kernel(lam, t[:active], decay)
    return _sihks_from_heat(heat, T, np.ones_like(start), t.size, out=heat)


def _sihks_kernel(lam: np.ndarray, t: np.ndarray, decay: str) -> np.ndarray:
    """(K, L) exp(-(lambda_k - lambda_1) t_j) (``decay="lambda1"``) or exp(-lambda_k t_j) (``"none"``)."""
    shifted = lam - lam[0] if decay == "lambda1" else lam
    return np.exp(-np.outer(shifted, t))


@functools.lru_cache(maxsize=16)
def _difference_dft(L: int, T: int) -> np.ndarray:
    """(L, 2T) real matrix M with x @ M = [Re, Im] of DFT_N(diff(x))[:T], N = L - 1 (numpy.fft's convention).

    The DFT of the forward difference is linear in x: only the T kept frequencies are formed (one product)
    instead of a full FFT of every vertex's N samples.
    """
    N = L - 1
    W = np.exp(-2j * np.pi * np.outer(np.arange(N), np.arange(T)) / N)  # (N, T)
    M = np.zeros((L, T), dtype=np.complex128)
    M[1:] += W  # sum_n x_{n+1} W_n
    M[:-1] -= W  # - sum_n x_n W_n
    out = np.concatenate([M.real, M.imag], axis=1)
    out.setflags(write=False)
    return out


def _sihks_unfloored(lam: np.ndarray, t: np.ndarray, decay: str) -> int:
    """How many leading samples of the ascending times ``t`` (L,) can have a log-HKS above the floor.

    With ``decay="none"`` every kernel entry exp(-lambda_k t) is <= exp(-lambda_1 t), so log(h / h(t -> 0)) <=
    -lambda_1 t: once lambda_1 t exceeds -SIHKS_LOG_FLOOR + 1 (a margin far above rounding) the signal is exactly
    the floor, and those samples need neither the product nor the log (105 of the 641 default samples when the
    grid is anchored at lambda_1). ``decay="lambda1"`` has no such bound: every sample is computed.
    """
    if decay != "none":
        return int(t.size)
    return max(1, int(np.searchsorted(lam[0] * t, 1.0 - SIHKS_LOG_FLOOR, side="right")))


def _sihks_from_heat(h: np.ndarray, T: int, start: np.ndarray, n_samples: int | None = None, *,
                     out: np.ndarray | None = None) -> np.ndarray:
    """(n, T) |DFT(diff(log h))| at frequencies 0..T-1 from the heat signal h, whose value at t -> 0 is
    ``start`` (n,): log(h / start) is floored at ``SIHKS_LOG_FLOOR`` (the end of the signal; see the module).

    ``h`` (n, A) holds the first A of the grid's ``n_samples`` (default A) samples; the others are at the floor
    (:func:`_sihks_unfloored`) and enter the DFT as one constant row sum. ``out`` (n, A): a buffer for log h
    (``h`` itself when the caller no longer needs it).
    """
    n_samples = h.shape[1] if n_samples is None else n_samples
    dft = _difference_dft(n_samples, T)
    active = h.shape[1]
    with np.errstate(divide="ignore"):  # h underflowing to 0 takes the floor
        log_h = np.log(h, out=out)
    log_h -= np.log(start)[:, None]
    np.maximum(log_h, SIHKS_LOG_FLOOR, out=log_h)
    parts = log_h @ dft[:active]
    if active < n_samples:
        parts += SIHKS_LOG_FLOOR * dft[active:].sum(axis=0)
    return np.hypot(parts[:, :T], parts[:, T:])


def surface_area(spectrum: Any) -> float:
    """Total surface area of a spectrum's mesh: the sum of its lumped mass (n,) (area units)."""
    mass = np.asarray(spectrum.mass, dtype=np.float64)
    area = float(mass.sum())
    if not (math.isfinite(area) and area > 0):
        raise ValueError("the spectrum's mass does not sum to a positive area")
    return area


def shapedna(evals: Any, area: float) -> np.ndarray:
    """ShapeDNA (K,): lambda_k * area / k for the K positive eigenvalues, k = 1..K (LaPy's ``normalize_ev``
    with method "geometry" on a surface, then ``reweight_ev``). Dimensionless (eigenvalues are 1 / area)."""
    lam = _check_evals(evals)
    if not (math.isfinite(area) and area > 0):
        raise ValueError(f"the surface area must be positive, got {area!r}")
    return lam * float(area) / np.arange(1, lam.size + 1)


def _leading_pairs(spectrum: Any, K: int) -> tuple[np.ndarray, np.ndarray]:
    """The first K eigenpairs of a spectrum (truncation: lower K is a prefix of the same solve)."""
    lam = np.asarray(spectrum.eigenvalues, dtype=np.float64)
    phi = np.asarray(spectrum.eigenvectors, dtype=np.float64)
    if lam.ndim != 1 or K > lam.size:
        raise ValueError(f"the spectrum has {lam.size} eigenpairs, fewer than the K = {K} requested")
    return _check_pairs(lam[:K], phi[:, :K])


def _filters(lam: np.ndarray, params: DescriptorParams) -> np.ndarray:
    if params.kind == "HKS":
        return hks_filters(lam, params.T, params.hks_c)
    return wks_filters(lam, params.T, params.wks_sigma)


def per_vertex(spectrum: Any, params: DescriptorParams) -> np.ndarray:
    """Per-vertex descriptor (n, T) of ``params.kind`` from the first ``params.K`` eigenpairs of ``spectrum``.

    ShapeDNA is a global descriptor only (ValueError).
    """
    if params.kind == "ShapeDNA":
        raise ValueError("ShapeDNA is global only: it has no per-vertex descriptor")
    lam, phi = _leading_pairs(spectrum, params.K)
    if params.kind == "SIHKS":
        return sihks(lam, phi, params.T)
    return np.square(phi) @ _filters(lam, params)


# ---------------------------------------------------------------------------------------------------------------
# Pooling and combination


def pool(per_vertex_descriptor: Any) -> np.ndarray:
    """Global descriptor (2T,): [mean over vertices, max over vertices] of (n, T), divided by its L2 norm.

    A plain (not area-weighted) mean, as the paper writes it.
    """
    d = np.asarray(per_vertex_descriptor, dtype=np.float64)
    if d.ndim != 2 or d.shape[0] == 0 or d.shape[1] == 0:
        raise ValueError(f"per-vertex descriptor must have shape (n, T) with n, T >= 1, got {d.shape}")
    return _pooled(d.mean(axis=0), d.max(axis=0))


def _pooled(mean: np.ndarray, peak: np.ndarray) -> np.ndarray:
    """:func:`pool` from the vertex mean (T,) and vertex max (T,) of a per-vertex descriptor."""
    g = np.concatenate([mean, peak])
    norm = np.linalg.norm(g)
    if not math.isfinite(norm) or norm == 0.0:
        raise ValueError("cannot normalise a global descriptor whose norm is zero or not finite")
    return g / norm


def global_descriptor(spectrum: Any, params: DescriptorParams) -> np.ndarray:
    """Global descriptor of one shape: unit (2T,) for HKS/WKS/SIHKS, (K,) ShapeDNA (from eigenvalues + mass)."""
    if params.kind == "ShapeDNA":
        lam = np.asarray(spectrum.eigenvalues, dtype=np.float64)
        if lam.ndim != 1 or params.K > lam.size:
            raise ValueError(f"the spectrum has {lam.size} eigenpairs, fewer than the K = {params.K} requested")
        return shapedna(lam[:params.K], surface_area(spectrum))
    return pool(per_vertex(spectrum, params))


def _unit_rows(X: np.ndarray, name: str) -> np.ndarray:
    norms = np.linalg.norm(X, axis=-1, keepdims=True)
    if not np.all(np.isfinite(norms)) or np.any(norms == 0):
        raise ValueError(f"{name} has a zero or non-finite row: cannot normalise it")
    return X / norms


def combine(hks_matrix: Any, wks_matrix: Any) -> np.ndarray:
    """HKS+WKS: each row of both normalised, concatenated, rescaled to unit norm.

    Shapes: (2T,) and (2T',) -> (2T + 2T',), or (N, 2T) and (N, 2T') -> (N, 2T + 2T').
    """
    H = np.asarray(hks_matrix, dtype=np.float64)
    W = np.asarray(wks_matrix, dtype=np.float64)
    if H.ndim != W.ndim or H.ndim not in (1, 2) or (H.ndim == 2 and H.shape[0] != W.shape[0]):
        raise ValueError(f"combine needs two (2T,) vectors or two (N, 2T) matrices with equal N, got {H.shape} "
                         f"and {W.shape}")
    both = np.concatenate([_unit_rows(H, "HKS"), _unit_rows(W, "WKS")], axis=-1)
    return _unit_rows(both, "HKS+WKS")


def descriptor_sets(
    spectrum: Any,
    *,
    hks_c: str = "4pi2",
    grid: Sequence[tuple[int, int]] | Iterable[tuple[int, int]] = SENSITIVITY_GRID,
    wks_sigma: str = "paper",
) -> dict[DescriptorParams, np.ndarray]:
    """Global HKS and WKS descriptors (2T,) for every (K, T) of ``grid`` from ONE spectrum (truncated per K).

    One matrix product per kind and K: the filters of all T of that K are stacked side by side (K, sum T) and
    applied to ``phi**2`` at once. ``grid`` defaults to the paper's 3 x 3 sensitivity grid (18 descriptors).
    """
    by_K: dict[int, list[int]] = {}
    for K, T in grid:
        K = _check_int("K (number of eigenpairs)", K, 2)
        T = _check_T(T)
        if T not in by_K.setdefault(K, []):
            by_K[K].append(T)
    if not by_K:
        raise ValueError("the (K, T) grid is empty")

    lam_max, phi_max = _leading_pairs(spectrum, max(by_K))
    phi2 = np.square(phi_max)  # (n, K_max), shared by every K: truncation is a column prefix

    out: dict[DescriptorParams, np.ndarray] = {}
    for K, Ts in by_K.items():
        lam = lam_max[:K]
        for kind in KINDS:
            params = [DescriptorParams(kind, K, T, hks_c=hks_c, wks_sigma=wks_sigma) for T in Ts]
            filters = np.concatenate([_filters(lam, p) for p in params], axis=1)  # (K, sum T)
            responses = phi2[:, :K] @ filters  # (n, sum T)
            # one reduction over the vertices for every T of this K, then pooled per T (= pool of each slice)
            means, peaks = responses.mean(axis=0), responses.max(axis=0)
            start = 0
            for p in params:
                out[p] = _pooled(means[start:start + p.T], peaks[start:start + p.T])
                start += p.T
    return out


# ---------------------------------------------------------------------------------------------------------------
# Scale maps: which scale each dimension of a global descriptor belongs to


def scale_map(params: DescriptorParams) -> np.ndarray:
    """(D,) int: the scale of every dimension of ``params``' global descriptor.

    HKS, WKS and SIHKS use the pooled layout [means over T scales, maxes over T scales]: dimension d -> d mod T.
    ShapeDNA: T bands of consecutive eigenvalues, eigenvalue k (0-based) -> floor(k T / K) (bands of K / T,
    differing by at most one when T does not divide K).
    """
    if params.kind == "ShapeDNA":
        return (np.arange(params.K, dtype=np.int64) * params.T) // params.K
    return np.arange(2 * params.T, dtype=np.int64) % params.T


def family_sets(spectrum: Any, Ks: Iterable[int], *, sihks_T: int = SIHKS_T,
                shapedna_T: int = SHAPEDNA_T) -> dict[DescriptorParams, np.ndarray]:
    """The SIHKS (2 sihks_T,) and ShapeDNA (K,) global descriptors for every K of ``Ks`` from one spectrum.

    The SI-HKS kernel exp(-lambda_k t) does not depend on K (a truncation is a prefix of the same eigenvalues,
    lambda_1 included),
    so the heat signals of increasing K are running sums of one product: the cost is that of the largest K
    alone. Same values as :func:`global_descriptor` per K.
    """
    Ks = sorted({_check_int("K (number of eigenpairs)", K, 2) for K in Ks})
    if not Ks:
        return {}
    lam_max, phi_max = _leading_pairs(spectrum, Ks[-1])
    area = surface_area(spectrum)
    t = SIHKS_ALPHA ** sihks_taus() / (lam_max[0] if SIHKS_ANCHOR == "lambda1" else 1.0)
    active = _sihks_unfloored(lam_max, t, SIHKS_DECAY)
    kernel = _sihks_kernel(lam_max, t[:active], SIHKS_DECAY)  # (K_max, A): the samples above the floor
    phi2 = np.square(phi_max, order="F")  # Fortran order: its column blocks go to BLAS without a copy
    phi2 /= phi2.sum(axis=1, keepdims=True)  # rows sum to 1 at K_max: h stays far above float64 underflow
    # heat (n, A) is accumulated in place by BLAS (C = A B + C on its transpose, which is Fortran-ordered)
    heat = np.zeros((phi2.shape[0], active))
    log_h = np.empty_like(heat)
    start = np.zeros(phi2.shape[0])
    out: dict[DescriptorParams, np.ndarray] = {}
    done = 0
    for K in Ks:
        heat = dgemm(1.0, kernel[done:K].T, phi2[:, done:K], trans_b=1, beta=1.0, c=heat.T, overwrite_c=1).T
        start += phi2[:, done:K].sum(axis=1)
        done = K
        sihks_K = _sihks_from_heat(heat, _check_T(sihks_T), start, t.size, out=log_h)
        out[DescriptorParams("SIHKS", K, sihks_T)] = pool(sihks_K)
        out[DescriptorParams("ShapeDNA", K, min(shapedna_T, K))] = shapedna(lam_max[:K], area)
    return out
