"""The K smallest positive eigenpairs of the cotangent Laplacian, L phi = lambda M phi (M lumped, diagonal).

Because M is diagonal the problem is solved in its symmetric standard form A psi = lambda psi with
A = M^-1/2 L M^-1/2 and phi = M^-1/2 psi, so eigenvectors come out exactly M-orthonormal.

Solvers (``solver=``):

- ``"dense"``: LAPACK ``eigh`` (MRRR, ``subset_by_index``) on the dense A. Used by ``"auto"`` up to
  :data:`DENSE_VERTICES_PER_MODE` vertices per requested mode (906 vertices at K_max = 150).
- ``"cholmod"``: shift-invert Lanczos on S (L - sigma M)^-1 S, S = M^1/2, with a CHOLMOD simplicial LDL^T
  factor (scikit-sparse, the optional ``fast`` extra). ``"auto"`` above the threshold when it is installed.
- ``"qdldl"``: the same Lanczos with QDLDL's LDL^T (AMD ordering, no pivoting; the ``qdldl`` wheel, a dependency
  of the default install): ``"auto"`` without CHOLMOD (its solves are close to CHOLMOD's, faster than SuperLU's).
- ``"superlu"``: the same Lanczos with SciPy's SuperLU factor (pure-SciPy fallback, when qdldl cannot be imported).
- ``"scipy-default"``: ``eigsh(L, k, M, sigma=-0.01)`` exactly as pyFM and LaPy call it (the baseline).

The Lanczos (:func:`service.lanczos.full_lanczos`, each step one compiled call): the zero modes (constant per
component) are projected out instead of computed, and the others come from one unrestarted Lanczos run with full
reorthogonalisation (one Gram-Schmidt pass per step, the Ritz vectors by one GEMM instead of ARPACK's implicit
restarts), stopping on ARPACK's criterion and on the
certificate's own residual (``LANCZOS_RESIDUAL``); ARPACK's restarted Lanczos is only the fallback past a step
budget (``LANCZOS_MAX_STEPS_PER_MODE``). The first attempt shifts into the wanted band (:func:`_interior_attempt`:
fewer steps, accepted only when the inertia of its LDL^T confirms it found every eigenvalue below the shift);
otherwise the shift is ``sigma`` < 0 below the whole spectrum. Measurements against pyFM, LaPy and ARPACK:
bench/README.md, section 1.

BLAS threads are left to the caller (the CLI and workers pin ``OPENBLAS_NUM_THREADS=1``): a worker pool already
uses every core, and multithreaded OpenBLAS makes these small eigenproblems much slower.

Disconnected meshes: each connected component adds one zero eigenvalue; the first ``n_components`` modes are
dropped, so the spectrum always holds K positive eigenvalues (``Spectrum.n_components`` records the count).

Eigenpair certificate (every solver, every solve; :func:`certificate`): the relative residual
max_i ||L phi_i - lambda_i M phi_i||_{M^-1} / lambda_K and the M-orthonormality error ||Phi^T M Phi - I||_max over
all computed modes (zero modes included). The M^-1 norm makes the residual independent of the mesh's units (it is
||A psi_i - lambda_i psi_i|| / lambda_K of the standard form). Bounds :data:`RESIDUAL_BOUND` and
:data:`ORTHONORMALITY_BOUND`; a Lanczos solve past either is retried with the next shift, and :class:`SolverError`
is raised when no attempt passes (a dense or ``scipy-default`` solve has no retry). ``Spectrum.residual`` and
``Spectrum.orthonormality`` carry the two numbers of the accepted solve.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import scipy.sparse.linalg as sla

from service.errors import SolverError, TooFewVerticesError
from service.lanczos import LANCZOS_RESIDUAL, LANCZOS_TOL  # noqa: F401
from service.lanczos import full_lanczos as _full_lanczos
from service.laplacian import check_laplacian, cotangent_stiffness, laplacian_matrices, lumped_mass  # noqa: F401
from service.mesh import Mesh

# solver="auto" solves densely while n_vertices <= DENSE_VERTICES_PER_MODE * n_modes: below that a dense eigh is
# faster than shift-invert Lanczos on both sparse backends. The crossover lies between 4 and 8 vertices per mode
# (measured by bench/eigen_threshold.py; the figures are in bench/README.md), and 6 is within a few milliseconds
# of the best choice for CHOLMOD and SuperLU alike.
DENSE_VERTICES_PER_MODE = 6
DENSE_MAX_VERTICES = DENSE_VERTICES_PER_MODE * 151

# Step budget of the unrestarted Lanczos per wanted mode (it needs ~2.4); past it ARPACK's restarted one runs. Memory:
# one basis row of n doubles per step taken (allocated for the whole budget, touched only as it grows).
LANCZOS_MAX_STEPS_PER_MODE = 4
# Interior shift of the first Lanczos attempt as a fraction of Weyl's lambda_K (any fraction of the true lambda_K
# below 0.5 is valid; Weyl's estimate errs by ~10%), for K >= 20 modes (below, Weyl's law is a poor guide and the
# saving small); the residual bound |A psi - lambda psi| / lambda_K that accepts the attempt.
_INTERIOR_SHIFT_OF_WEYL = 0.35
_INTERIOR_MIN_MODES = 20
_INTERIOR_MAX_RESIDUAL = 1e-6  # = RESIDUAL_BOUND: an attempt the certificate would refuse falls back at once
SOLVERS = ("auto", "dense", "cholmod", "qdldl", "superlu", "scipy-default")

# Shift for the unit sphere (area 4 pi, lambda_1 = 2); scaled by 4 pi / area so that it stays a small fraction
# of lambda_1 whatever the mesh units (pyFM's fixed -0.01 is huge for a mesh in millimetres).
_UNIT_SPHERE_SHIFT = -0.01
# Retries after a failure: shifts further from zero make (L - sigma M) better conditioned.
_RETRY_SHIFT_FACTORS = (1.0, 10.0, 100.0)

# Certificate bounds (see the module docstring): a factor >= 100 above Lanczos's stopping value LANCZOS_RESIDUAL (1e-8)
# and the orthonormality full reorthogonalisation keeps (~1e-14), while a factorisation gone wrong gives O(1e-3 .. 1).
RESIDUAL_BOUND = 1e-6
ORTHONORMALITY_BOUND = 1e-8


@dataclass(frozen=True, eq=False)
class Spectrum:
    """K positive eigenpairs: ``eigenvalues`` (K,) ascending (1/units^2), ``eigenvectors`` (n, K) M-orthonormal,
    ``mass`` (n,) lumped vertex areas (units^2), the ``solver`` used, its wall ``seconds`` (assembly + solve)
    and the number of connected components whose zero modes were dropped. ``residual`` and ``orthonormality`` are
    the solve's certificate (dimensionless, see the module docstring; None for a spectrum stored before it existed);
    a truncated spectrum keeps the certificate of the solve it was cut from. ``laplacian``: which Laplacian
    (:data:`service.laplacian.LAPLACIANS`) the pairs are of, part of the spectrum's identity."""

    eigenvalues: np.ndarray
    eigenvectors: np.ndarray
    mass: np.ndarray
    solver: str
    seconds: float
    n_components: int = 1
    residual: float | None = None
    orthonormality: float | None = None
    laplacian: str = "cotan"

    def __post_init__(self) -> None:
        evals = np.asarray(self.eigenvalues, dtype=np.float64)
        evecs = np.asarray(self.eigenvectors, dtype=np.float64)
        mass = np.asarray(self.mass, dtype=np.float64)
        if evals.ndim != 1 or evecs.ndim != 2 or evecs.shape[1] != evals.size or mass.shape != (evecs.shape[0],):
            raise ValueError(
                f"inconsistent spectrum shapes: eigenvalues {evals.shape}, eigenvectors {evecs.shape}, "
                f"mass {mass.shape}"
            )
        for name, arr in (("eigenvalues", evals), ("eigenvectors", evecs), ("mass", mass)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def k(self) -> int:
        """Number of eigenpairs held (K_max of the solve)."""
        return int(self.eigenvalues.size)

    @property
    def n_vertices(self) -> int:
        return int(self.eigenvectors.shape[0])

    def truncate(self, k: int) -> Spectrum:
        """The first ``k`` eigenpairs (1 <= k <= self.k): the same solve serves every K <= K_max."""
        if not 1 <= k <= self.k:
            raise ValueError(f"cannot truncate a spectrum of {self.k} eigenpairs to k={k}")
        return Spectrum(
            self.eigenvalues[:k], self.eigenvectors[:, :k], self.mass, self.solver, self.seconds, self.n_components,
            self.residual, self.orthonormality, self.laplacian,
        )


def compute_spectrum(mesh: Mesh, k: int, *, solver: str = "auto", laplacian: str = "cotan") -> Spectrum:
    """The ``k`` smallest positive eigenpairs of the mesh's ``laplacian`` (``"cotan"``, the paper's, or
    ``"robust"``: :mod:`service.laplacian`; a point cloud, zero faces, needs ``"robust"``) (see the module docstring).

    Raises :class:`TooFewVerticesError` if the mesh has fewer than k + n_components vertices, ``ValueError`` for
    an unknown solver or k < 1, and :class:`SolverError` when every retry of the eigensolver failed.
    """
    if solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}: expected one of {', '.join(SOLVERS)}")
    if k < 1:
        raise ValueError(f"k must be at least 1, got {k}")
    start = time.perf_counter()
    check_laplacian(laplacian)
    stiffness, mass, n_components = laplacian_matrices(mesh, laplacian)
    n_modes = k + n_components
    if mesh.n_vertices < n_modes:
        raise TooFewVerticesError(
            f"the mesh has {mesh.n_vertices} vertices; {n_modes} are needed for K={k} "
            f"({n_components} zero mode{'s' if n_components > 1 else ''} dropped)"
        )
    shift = _UNIT_SPHERE_SHIFT * 4.0 * np.pi / float(mass.sum())
    evals, evecs, used, (residual, orthonormality) = _solve_certified(stiffness, mass, n_modes, solver=solver,
                                                                      shift=shift)

    zero, kept = evals[:n_components], evals[n_components:]
    if np.any(np.abs(zero) > 1e-6 * kept[0]) or kept[0] <= 0:
        raise SolverError(
            f"{used}: expected {n_components} zero eigenvalue(s) below positive ones, got "
            f"{evals[: n_components + 1].tolist()}"
        )
    evecs = _fix_signs(evecs[:, n_components:])
    return Spectrum(kept, evecs, mass, used, time.perf_counter() - start, n_components, residual, orthonormality,
                    laplacian)


