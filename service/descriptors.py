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
- SI-HKS (Bronstein and Kokkinos, CVPR 2010): the heat kernel diagonal WITH its constant mode, h(x, t) =
  phi_0(x)^2 + sum_k exp(-lambda_k t) phi_k(x)^2 (phi_0^2 = 1 / area of x's component, :func:`zero_mode`), sampled
  at t = alpha^tau / lambda_1, alpha = 2, tau on the grid ``SIHKS_TAU_MIN + j / 16`` up to ``SIHKS_TAU_MAX``
  (-24 to 16: 641 samples, lambda_1 t from 6e-8 to 65536), log, forward difference in tau, magnitude of the DFT
  along tau, the T lowest frequencies kept (default ``SIHKS_T`` = 16) as the scales; pooled and unit-normalised
  like HKS, shape (2T,). Scaling a shape by beta divides its eigenvalues by beta^2 (a shift of tau by
  2 log_alpha beta) and every phi^2 by beta^2 (a constant in log): the difference removes the constant, the DFT
  magnitude the shift. The log-heat tends to log phi_0^2 at large t, so the signal ends inside the grid by
  itself (lambda_1 t ~ 45) and frequency 0 is log(phi_0^2 / h(x, 0)), a finite per-vertex quantity. Named
  deviation (``anchor="lambda1"``, the default): the grid starts at a fixed multiple of 1 / lambda_1, like this
  module's HKS times start from the spectrum, so the whole signal stays inside the window for meshes in any unit
  (a shape scaled by 10^-6 or 10^6 gives the same descriptor, as every stored descriptor must); the DFT magnitude
  still absorbs local changes of scale that move only part of the signal. ``anchor="absolute"`` is the paper's
  fixed grid t = alpha^tau, valid while the signal fits in it (lambda_1 > ~45 / 2^16). The numerics (a direct
  reference and the fast path of :func:`family_sets`, equal to ~1e-12) are in :mod:`service.sihks`.
- ShapeDNA (Reuter et al. 2006): the K positive eigenvalues times the surface area (sum of the lumped mass),
  lambda_k divided by k + 1, k = 1..K: LaPy's ``normalize_ev`` + ``reweight_ev`` on LaPy's eigenvalue sequence,
  which starts with the zero eigenvalue (weight 1), with that constant 0 left out; shape (K,), not normalised;
  global only. Its T scales (default ``SHAPEDNA_T`` = 20) are bands of consecutive eigenvalues.
- ``laplacian`` (``DescriptorParams.laplacian``): the Laplacian of the spectrum, "cotan" (the paper's, no key
  suffix) or "robust" (keys end in ``/L=robust``).

Every family's dimension-to-scale map is :func:`scale_map`; :func:`resolve` turns a name into its stored key,
length, scales and scale map.

Every descriptor of a shape is a linear map of ``phi**2`` (n, K): per-vertex descriptors are ``phi**2 @ F``
with a filter matrix F (K, T) that depends only on the eigenvalues, which is what makes one spectrum at K_max
serve the whole sensitivity grid cheaply.

Spectrum objects are duck-typed: anything with ``eigenvalues`` (K,) ascending positive and ``eigenvectors``
(n, K) M-orthonormal (``service.spectrum.Spectrum``).
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from service.laplacian import LAPLACIANS
from service.sihks import SihksAccumulator, sihks_direct, tau_grid

KINDS = ("HKS", "WKS")  # the paper's families: the sensitivity grid and HKS+WKS are computed for these
# what an analysis analyses when no descriptor is named (API, CLI, ``import scalescope``, jobs and suite alike)
DEFAULT_DESCRIPTORS: tuple[str, ...] = KINDS
FAMILIES = ("HKS", "WKS", "SIHKS", "ShapeDNA")  # every built-in family (stored by the workers)
_FAMILY_BY_UPPER = {f.upper(): f for f in FAMILIES}
# SI-HKS grid: t = alpha^tau, tau = SIHKS_TAU_MIN + j * SIHKS_TAU_STEP, j = 0 .. (max - min) / step
SIHKS_ALPHA = 2.0
SIHKS_TAU_STEP = 1.0 / 16.0
SIHKS_TAU_MIN, SIHKS_TAU_MAX = -24.0, 16.0
SIHKS_ANCHORS = ("lambda1", "absolute")  # "lambda1": t = alpha^tau / lambda_1; "absolute": the paper's t = alpha^tau
SIHKS_ANCHOR = "lambda1"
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

# the cotangent Laplacian (the paper's) has no suffix, so every key stored before the robust one existed is unchanged
_LAPLACIAN_SUFFIX = "/L="
_KEY_RE = re.compile(r"^(HKS|WKS)/K(\d+)/T(\d+)/(c|sigma)=([A-Za-z0-9_]+)(?:/L=(robust))?$")
_PLAIN_KEY_RE = re.compile(r"^(SIHKS|ShapeDNA)/K(\d+)/T(\d+)(?:/L=(robust))?$")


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
    compare and hash equal and :attr:`key` round-trips through :meth:`from_key`. ``laplacian``: the Laplacian
    of the spectrum the descriptor comes from (:data:`service.laplacian.LAPLACIANS`).
    """

    kind: str
    K: int = 100
    T: int = 32
    hks_c: str = "4pi2"
    wks_sigma: str = "paper"
    laplacian: str = "cotan"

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
        if self.laplacian not in LAPLACIANS:
            raise ValueError(f"laplacian must be one of {', '.join(LAPLACIANS)}, got {self.laplacian!r}")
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
        ``ShapeDNA/K100/T20``; ``/L=robust`` appended for the robust Laplacian (nothing for the cotangent)."""
        suffix = "" if self.laplacian == "cotan" else f"{_LAPLACIAN_SUFFIX}{self.laplacian}"
        if self.kind in ("SIHKS", "ShapeDNA"):
            return f"{self.kind}/K{self.K}/T{self.T}{suffix}"
        option = f"c={self.hks_c}" if self.kind == "HKS" else f"sigma={self.wks_sigma}"
        return f"{self.kind}/K{self.K}/T{self.T}/{option}{suffix}"

    @property
    def n_dims(self) -> int:
        """D, the length of the global descriptor: 2T (pooled families) or K (ShapeDNA)."""
        return self.K if self.kind == "ShapeDNA" else 2 * self.T

    @classmethod
    def from_key(cls, key: str) -> DescriptorParams:
        """Inverse of :attr:`key`; ValueError for anything else."""
        plain = _PLAIN_KEY_RE.match(key) if isinstance(key, str) else None
        if plain is not None:
            kind, K, T, laplacian = plain.groups()
            return cls(kind, int(K), int(T), laplacian=laplacian or "cotan")
        match = _KEY_RE.match(key) if isinstance(key, str) else None
        if match is None:
            raise ValueError(
                f"not a descriptor key: {key!r} (expected e.g. 'HKS/K100/T32/c=4pi2', 'WKS/K100/T32/sigma=paper', "
                "'SIHKS/K100/T16' or 'ShapeDNA/K100/T20', optionally followed by '/L=robust')"
            )
        kind, K, T, option, value, laplacian = match.groups()
        if (kind == "HKS") != (option == "c"):
            raise ValueError(f"descriptor key {key!r}: HKS takes 'c=', WKS takes 'sigma='")
        extra = {"hks_c": value} if kind == "HKS" else {"wks_sigma": value}
        return cls(kind, int(K), int(T), laplacian=laplacian or "cotan", **extra)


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
    return tau_grid(tau_min, tau_max, step)


def _sihks_n_freq() -> int:
    # frequencies of the real DFT of the (L - 1) differences of the default grid
    return (sihks_taus().size - 1) // 2 + 1


def sihks(evals: Any, evecs: Any, T: int = SIHKS_T, *, zero_mode: Any, alpha: float = SIHKS_ALPHA,
          tau_min: float = SIHKS_TAU_MIN, tau_max: float = SIHKS_TAU_MAX, step: float = SIHKS_TAU_STEP,
          anchor: str = SIHKS_ANCHOR) -> np.ndarray:
    """Scale-invariant HKS (n, T): |DFT_tau(d/dtau log h(x, alpha^tau))| at the T lowest frequencies, computed
    directly at every sample (the reference of :func:`family_sets`' fast path; :mod:`service.sihks`).

    ``evals`` (K,) positive ascending, ``evecs`` (n, K) M-orthonormal, ``zero_mode`` phi_0(x)^2 (n,) or a scalar:
    the constant mode's term of the heat kernel, 1 / area of the vertex's component (:func:`zero_mode`). h (n, L)
    = phi_0^2 + phi^2 @ exp(-lambda t); the forward difference of log h goes through the DFT along tau (numpy.fft's
    convention, only the T kept frequencies formed). Dimensionless.
    """
    lam, phi = _check_pairs(evals, evecs)
    T = _check_T(T)
    if anchor not in SIHKS_ANCHORS:
        raise ValueError(f"anchor must be one of {', '.join(SIHKS_ANCHORS)}, got {anchor!r}")
    if not (alpha > 1.0 and math.isfinite(alpha)):
        raise ValueError(f"alpha must be a finite number > 1, got {alpha!r}")
    zero = np.broadcast_to(np.asarray(zero_mode, dtype=np.float64), (phi.shape[0],))
    if not np.all(np.isfinite(zero)) or np.any(zero <= 0):
        raise ValueError("the constant mode's phi_0^2 must be finite and positive (1 / component area)")
    t = alpha ** sihks_taus(tau_min, tau_max, step) / (lam[0] if anchor == "lambda1" else 1.0)
    n_freq = (t.size - 1) // 2 + 1
    if T > n_freq:
        raise ValueError(f"the tau grid has {t.size} samples: at most {n_freq} frequencies, got T = {T}")
    return sihks_direct(lam, np.square(phi), np.ascontiguousarray(zero), t, T)


def zero_mode(spectrum: Any, components: Any = None) -> np.ndarray:
    """(n,) phi_0(x)^2 = 1 / area of x's connected component: the constant mode's term of the heat kernel that
    the spectrum's positive pairs leave out (one zero mode per component was dropped).

    ``components`` (n,) int labels (``Mesh.component_labels``). Without them the whole surface counts as one
    component: exact for a connected mesh; for a stored spectrum of several components without its mesh's labels
    every vertex gets 1 / total area (the heat then tends to a slightly wrong constant on each component)."""
    mass = np.asarray(spectrum.mass, dtype=np.float64)
    if components is None:
        return np.full(mass.shape, 1.0 / surface_area(spectrum))
    labels = np.asarray(components, dtype=np.int64)
    if labels.shape != mass.shape:
        raise ValueError(f"component labels must have shape {mass.shape}, got {labels.shape}")
    areas = np.bincount(labels, weights=mass)
    if np.any(areas[labels] <= 0):
        raise ValueError("a component has no area: its constant mode is undefined")
    return 1.0 / areas[labels]


def surface_area(spectrum: Any) -> float:
    """Total surface area of a spectrum's mesh: the sum of its lumped mass (n,) (area units)."""
    mass = np.asarray(spectrum.mass, dtype=np.float64)
    area = float(mass.sum())
    if not (math.isfinite(area) and area > 0):
        raise ValueError("the spectrum's mass does not sum to a positive area")
    return area


def shapedna(evals: Any, area: float) -> np.ndarray:
    """ShapeDNA (K,): lambda_k * area / (k + 1) for the K positive eigenvalues, k = 1..K. This is LaPy's
    ``reweight_ev(normalize_ev(mesh, evals, method="geometry"))`` on LaPy's own eigenvalue sequence, whose
    first entry is the zero eigenvalue (index 0, weight 1), with that constant 0 left out: entry k of LaPy's
    output divides lambda_k by k + 1. Dimensionless (eigenvalues are 1 / area)."""
    lam = _check_evals(evals)
    if not (math.isfinite(area) and area > 0):
        raise ValueError(f"the surface area must be positive, got {area!r}")
    return lam * float(area) / np.arange(2, lam.size + 2)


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


def per_vertex(spectrum: Any, params: DescriptorParams, *, components: Any = None) -> np.ndarray:
    """Per-vertex descriptor (n, T) of ``params.kind`` from the first ``params.K`` eigenpairs of ``spectrum``.

    ShapeDNA is a global descriptor only (ValueError). ``components``: SI-HKS's, see :func:`zero_mode`.
    """
    if params.kind == "ShapeDNA":
        raise ValueError("ShapeDNA is global only: it has no per-vertex descriptor")
    lam, phi = _leading_pairs(spectrum, params.K)
    if params.kind == "SIHKS":
        return sihks(lam, phi, params.T, zero_mode=zero_mode(spectrum, components))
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


def global_descriptor(spectrum: Any, params: DescriptorParams, *, components: Any = None) -> np.ndarray:
    """Global descriptor of one shape: unit (2T,) for HKS/WKS/SIHKS, (K,) ShapeDNA (from eigenvalues + mass).
    ``components``: SI-HKS's, see :func:`zero_mode`."""
    if params.kind == "ShapeDNA":
        lam = np.asarray(spectrum.eigenvalues, dtype=np.float64)
        if lam.ndim != 1 or params.K > lam.size:
            raise ValueError(f"the spectrum has {lam.size} eigenpairs, fewer than the K = {params.K} requested")
        return shapedna(lam[:params.K], surface_area(spectrum))
    return pool(per_vertex(spectrum, params, components=components))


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
    laplacian: str | None = None,
) -> dict[DescriptorParams, np.ndarray]:
    """Global HKS and WKS descriptors (2T,) for every (K, T) of ``grid`` from ONE spectrum (truncated per K).

    One matrix product per kind and K: the filters of all T of that K are stacked side by side (K, sum T) and
    applied to ``phi**2`` at once. ``grid`` defaults to the paper's 3 x 3 sensitivity grid (18 descriptors).
    ``laplacian``: the keys' (default: the spectrum's ``laplacian``, "cotan" when it has none).
    """
    laplacian = getattr(spectrum, "laplacian", "cotan") if laplacian is None else laplacian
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
            params = [DescriptorParams(kind, K, T, hks_c=hks_c, wks_sigma=wks_sigma, laplacian=laplacian)
                      for T in Ts]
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


