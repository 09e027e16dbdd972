"""Heat and Wave Kernel Signatures (HKS, WKS) and their pooled global descriptors.

Defaults follow the paper to the letter (see ``/work/shared/paper``):

- HKS(x, t) = sum_k exp(-lambda_k t) phi_k(x)^2 at T times ``geomspace(c / lambda_K, c / lambda_1, T)``,
  c = 4 pi^2 (the paper, ``hks_c="4pi2"``) or 4 ln 10 (Sun et al., ``hks_c="4ln10"``).
- WKS(x, e) = C_e^-1 sum_k exp(-(e - log lambda_k)^2 / (2 sigma^2)) phi_k(x)^2 at T energies
  ``linspace(log lambda_1, log lambda_K, T)``, sigma = 7 (e_max - e_min) / T, C_e the sum of the Gaussians
  (``wks_sigma="paper"``). ``wks_sigma="pyfm"`` is pyFM's variant: same sigma, then the energy range is shrunk
  by 2 sigma at each end.
- Global descriptor: [vertex mean over scales 0..T-1, vertex max over scales 0..T-1] / L2 norm, shape (2T,):
  scale i owns dimensions i and T + i.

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

KINDS = ("HKS", "WKS")
# Names of the HKS time-range constant c in t in [c / lambda_K, c / lambda_1].
HKS_CONSTANTS: dict[str, float] = {"4pi2": 4.0 * math.pi**2, "4ln10": 4.0 * math.log(10.0)}
WKS_SIGMA_RULES = ("paper", "pyfm")
# The paper's sensitivity study (Table 1): every (K, T) pair, computed from one spectrum at K = 150.
SENSITIVITY_GRID: list[tuple[int, int]] = [(K, T) for K in (50, 100, 150) for T in (16, 32, 64)]

_KEY_RE = re.compile(r"^(HKS|WKS)/K(\d+)/T(\d+)/(c|sigma)=([A-Za-z0-9_]+)$")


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

    The option that does not apply to ``kind`` is reset to its default (a WKS does not depend on ``hks_c``),
    so equal descriptors compare and hash equal and :attr:`key` round-trips through :meth:`from_key`.
    """

    kind: str
    K: int = 100
    T: int = 32
    hks_c: str = "4pi2"
    wks_sigma: str = "paper"

    def __post_init__(self) -> None:
        kind = self.kind.upper() if isinstance(self.kind, str) else self.kind
        if kind not in KINDS:
            raise ValueError(f"descriptor kind must be one of {', '.join(KINDS)}, got {self.kind!r}")
        # K >= 2: WKS needs a non-empty energy range [log lambda_1, log lambda_K]; T >= 2: a grid, not a point.
        K = _check_int("K (number of eigenpairs)", self.K, 2)
        T = _check_int("T (number of scales)", self.T, 2)
        if self.hks_c not in HKS_CONSTANTS:
            raise ValueError(f"hks_c must be one of {', '.join(HKS_CONSTANTS)}, got {self.hks_c!r}")
        if self.wks_sigma not in WKS_SIGMA_RULES:
            raise ValueError(f"wks_sigma must be one of {', '.join(WKS_SIGMA_RULES)}, got {self.wks_sigma!r}")
        object.__setattr__(self, "kind", kind)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "T", T)
        if kind == "HKS":
            object.__setattr__(self, "wks_sigma", "paper")
        else:
            object.__setattr__(self, "hks_c", "4pi2")

    @property
    def key(self) -> str:
        """Stable string, e.g. ``HKS/K100/T32/c=4pi2`` or ``WKS/K100/T32/sigma=paper``."""
        option = f"c={self.hks_c}" if self.kind == "HKS" else f"sigma={self.wks_sigma}"
        return f"{self.kind}/K{self.K}/T{self.T}/{option}"

    @classmethod
    def from_key(cls, key: str) -> DescriptorParams:
        """Inverse of :attr:`key`; ValueError for anything else."""
        match = _KEY_RE.match(key) if isinstance(key, str) else None
        if match is None:
            raise ValueError(
                f"not a descriptor key: {key!r} (expected e.g. 'HKS/K100/T32/c=4pi2' or 'WKS/K100/T32/sigma=paper')"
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
    """Per-vertex descriptor (n, T) of ``params.kind`` from the first ``params.K`` eigenpairs of ``spectrum``."""
    lam, phi = _leading_pairs(spectrum, params.K)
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
    g = np.concatenate([d.mean(axis=0), d.max(axis=0)])
    norm = np.linalg.norm(g)
    if not math.isfinite(norm) or norm == 0.0:
        raise ValueError("cannot normalise a global descriptor whose norm is zero or not finite")
    return g / norm


def global_descriptor(spectrum: Any, params: DescriptorParams) -> np.ndarray:
    """Unit global descriptor (2T,) of one shape."""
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
            start = 0
            for p in params:
                out[p] = pool(responses[:, start:start + p.T])
                start += p.T
    return out


# ---------------------------------------------------------------------------------------------------------------
# Scale maps: which scale each dimension of a global descriptor belongs to


def scale_map(params: DescriptorParams) -> np.ndarray:
    """(D,) int: the scale of every dimension of ``params``' global descriptor.

    HKS and WKS use the pooled layout [means over T scales, maxes over T scales]: dimension d -> d mod T.
    """
    D = 2 * params.T
    return np.arange(D, dtype=np.int64) % params.T