def solve_eigenproblem(
    stiffness: sp.spmatrix, mass: np.ndarray, n_modes: int, *, solver: str = "auto", shift: float = -0.01
) -> tuple[np.ndarray, np.ndarray, str]:
    """The ``n_modes`` smallest eigenpairs of ``stiffness`` phi = lambda diag(``mass``) phi, certified.

    Returns (eigenvalues (n_modes,) ascending, eigenvectors (n, n_modes) M-orthonormal, solver name).
    Lanczos first tries a shift inside the wanted band (see :func:`_interior_attempt`); ``shift`` (< 0) is the
    SPD shift below the spectrum used when that attempt is not accepted, and failures (including a certificate
    past its bounds) retry with shifts 10x and 100x further from zero.
    """
    evals, evecs, used, _ = _solve_certified(stiffness, mass, n_modes, solver=solver, shift=shift)
    return evals, evecs, used


def certificate(stiffness: sp.spmatrix, mass: np.ndarray, evals: np.ndarray, evecs: np.ndarray) -> tuple[float, float]:
    """(relative residual, M-orthonormality error) of eigenpairs of L phi = lambda M phi, both dimensionless.

    ``stiffness`` L (n, n), ``mass`` (n,) lumped, ``evals`` (k,), ``evecs`` Phi (n, k). Residual: max_i
    ||L phi_i - lambda_i M phi_i||_{M^-1} / max_i |lambda_i|; orthonormality: max_ij |(Phi^T M Phi - I)_ij|.
    Cost: one sparse product and one (k, n) x (n, k) GEMM.
    """
    evals = np.asarray(evals, dtype=np.float64)
    sqrt_mass = np.sqrt(mass)
    psi = evecs * sqrt_mass[:, None]  # the standard form's eigenvectors: Psi^T Psi = Phi^T M Phi
    # ||L phi - lambda M phi||_{M^-1} = ||M^-1/2 L phi - lambda psi||_2
    resid = (stiffness @ evecs) / sqrt_mass[:, None] - psi * evals[None, :]
    scale = float(np.abs(evals).max()) if evals.size else 0.0
    residual = float(np.sqrt(np.einsum("ij,ij->j", resid, resid)).max() / scale) if scale > 0 else float("inf")
    gram = psi.T @ psi
    gram[np.diag_indices_from(gram)] -= 1.0
    orthonormality = float(np.abs(gram).max()) if gram.size else 0.0
    if not (np.isfinite(residual) and np.isfinite(orthonormality)):
        return float("inf"), float("inf")
    return residual, orthonormality