def pooled_scale_map(n_dims: int) -> np.ndarray:
    """(D,) int64, the pooled layout [means over T scales, maxes over T scales] (D = 2T): dimension d belongs to
    scale d mod T (scale i owns dims i and T + i). The layout of HKS, WKS and SIHKS, and the default of an
    imported set without a scale map. ValueError for an odd or empty D."""
    if n_dims % 2 or n_dims < 2:
        raise ValueError(f"the pooled layout needs an even number of dimensions, got {n_dims}")
    return np.arange(n_dims, dtype=np.int64) % (n_dims // 2)


def scale_map(params: DescriptorParams) -> np.ndarray:
    """(D,) int: the scale of every dimension of ``params``' global descriptor.

    HKS, WKS and SIHKS use the pooled layout (:func:`pooled_scale_map`): dimension d -> d mod T.
    ShapeDNA: T bands of consecutive eigenvalues, eigenvalue k (0-based) -> floor(k T / K) (bands of K / T,
    differing by at most one when T does not divide K).
    """
    if params.kind == "ShapeDNA":
        return (np.arange(params.K, dtype=np.int64) * params.T) // params.K
    return pooled_scale_map(2 * params.T)


@dataclass(frozen=True)
class Resolved:
    """A built-in descriptor as stored: its parameters, key, length D, number of scales S and scale map (D,)."""

    params: DescriptorParams
    key: str
    D: int
    n_scales: int
    scales: np.ndarray  # (D,) int64 in [0, S)


def resolve(name: str, K: int | None = None, T: int | None = None, *, hks_c: str | None = None,
            wks_sigma: str | None = None, laplacian: str | None = None, default_T: int | None = None) -> Resolved:
    """The built-in descriptor a name means: a stored key (``HKS/K100/T32/c=4pi2``, the other arguments unused)
    or a family of :data:`FAMILIES` (case-insensitive) with its options.

    A family's T: ``T`` when given, else the number of scales the workers store it with (:func:`stored_T`: SIHKS
    and ShapeDNA), else ``default_T`` (an analysis' or the server's T for HKS and WKS), else
    ``DescriptorParams``' default; K, ``hks_c``, ``wks_sigma``, ``laplacian``: None is ``DescriptorParams``'
    default. The API's neighbours, the repository's matrix loader, the analysis job and the suite read a name
    through this one function. ValueError for anything else (an unknown family, an impossible set)."""
    if "/" in name:
        params = DescriptorParams.from_key(name)
    else:
        K = DescriptorParams.K if K is None else K
        if T is None:
            T = stored_T(name, K) if isinstance(K, (int, np.integer)) else None
        T = T if T is not None else default_T if default_T is not None else DescriptorParams.T
        options = {k: v for k, v in (("hks_c", hks_c), ("wks_sigma", wks_sigma), ("laplacian", laplacian))
                   if v is not None}
        params = DescriptorParams(name, K, T, **options)
    return Resolved(params, params.key, params.n_dims, params.T, scale_map(params))


def family_sets(spectrum: Any, Ks: Iterable[int], *, sihks_T: int = SIHKS_T, shapedna_T: int = SHAPEDNA_T,
                components: Any = None, laplacian: str | None = None) -> dict[DescriptorParams, np.ndarray]:
    """The SIHKS (2 sihks_T,) and ShapeDNA (K,) global descriptors for every K of ``Ks`` from one spectrum.

    The SI-HKS kernel exp(-lambda_k t) does not depend on K (a truncation is a prefix of the same eigenvalues,
    lambda_1 included), so the signals of increasing K are running sums of one product: the cost is that of the
    largest K alone, and the fast path of :mod:`service.sihks` (cumulant series at small t, nothing at large t)
    computes the log at ~280 of the 641 samples. Same values as :func:`global_descriptor` per K (~1e-12).
    ``components``: see :func:`zero_mode`. ``laplacian``: the keys' (default: the spectrum's).
    """
    Ks = sorted({_check_int("K (number of eigenpairs)", K, 2) for K in Ks})
    if not Ks:
        return {}
    laplacian = getattr(spectrum, "laplacian", "cotan") if laplacian is None else laplacian
    lam_max, phi_max = _leading_pairs(spectrum, Ks[-1])
    area = surface_area(spectrum)
    t = SIHKS_ALPHA ** sihks_taus() / (lam_max[0] if SIHKS_ANCHOR == "lambda1" else 1.0)
    phi2 = np.square(phi_max, order="F")  # Fortran order: its column blocks go to BLAS without a copy
    accumulator = SihksAccumulator(lam_max, phi2, zero_mode(spectrum, components), t, _check_T(sihks_T))
    out: dict[DescriptorParams, np.ndarray] = {}
    for K in Ks:
        accumulator.add(K)
        out[DescriptorParams("SIHKS", K, sihks_T, laplacian=laplacian)] = pool(accumulator.value())
        out[DescriptorParams("ShapeDNA", K, min(shapedna_T, K), laplacian=laplacian)] = shapedna(lam_max[:K], area)
    return out
