"""Eigenpairs of the cotangent Laplacian: analytic sphere spectrum, LaPy agreement, every solver path."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import scipy.sparse as sp

from bench.meshgen import grid, icosphere, shared_datasets, torus, two_spheres
from service import spectrum as spectrum_module
from service.errors import SolverError, TooFewVerticesError
from service.laplacian import cotangent_stiffness, lumped_mass
from service.mesh import Mesh, load_mesh
from service.spectrum import Spectrum, compute_spectrum, solve_eigenproblem

SPARSE = ["superlu", "qdldl"] + (["cholmod"] if spectrum_module.cholmod_available() else [])
ALL = ["dense", "scipy-default", *SPARSE]


@pytest.fixture(scope="module")
def sphere() -> Mesh:
    return Mesh(*icosphere(3))  # 642 vertices


@pytest.fixture(scope="module")
def bumpy_torus() -> Mesh:
    """A torus with small random bumps: no symmetry, so every eigenvalue is simple."""
    vertices, faces = torus(24, 12)
    rng = np.random.default_rng(3)
    return Mesh(vertices * (1 + 0.03 * rng.standard_normal((len(vertices), 1))), faces)


def _lapy_eigenvalues(mesh: Mesh, k: int) -> np.ndarray:
    from lapy import Solver, TriaMesh

    evals, _ = Solver(TriaMesh(mesh.vertices, mesh.faces), lump=True).eigs(k=k + 1)
    return np.sort(evals)[1:]


def _relative_error(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b) / np.abs(b)))


@pytest.mark.parametrize("solver", ["dense", *SPARSE])
def test_sphere_spectrum_is_l_times_l_plus_one_with_multiplicity(sphere, solver):
    # Lanczos alone misses copies of multiple eigenvalues here: this also tests the inertia-count recovery
    spec = compute_spectrum(sphere, 15, solver=solver)
    evals = spec.eigenvalues
    for l in (1, 2, 3):
        exact = l * (l + 1)
        near = np.abs(evals / exact - 1) < 0.03  # discretisation error of a 642-vertex sphere is ~1.5% at l=3
        assert near.sum() == 2 * l + 1, (l, evals)
        start = l * l - 1  # eigenvalues of degree l occupy positions l^2 - 1 .. l^2 + 2l - 1
        assert near[start : start + 2 * l + 1].all()
    # the bands are separated by real gaps, not blurred together
    assert evals[3] / evals[2] > 2.5 and evals[8] / evals[7] > 1.8


@pytest.mark.parametrize("solver", ALL)
def test_every_solver_matches_lapy(bumpy_torus, solver):
    spec = compute_spectrum(bumpy_torus, 40, solver=solver)
    assert spec.k == 40 and spec.eigenvalues.shape == (40,) and spec.eigenvectors.shape == (288, 40)
    assert _relative_error(spec.eigenvalues, _lapy_eigenvalues(bumpy_torus, 40)) < 1e-8
    assert np.all(np.diff(spec.eigenvalues) > 0) and spec.eigenvalues[0] > 0
    assert spec.seconds > 0 and spec.solver
    phi = spec.eigenvectors
    assert np.abs(phi.T @ (spec.mass[:, None] * phi) - np.eye(40)).max() < 1e-9  # M-orthonormal


@pytest.mark.parametrize("solver", SPARSE)
def test_dense_and_sparse_give_the_same_eigenpairs(bumpy_torus, solver):
    dense = compute_spectrum(bumpy_torus, 30, solver="dense")
    sparse = compute_spectrum(bumpy_torus, 30, solver=solver)
    assert dense.solver == "dense-eigh" and sparse.solver == f"lanczos-{solver}"
    assert _relative_error(sparse.eigenvalues, dense.eigenvalues) < 1e-10
    # simple eigenvalues: eigenvectors equal, and with the same sign thanks to the sign convention
    assert np.abs(sparse.eigenvectors - dense.eigenvectors).max() < 1e-6
    L = cotangent_stiffness(bumpy_torus.vertices, bumpy_torus.faces)
    residual = L @ sparse.eigenvectors - sparse.mass[:, None] * sparse.eigenvectors * sparse.eigenvalues
    assert np.abs(residual).max() < 1e-8 * sparse.eigenvalues.max()


def test_auto_picks_dense_for_small_meshes_and_lanczos_for_large(sphere):
    assert compute_spectrum(Mesh(*torus(20, 10)), 50).solver == "dense-eigh"  # 200 <= 6 * 51
    assert compute_spectrum(sphere, 20).solver.startswith("lanczos-")  # 642 > 6 * 21


def test_qdldl_then_superlu_when_cholmod_is_absent(monkeypatch, bumpy_torus):
    monkeypatch.setitem(sys.modules, "sksparse.cholmod", None)  # what an install without the fast extra sees
    monkeypatch.setitem(sys.modules, "sksparse", None)
    assert not spectrum_module.cholmod_available()
    spec = compute_spectrum(bumpy_torus, 10, solver="auto")
    assert spec.solver == "lanczos-qdldl"  # the default install
    monkeypatch.setitem(sys.modules, "qdldl", None)
    assert compute_spectrum(bumpy_torus, 10, solver="auto").solver == "lanczos-superlu"


def test_truncation_equals_the_prefix_of_one_solve(bumpy_torus):
    full = compute_spectrum(bumpy_torus, 60)
    for k in (10, 30, 60):
        part = full.truncate(k)
        assert part.k == k and part.eigenvectors.shape == (bumpy_torus.n_vertices, k)
        assert np.array_equal(part.eigenvalues, full.eigenvalues[:k])
        assert np.array_equal(part.eigenvectors, full.eigenvectors[:, :k])
    assert _relative_error(compute_spectrum(bumpy_torus, 30).eigenvalues, full.eigenvalues[:30]) < 1e-10
    for bad in (0, 61):
        with pytest.raises(ValueError, match="truncate"):
            full.truncate(bad)


@pytest.mark.parametrize("solver", ["dense", *SPARSE])
def test_disconnected_mesh_drops_one_zero_mode_per_component(solver):
    mesh = Mesh(*two_spheres(2))
    spec = compute_spectrum(mesh, 12, solver=solver)
    assert spec.n_components == 2
    single = compute_spectrum(Mesh(*icosphere(2)), 6).eigenvalues
    # two identical spheres: every eigenvalue of one sphere appears twice, and no zero is kept
    assert np.allclose(spec.eigenvalues, np.repeat(single, 2), rtol=1e-9)


def test_eigenvalues_scale_with_inverse_area(bumpy_torus):
    big = Mesh(bumpy_torus.vertices * 1000.0, bumpy_torus.faces)  # millimetres instead of metres
    for solver in ("dense", SPARSE[-1]):
        ratio = compute_spectrum(big, 20, solver=solver).eigenvalues / compute_spectrum(bumpy_torus, 20).eigenvalues
        assert np.allclose(ratio, 1e-6, rtol=1e-9)


def test_results_are_deterministic(bumpy_torus):
    a = compute_spectrum(bumpy_torus, 20, solver=SPARSE[-1])
    b = compute_spectrum(bumpy_torus, 20, solver=SPARSE[-1])
    assert np.array_equal(a.eigenvectors, b.eigenvectors)


def test_bad_arguments():
    mesh = Mesh(*icosphere(1))  # 42 vertices
    with pytest.raises(TooFewVerticesError, match="42 vertices; 51 are needed"):
        compute_spectrum(mesh, 50)
    with pytest.raises(ValueError, match="unknown solver"):
        compute_spectrum(mesh, 5, solver="magic")
    with pytest.raises(ValueError, match="at least 1"):
        compute_spectrum(mesh, 0)
    with pytest.raises(ValueError, match="inconsistent"):
        Spectrum(np.ones(3), np.ones((5, 2)), np.ones(5), "x", 0.0)


@pytest.mark.skipif("cholmod" not in SPARSE, reason="scikit-sparse (the fast extra) is not installed")
def test_solver_failure_retries_then_raises_solver_error():
    vertices, faces = icosphere(2)
    # a negative definite "stiffness": (L - sigma M) is indefinite for every shift, so Cholesky always fails
    stiffness = -cotangent_stiffness(vertices, faces)
    with pytest.raises(SolverError, match="lanczos-cholmod failed") as info:
        solve_eigenproblem(stiffness, lumped_mass(vertices, faces), 10, solver="cholmod", shift=-0.01)
    assert info.value.detail.count("sigma=") == 3  # three shifts were tried
    assert info.value.code == "solver_failed"


@pytest.mark.shared
def test_shrec11_mesh_matches_lapy_at_k100():
    root = shared_datasets()
    if root is None or not (root / "shrec11-simplified").is_dir():
        pytest.skip("shared SHREC'11 dataset not found beside the repo (set SCALESCOPE_SHARED)")
    mesh = load_mesh(root / "shrec11-simplified" / "meshes" / "T0.obj")
    spec = compute_spectrum(mesh, 100)
    assert spec.solver == "dense-eigh"
    assert _relative_error(spec.eigenvalues, _lapy_eigenvalues(mesh, 100)) < 1e-8
    phi = spec.eigenvectors
    assert np.abs(phi.T @ (spec.mass[:, None] * phi) - np.eye(100)).max() < 1e-9


# ------------------------------------------------------------------ the unrestarted Lanczos and its fallbacks


@pytest.fixture(scope="module")
def noisy_sphere() -> Mesh:
    """2,562 vertices, no symmetry left: the regime of real scans (n >> K), where the fast path must be taken."""
    vertices, faces = icosphere(4)
    rng = np.random.default_rng(7)
    return Mesh(vertices * (1 + 0.02 * rng.standard_normal((len(vertices), 1))), faces)


@pytest.fixture(scope="module")
def noisy_sphere_lapy(noisy_sphere) -> np.ndarray:
    return _lapy_eigenvalues(noisy_sphere, 100)


@pytest.fixture()
def arpack_calls(monkeypatch):
    """Counts calls of the real ``scipy.sparse.linalg.eigsh`` (ARPACK) made through service.spectrum."""
    import scipy.sparse.linalg as sla

    real, calls = sla.eigsh, []

    def counted(*args, **kwargs):
        calls.append(kwargs.get("k", args[1] if len(args) > 1 else None))
        return real(*args, **kwargs)

    monkeypatch.setattr(sla, "eigsh", counted)
    return calls


@pytest.mark.parametrize("solver", SPARSE)
def test_unrestarted_lanczos_matches_lapy_at_k100_without_arpack(noisy_sphere, noisy_sphere_lapy, solver,
                                                                 arpack_calls):
    spec = compute_spectrum(noisy_sphere, 100, solver=solver)
    assert arpack_calls == []  # converged within its step budget: ARPACK's restarted fallback never ran
    assert spec.solver == f"lanczos-{solver}"
    assert _relative_error(spec.eigenvalues, noisy_sphere_lapy) < 1e-8
    phi = spec.eigenvectors
    assert np.abs(phi.T @ (spec.mass[:, None] * phi) - np.eye(100)).max() < 1e-12  # full reorthogonalisation
    # orthogonal to the constant mode that was projected out rather than computed
    assert np.abs(spec.mass @ phi).max() < 1e-12 * np.sqrt(spec.mass.sum())


@pytest.mark.parametrize("solver", SPARSE)
def test_arpack_fallback_when_the_step_budget_is_exhausted(monkeypatch, bumpy_torus, solver, arpack_calls):
    fast = compute_spectrum(bumpy_torus, 30, solver=solver)
    assert arpack_calls == []
    monkeypatch.setattr(spectrum_module, "LANCZOS_MAX_STEPS_PER_MODE", 0)
    restarted = compute_spectrum(bumpy_torus, 30, solver=solver)
    assert arpack_calls == [30]  # one ARPACK run for the 31 modes minus the deflated constant mode
    assert _relative_error(restarted.eigenvalues, fast.eigenvalues) < 1e-10
    assert np.abs(restarted.eigenvectors - fast.eigenvectors).max() < 1e-6  # simple eigenvalues, fixed signs


def test_retry_ladder_when_every_lanczos_fails(monkeypatch):
    """Both Lanczos starved (no unrestarted steps, ARPACK with one restart): SolverError naming three shifts."""
    import scipy.sparse.linalg as sla

    real = sla.eigsh
    monkeypatch.setattr(sla, "eigsh", lambda *a, **kw: real(*a, **{**kw, "maxiter": 1}))
    monkeypatch.setattr(spectrum_module, "LANCZOS_MAX_STEPS_PER_MODE", 0)
    vertices, faces = icosphere(3)
    mesh = Mesh(vertices * (1 + 0.02 * np.random.default_rng(0).standard_normal((len(vertices), 1))), faces)
    with pytest.raises(SolverError) as caught:
        compute_spectrum(mesh, 100, solver=SPARSE[0])
    assert caught.value.detail.count("sigma=") == 3 and "ArpackNoConvergence" in caught.value.detail


@pytest.mark.parametrize("solver", SPARSE)
def test_stiffness_without_null_space_is_not_deflated(bumpy_torus, solver):
    # L + 0.5 M is SPD: its constants are not null vectors, so its smallest eigenvalue must be computed, not assumed
    L = cotangent_stiffness(bumpy_torus.vertices, bumpy_torus.faces)
    mass = lumped_mass(bumpy_torus.vertices, bumpy_torus.faces)
    shifted = (L + 0.5 * sp.diags(mass)).tocsc()
    assert spectrum_module._null_basis(shifted, np.sqrt(mass)).shape == (len(mass), 0)
    assert spectrum_module._null_basis(L, np.sqrt(mass)).shape == (len(mass), 1)
    evals, evecs, _ = solve_eigenproblem(shifted, mass, 20, solver=solver, shift=-0.01)
    dense, _, _ = solve_eigenproblem(shifted, mass, 20, solver="dense")
    assert evals[0] == pytest.approx(0.5, rel=1e-9)  # the constant mode, lifted to 0.5
    assert _relative_error(evals, dense) < 1e-10
    assert np.abs(evecs.T @ (mass[:, None] * evecs) - np.eye(20)).max() < 1e-12


@pytest.mark.shared
def test_faust_mesh_every_sparse_solver_matches_lapy_at_k100():
    root = shared_datasets()
    if root is None or not (root / "faust-5k").is_dir():
        pytest.skip("shared FAUST-5k dataset not found beside the repo (set SCALESCOPE_SHARED)")
    mesh = load_mesh(sorted((root / "faust-5k" / "meshes").glob("*.off"))[0])
    reference = _lapy_eigenvalues(mesh, 100)
    for solver in SPARSE:
        spec = compute_spectrum(mesh, 100, solver=solver)
        assert _relative_error(spec.eigenvalues, reference) < 1e-8, solver
        phi = spec.eigenvectors
        assert np.abs(phi.T @ (spec.mass[:, None] * phi) - np.eye(100)).max() < 1e-12


@pytest.mark.parametrize("solver", SPARSE)
def test_inertia_count_equals_the_dense_count(bumpy_torus, solver):
    # the multiplicity check's count, with CHOLMOD reusing the ordering of the shift-invert factor
    L = cotangent_stiffness(bumpy_torus.vertices, bumpy_torus.faces)
    mass = lumped_mass(bumpy_torus.vertices, bumpy_torus.faces)
    dense, _, _ = solve_eigenproblem(L, mass, 60, solver="dense")
    factor = spectrum_module._factorize((L + 0.01 * sp.diags(mass)).tocsc(), solver)
    for i in (1, 17, 45):
        mu = 0.5 * (dense[i] + dense[i + 1])
        assert spectrum_module._count_below(L, mass, mu, solver, factor) == i + 1
        assert spectrum_module._count_below(L, mass, mu, solver) == i + 1


def _null_and_wanted(mesh: Mesh, k: int):
    L = cotangent_stiffness(mesh.vertices, mesh.faces)
    mass = lumped_mass(mesh.vertices, mesh.faces)
    return L, mass, spectrum_module._null_basis(L, np.sqrt(mass))


@pytest.mark.parametrize("solver", SPARSE)
def test_interior_shift_is_taken_on_a_scan_like_mesh(noisy_sphere, noisy_sphere_lapy, solver):
    L, mass, null = _null_and_wanted(noisy_sphere, 100)
    attempt = spectrum_module._interior_attempt(L, mass, null, 100, solver, np.random.default_rng(0))
    assert attempt is not None
    shift, _, theta, _ = attempt
    evals = np.sort(shift + 1.0 / theta)
    assert evals[0] < shift < evals[-1]  # the shift lies inside the band it solved
    assert _relative_error(evals, noisy_sphere_lapy) < 1e-8


@pytest.mark.parametrize("solver", SPARSE)
def test_interior_shift_rejected_where_weyls_law_fails(solver):
    """A 300 x 1 strip: its low spectrum is one-dimensional, lambda_100 is a quarter of Weyl's estimate, so the
    interior shift lies above the band; the inertia check must reject it and the SPD shift still give the answer."""
    vertices, faces = grid(300, 3)
    strip = Mesh(vertices * [300.0, 1.0, 1.0], faces)
    L, mass, null = _null_and_wanted(strip, 60)
    assert spectrum_module._interior_attempt(L, mass, null, 60, solver, np.random.default_rng(0)) is None
    dense = compute_spectrum(strip, 61, solver="dense").eigenvalues
    shift = spectrum_module._INTERIOR_SHIFT_OF_WEYL * 4 * np.pi * 60 / strip.area
    assert shift > 0.5 * (dense[0] + dense[60])  # the modes nearest the shift are not the 60 lowest
    assert _relative_error(compute_spectrum(strip, 60, solver=solver).eigenvalues, dense[:60]) < 1e-9


def test_auto_threshold_is_six_vertices_per_mode():
    k = 150  # K_max: 151 modes, dense up to 906 vertices
    assert spectrum_module.DENSE_MAX_VERTICES == 906
    assert compute_spectrum(Mesh(*torus(30, 30)), k).solver == "dense-eigh"  # 900 vertices
    assert compute_spectrum(Mesh(*torus(31, 30)), k).solver.startswith("lanczos-")  # 930 vertices


# ------------------------------------------------------------------------------------------------ certificate


def _independent_certificate(mesh: Mesh, spec: Spectrum) -> tuple[float, float]:
    """The certificate written out directly from its definition (M^-1-norm residual over lambda_K, Gram error)."""
    L = cotangent_stiffness(mesh.vertices, mesh.faces)
    M = lumped_mass(mesh.vertices, mesh.faces)
    phi, lam = spec.eigenvectors, spec.eigenvalues
    r = L @ phi - (M[:, None] * phi) * lam[None, :]
    residual = max(np.sqrt(r[:, i] @ (r[:, i] / M)) for i in range(lam.size)) / lam.max()
    gram = phi.T @ (M[:, None] * phi)
    return residual, float(np.abs(gram - np.eye(lam.size)).max())


@pytest.mark.parametrize("solver", ALL)
def test_every_solve_carries_a_certificate_within_its_bounds(bumpy_torus, solver):
    spec = compute_spectrum(bumpy_torus, 30, solver=solver)
    assert spec.residual is not None and spec.orthonormality is not None
    assert 0 <= spec.residual <= spectrum_module.RESIDUAL_BOUND
    assert 0 <= spec.orthonormality <= spectrum_module.ORTHONORMALITY_BOUND
    residual, orthonormality = _independent_certificate(bumpy_torus, spec)
    # the stored numbers cover the zero mode too, so they bound the kept modes' own numbers from above
    assert residual <= spec.residual * (1 + 1e-6) + 1e-15
    assert orthonormality <= spec.orthonormality + 1e-15
    truncated = spec.truncate(10)
    assert (truncated.residual, truncated.orthonormality) == (spec.residual, spec.orthonormality)


def test_certificate_is_independent_of_the_mesh_units(bumpy_torus):
    scaled = Mesh(bumpy_torus.vertices * 1e6, bumpy_torus.faces)
    a, b = compute_spectrum(bumpy_torus, 30, solver="superlu"), compute_spectrum(scaled, 30, solver="superlu")
    assert a.residual <= spectrum_module.RESIDUAL_BOUND and b.residual <= spectrum_module.RESIDUAL_BOUND
    assert abs(np.log10(max(a.residual, 1e-16)) - np.log10(max(b.residual, 1e-16))) < 3


def test_certificate_detects_wrong_eigenpairs(bumpy_torus):
    L = cotangent_stiffness(bumpy_torus.vertices, bumpy_torus.faces)
    M = lumped_mass(bumpy_torus.vertices, bumpy_torus.faces)
    evals, evecs, _ = solve_eigenproblem(L, M, 20, solver="dense")
    good = spectrum_module.certificate(L, M, evals, evecs)
    assert good[0] < 1e-10 and good[1] < 1e-12
    wrong_value = spectrum_module.certificate(L, M, evals * (1 + 1e-3), evecs)
    assert wrong_value[0] > spectrum_module.RESIDUAL_BOUND
    mixed = evecs.copy()
    mixed[:, 5] += 1e-4 * evecs[:, 6]  # no longer M-orthonormal
    assert spectrum_module.certificate(L, M, evals, mixed)[1] > spectrum_module.ORTHONORMALITY_BOUND


@pytest.mark.parametrize("solver", ["dense", *SPARSE])
def test_solve_past_the_bounds_retries_then_raises_solver_error(bumpy_torus, solver, monkeypatch):
    # real solves whose (excellent) certificates still exceed an impossible bound: every attempt is refused
    monkeypatch.setattr(spectrum_module, "RESIDUAL_BOUND", 1e-300)
    with pytest.raises(SolverError, match="eigenpair certificate failed") as info:
        compute_spectrum(bumpy_torus, 30, solver=solver)
    if solver != "dense":  # one message per shift tried
        assert info.value.detail.count("certificate failed") == len(spectrum_module._RETRY_SHIFT_FACTORS)


@pytest.mark.parametrize("solver", SPARSE)
def test_lanczos_stops_on_the_certificates_residual(solver):
    """FAUST's tr_reg_032 at K = 50 and 100: ARPACK's criterion alone (|r| <= 1e-8 theta) let the residual of
    L phi = lambda M phi reach 3.7e-7 (K = 100) and past the certificate's bound at every shift (K = 50)."""
    root = shared_datasets()
    path = None if root is None else root / "faust-5k" / "meshes" / "tr_reg_032.off"
    if path is None or not path.is_file():
        pytest.skip("shared FAUST-5k dataset not found beside the repo (set SCALESCOPE_SHARED)")
    mesh = load_mesh(path)
    for k in (50, 100):
        spec = compute_spectrum(mesh, k, solver=solver)
        assert spec.solver == f"lanczos-{solver}"
        # the stopping test's value is exact up to rounding: a little above LANCZOS_RESIDUAL at most
        assert spec.residual <= 1.5 * spectrum_module.LANCZOS_RESIDUAL, (k, spec.residual)