def _check_certificate(cert: tuple[float, float], used: str) -> None:
    """ValueError (retryable) when either number of the certificate is past its bound."""
    residual, orthonormality = cert
    if not (residual <= RESIDUAL_BOUND and orthonormality <= ORTHONORMALITY_BOUND):
        raise ValueError(f"{used}: eigenpair certificate failed: relative residual {residual:.3g} (bound "
                         f"{RESIDUAL_BOUND:g}), M-orthonormality error {orthonormality:.3g} (bound "
                         f"{ORTHONORMALITY_BOUND:g})")


def _solve_certified(
    stiffness: sp.spmatrix, mass: np.ndarray, n_modes: int, *, solver: str = "auto", shift: float = -0.01
) -> tuple[np.ndarray, np.ndarray, str, tuple[float, float]]:
    """:func:`solve_eigenproblem` plus the accepted solve's certificate (residual, orthonormality)."""
    n = stiffness.shape[0]
    if solver == "auto":
        solver = "dense" if n <= DENSE_VERTICES_PER_MODE * n_modes or n_modes >= n - 1 else _best_sparse()
    if solver in ("dense", "scipy-default"):
        if solver == "dense":
            evals, evecs, used = (*_dense(stiffness, mass, n_modes), "dense-eigh")
        else:
            if n_modes >= n:
                raise TooFewVerticesError(
                    f"Lanczos needs more vertices ({n}) than modes ({n_modes}); use the dense solver")
            evals, evecs = sla.eigsh(stiffness, n_modes, sp.diags(mass, format="csc"), sigma=-0.01)
            order = np.argsort(evals)
            evals, evecs, used = evals[order], evecs[:, order], "scipy-eigsh-default"
        cert = certificate(stiffness, mass, evals, evecs)
        try:
            _check_certificate(cert, used)
        except ValueError as exc:  # no other shift to try for these solvers
            raise SolverError(f"{exc} for {n_modes} modes on {n} vertices") from None
        return evals, evecs, used, cert
    if n_modes >= n:
        raise TooFewVerticesError(f"Lanczos needs more vertices ({n}) than modes ({n_modes}); use the dense solver")

    errors = []
    retryable = _retryable_errors()
    used = f"lanczos-{solver}"
    for factor in _RETRY_SHIFT_FACTORS:
        sigma = shift * factor
        try:
            # the interior attempt is deterministic: a retry goes straight to the (new) SPD shift
            evals, evecs = _shift_invert_lanczos(stiffness, mass, n_modes, sigma, solver, interior=factor == 1.0)
            cert = certificate(stiffness, mass, evals, evecs)
            _check_certificate(cert, used)
            return evals, evecs, used, cert
        except retryable as exc:
            errors.append(f"sigma={sigma:.3g}: {type(exc).__name__}: {exc}")
    raise SolverError(f"{used} failed for {n_modes} modes on {n} vertices: " + "; ".join(errors))


def _retryable_errors() -> tuple[type[BaseException], ...]:
    """Failures worth another shift: ARPACK (RuntimeError subclasses), SuperLU "exactly singular"
    (RuntimeError), CHOLMOD "not positive definite" (CholmodError, a plain Exception), NaN checks (ValueError)."""
    caught: list[type[BaseException]] = [RuntimeError, ValueError, np.linalg.LinAlgError]
    if cholmod_available():
        from sksparse.cholmod import CholmodError

        caught.append(CholmodError)
    return tuple(caught)


def _best_sparse() -> str:
    return "cholmod" if cholmod_available() else "qdldl" if qdldl_available() else "superlu"


def qdldl_available() -> bool:
    """Whether the ``qdldl`` wheel (QDLDL's LDL^T, a dependency of the default install) is importable."""
    try:
        import qdldl  # noqa: F401
    except ImportError:
        return False
    return True


def _qdldl(matrix: sp.csc_matrix):
    """(x -> matrix^-1 x, pivots D (n,)) from QDLDL's P A P^T = L D L^T (AMD ordering, no pivoting) of the
    symmetric ``matrix``; RuntimeError when a pivot is zero (QDLDL's "not quasi-definite")."""
    import qdldl

    factor = qdldl.Solver(sp.triu(matrix, format="csc"))
    return factor.solve, np.asarray(factor.factors()[1])


def cholmod_available() -> bool:
    """Whether scikit-sparse's CHOLMOD binding (the ``fast`` extra) is importable."""
    try:
        import sksparse.cholmod  # noqa: F401
    except ImportError:
        return False
    return True


def _dense(stiffness: sp.spmatrix, mass: np.ndarray, n_modes: int) -> tuple[np.ndarray, np.ndarray]:
    inv_sqrt = 1.0 / np.sqrt(mass)
    a = stiffness.toarray()
    a *= inv_sqrt[:, None]
    a *= inv_sqrt[None, :]
    try:
        evals, psi = la.eigh(a, subset_by_index=[0, n_modes - 1], driver="evr", overwrite_a=True)
    except la.LinAlgError as exc:
        raise SolverError(f"dense-eigh failed for {n_modes} modes on {len(mass)} vertices: {exc}") from exc
    return evals, psi * inv_sqrt[:, None]


def _shift_invert_lanczos(
    stiffness: sp.spmatrix, mass: np.ndarray, n_modes: int, sigma: float, backend: str, *, interior: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Eigenpairs from the extreme eigenvalues theta = 1 / (lambda - s) of S (L - s M)^-1 S, S = M^1/2.

    The zero modes (constant per connected component, exact null vectors of L) are not searched for: they are
    projected out of the Krylov space. The others come from an unrestarted Lanczos with full reorthogonalisation
    (:func:`_full_lanczos`), first with the interior shift of :func:`_interior_attempt` (25% fewer steps), else
    with the SPD shift ``sigma`` < 0, where ARPACK's restarted Lanczos is the fallback past the step budget.

    Lanczos can miss copies of a multiple eigenvalue (a Krylov space holds one vector per distinct eigenvalue in
    exact arithmetic; icospheres and two identical components show it). Sylvester's law of inertia counts the
    eigenvalues below the largest one found (negative pivots of an LDL^T of L - mu M); missing ones are then
    found by Lanczos on the operator deflated by the eigenvectors already known, until the count matches.
    """
    n = stiffness.shape[0]
    sqrt_mass = np.sqrt(mass)
    null = _null_basis(stiffness, sqrt_mass)[:, :n_modes]  # (n, c), orthonormal columns
    zero = np.einsum("ij,ij->j", null, _symmetric_apply(stiffness, sqrt_mass, null))  # ~1e-16: L 1 = 0
    rng = np.random.default_rng(0)  # fixed start vectors: reproducible results
    wanted = n_modes - null.shape[1]
    attempt = (_interior_attempt(stiffness, mass, null, wanted, backend, rng)
               if interior and wanted >= _INTERIOR_MIN_MODES else None)
    if attempt is not None:
        shift, solve, theta, psi = attempt
    else:
        shift, solve = sigma, _factorize((stiffness - sigma * sp.diags(mass)).tocsc(), backend)
        theta, psi = np.empty(0), np.empty((n, 0))
    interior = shift > 0

    def apply(x: np.ndarray) -> np.ndarray:
        return sqrt_mass * solve(sqrt_mass * x)

    residual = (shift, _shifted_operator(stiffness, sqrt_mass, shift))
    if attempt is None and wanted > 0:
        theta, psi = _largest(apply, wanted, null, rng, interior, residual)
    evals = np.concatenate([zero, shift + 1.0 / theta])
    psi = np.concatenate([null, psi], axis=1)

    mu = float(evals.max()) * (1.0 + 1e-8)
    expected = _count_below(stiffness, mass, mu, backend, solve)
    for _ in range(n_modes):
        missing = expected - int(np.sum(evals <= mu))
        if missing <= 0:
            break
        extra = min(missing + 2, n - psi.shape[1] - 1)
        t2, p2 = _largest(apply, extra, psi, rng, interior, residual)
        evals = np.concatenate([evals, shift + 1.0 / t2])
        psi = np.concatenate([psi, p2], axis=1)
    else:
        raise SolverError(f"lanczos-{backend}: could not recover all {expected} eigenvalues below {mu:.6g}")
    order = np.argsort(evals)[:n_modes]
    return evals[order], psi[:, order] / sqrt_mass[:, None]


def _interior_attempt(stiffness: sp.spmatrix, mass: np.ndarray, null: np.ndarray, wanted: int, backend: str,
                      rng: np.random.Generator):
    """Lanczos with the shift s inside the wanted band: (shift, solve, theta (wanted,), psi (n, wanted)) or None.

    The wanted modes are the largest |theta| = 1 / |lambda - s| as long as s < (lambda_1 + lambda_{K+1}) / 2;
    Lanczos converges at both ends of the spectrum at once, and the band's two halves are each better separated
    from the unwanted modes than the whole band is from a shift below zero (fewer steps). s is a fraction of
    Weyl's estimate lambda_K ~ 4 pi K / area. L - s M is indefinite: its LDL^T without pivoting also gives the
    number of eigenvalues below s, and the attempt is accepted only if exactly those were found below s (a
    wrong s, e.g. for a mesh far from Weyl's law, cannot go unnoticed) and every residual is small (a no-pivot
    factorisation that lost accuracy cannot either). None sends the caller to the SPD shift below zero.
    """
    shift = _INTERIOR_SHIFT_OF_WEYL * 4.0 * np.pi * wanted / float(mass.sum())
    sqrt_mass = np.sqrt(mass)
    try:  # any failure here (zero pivot, singular solve, NaN) is a reason to use the SPD shift, not an error
        solve, n_below = _factorize_indefinite((stiffness - shift * sp.diags(mass)).tocsc(), backend)
        found = _full_lanczos(lambda x: sqrt_mass * solve(sqrt_mass * x), wanted, null,
                              rng.standard_normal(len(mass)), int(LANCZOS_MAX_STEPS_PER_MODE * (wanted + 5)),
                              absolute=True, residual=(shift, _shifted_operator(stiffness, sqrt_mass, shift)))
    except _retryable_errors():
        return None
    if found is None:
        return None
    theta, psi = found
    evals = shift + 1.0 / theta
    if null.shape[1] + int(np.sum(evals < shift)) != n_below:
        return None
    residual = np.linalg.norm(_symmetric_apply(stiffness, sqrt_mass, psi) - psi * evals, axis=0)
    if not np.all(residual <= _INTERIOR_MAX_RESIDUAL * evals.max()):
        return None
    return shift, solve, theta, psi


def _largest(apply, k: int, deflate: np.ndarray, rng: np.random.Generator, absolute: bool = False,
             residual=None):
    """The k eigenpairs (theta (k,), psi (n, k)) of largest theta (largest |theta| if ``absolute``) of the
    symmetric x -> apply(x) on the complement of the orthonormal ``deflate`` (n, c): unrestarted Lanczos first,
    ARPACK's restarted Lanczos (bounded memory) if that exhausts its step budget. ``residual``: see
    :func:`_full_lanczos`."""
    n, c = deflate.shape
    found = _full_lanczos(apply, k, deflate, rng.standard_normal(n), int(LANCZOS_MAX_STEPS_PER_MODE * (k + 5)),
                          absolute=absolute, residual=residual)
    if found is None:
        ncv = min(n - c - 1, max(k + 20, int(1.5 * k) + 10))
        found = _lanczos(apply, n, k, ncv, rng, deflate if c else None, "LM" if absolute else "LA")
    return found


def _symmetric_apply(stiffness: sp.spmatrix, sqrt_mass: np.ndarray, x: np.ndarray) -> np.ndarray:
    """A x for A = M^-1/2 L M^-1/2, x (n, c)."""
    return (stiffness @ (x / sqrt_mass[:, None])) / sqrt_mass[:, None]


def _shifted_operator(stiffness: sp.spmatrix, sqrt_mass: np.ndarray, shift: float):
    """x (n,) -> (A - shift) x, A = M^-1/2 L M^-1/2 (the operator whose inverse the shift-invert Lanczos runs)."""
    return lambda x: (stiffness @ (x / sqrt_mass)) / sqrt_mass - shift * x


def _null_basis(stiffness: sp.spmatrix, sqrt_mass: np.ndarray) -> np.ndarray:
    """Orthonormal null vectors (n, c) of A: S 1_C / |S 1_C| per connected component C of L's graph.

    Checked, not assumed: a component whose indicator is not annihilated by L (a stiffness matrix that is not a
    Laplacian) is not deflated, and the solver then finds its smallest mode like any other.
    """
    n_comp, labels = csgraph.connected_components(stiffness, directed=False)
    basis = np.zeros((stiffness.shape[0], n_comp))
    basis[np.arange(labels.size), labels] = sqrt_mass
    basis /= np.linalg.norm(basis, axis=0)
    scale = abs(stiffness).sum(axis=1).max() / sqrt_mass.min() ** 2  # ~ |A|, the row-sum bound
    residual = np.linalg.norm(_symmetric_apply(stiffness, sqrt_mass, basis), axis=0)
    return basis[:, residual <= 1e-10 * scale]


def _lanczos(apply, n: int, k: int, ncv: int, rng: np.random.Generator, deflate: np.ndarray | None,
             which: str = "LA"):
    """ARPACK on the symmetric x -> apply(x), optionally restricted to the complement of the orthonormal
    ``deflate``: the k largest ("LA") or largest-magnitude ("LM") eigenvalues."""
    if deflate is None:
        matvec = lambda x: apply(x.ravel())  # noqa: E731
    else:
        def project(x: np.ndarray) -> np.ndarray:
            return x - deflate @ (deflate.T @ x)

        matvec = lambda x: project(apply(project(x.ravel())))  # noqa: E731
    operator = sla.LinearOperator((n, n), matvec=matvec, dtype=np.float64)
    v0 = rng.standard_normal(n)
    if deflate is not None:
        v0 -= deflate @ (deflate.T @ v0)
    return sla.eigsh(operator, k, which=which, tol=LANCZOS_TOL, ncv=max(ncv, k + 2), v0=v0, maxiter=20 * n)


def _count_below(stiffness: sp.spmatrix, mass: np.ndarray, mu: float, backend: str, factor=None) -> int:
    """Number of eigenvalues of L phi = lambda M phi below ``mu``: negative pivots of LDL^T(L - mu M).

    ``factor``: the CHOLMOD factor of L - sigma M (same sparsity pattern), whose ordering is reused."""
    indefinite = (stiffness - mu * sp.diags(mass)).tocsc()
    if backend == "cholmod":
        from sksparse.cholmod import cholesky

        # simplicial LDL^T accepts indefinite matrices; a symmetric permutation keeps the inertia
        ldl = factor.cholesky(indefinite) if hasattr(factor, "cholesky") else cholesky(indefinite, mode="simplicial")
        return int(np.sum(ldl.D() < 0))
    if backend == "qdldl":  # an LDL^T without pivoting: sign(D_ii) are the inertia
        try:
            return int(np.sum(_qdldl(indefinite)[1] < 0))
        except RuntimeError as exc:
            raise SolverError(f"qdldl: {exc}, the eigenvalue count check is not possible") from None
    # SuperLU with diagonal pivots only is a symmetric LDU, so sign(U_ii) = sign(D_ii)
    lu = sla.splu(indefinite, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    if not np.array_equal(lu.perm_r, lu.perm_c):
        raise SolverError("superlu: off-diagonal pivoting, the eigenvalue count check is not possible")
    return int(np.sum(lu.U.diagonal() < 0))


def _factorize(matrix: sp.csc_matrix, backend: str):
    """x -> matrix^-1 x for the SPD ``matrix`` with the chosen sparse direct backend."""
    if backend == "cholmod":
        from sksparse.cholmod import cholesky

        # simplicial LDL^T: its single-vector solves and its factorisation are faster than the supernodal factor's
        factor = cholesky(matrix, mode="simplicial")
        # CHOLMOD may pick an LDL^T that silently accepts indefinite matrices: L - sigma M must be SPD here
        if not np.all(factor.D() > 0):
            raise ValueError("L - sigma M is not positive definite (CHOLMOD found non-positive pivots)")
        return factor
    if backend == "qdldl":
        solve, pivots = _qdldl(matrix)
        if not np.all(pivots > 0):
            raise ValueError("L - sigma M is not positive definite (QDLDL found non-positive pivots)")
        return solve
    if backend == "superlu":
        # MMD on A^T + A exploits the symmetric pattern; measured against COLAMD in bench/eigen_threshold.py
        lu = sla.splu(matrix, permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True})
        return lu.solve
    raise ValueError(f"unknown sparse backend {backend!r}")


def _factorize_indefinite(matrix: sp.csc_matrix, backend: str):
    """(x -> matrix^-1 x, number of negative eigenvalues) from one LDL^T without pivoting of the symmetric
    ``matrix``; ValueError when the inertia cannot be read (SuperLU pivoted) or a pivot is zero or not finite."""
    if backend == "cholmod":
        from sksparse.cholmod import cholesky

        factor = cholesky(matrix, mode="simplicial")
        pivots, solve = factor.D(), factor
    elif backend == "qdldl":
        solve, pivots = _qdldl(matrix)
    elif backend == "superlu":
        lu = sla.splu(matrix, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
        if not np.array_equal(lu.perm_r, lu.perm_c):
            raise ValueError("superlu pivoted off the diagonal: no inertia")
        pivots, solve = lu.U.diagonal(), lu.solve
    else:
        raise ValueError(f"unknown sparse backend {backend!r}")
    if not np.all(np.isfinite(pivots)) or np.any(pivots == 0):
        raise ValueError("singular or non-finite LDL^T pivots")
    return solve, int(np.sum(pivots < 0))


def _fix_signs(evecs: np.ndarray) -> np.ndarray:
    """Flip each eigenvector so its largest-magnitude entry is positive: the same sign from every solver."""
    peak = evecs[np.argmax(np.abs(evecs), axis=0), np.arange(evecs.shape[1])]
    return evecs * np.where(peak < 0, -1.0, 1.0)[None, :]
