"""service.lanczos: the compiled Lanczos step against the two-GEMV step it can replace, and both end to end."""

from __future__ import annotations

import numpy as np
import pytest

from bench.meshgen import torus
from service import lanczos
from service import spectrum as spectrum_module
from service._lanczos_kernel import lanczos_step
from service.mesh import Mesh
from service.spectrum import compute_spectrum

SPARSE = ["superlu", "qdldl"] + (["cholmod"] if spectrum_module.cholmod_available() else [])


def _orthonormal_rows(rng, m, n):
    return np.linalg.qr(rng.standard_normal((n, m)))[0].T.copy()


@pytest.mark.parametrize("j", [0, 1, 6, 13])  # 13 + 1 rows: 3 sweeps of 4 and a remainder of 2
def test_compiled_step_equals_the_blas_step(j):
    rng = np.random.default_rng(j)
    n = 257
    rows = _orthonormal_rows(rng, j + 3, n)  # the first row is the null vector, the rest the basis
    null, basis = rows[:1], np.vstack([rows[1:], np.zeros((1, n))])
    w = rng.standard_normal(n) + 3.0 * basis[j]  # a large component along the current vector: alpha != 0
    w_blas, w_compiled = w.copy(), w.copy()
    expected = lanczos._blas_step(basis, j, w_blas, null.T, 0.7)
    got = lanczos_step(basis, j, w_compiled, null, 0.7)
    assert got == pytest.approx(expected, rel=1e-12, abs=1e-12)
    np.testing.assert_allclose(w_compiled, w_blas, rtol=0, atol=1e-12)
    # the result is orthogonal to everything it was projected against, and its norm is the returned beta
    assert np.abs(rows[: j + 2] @ w_compiled).max() < 1e-13
    assert got[1] == pytest.approx(np.linalg.norm(w_compiled), rel=1e-14)


def test_compiled_step_keeps_a_nan():
    """No fastmath nnan: a NaN from a failed solve must reach beta (the caller then refuses the run)."""
    rng = np.random.default_rng(0)
    basis = _orthonormal_rows(rng, 6, 64)
    w = rng.standard_normal(64)
    w[5] = np.nan
    _, beta = lanczos_step(basis, 4, w, np.zeros((0, 64)), 0.3)
    assert np.isnan(beta)


@pytest.mark.parametrize("variant", ["blas", "compiled"])
def test_full_lanczos_finds_the_extreme_eigenpairs_of_a_known_operator(monkeypatch, variant):
    monkeypatch.setattr(lanczos, "GRAM_SCHMIDT", variant)
    rng = np.random.default_rng(1)
    n, k = 400, 12
    q = np.linalg.qr(rng.standard_normal((n, n)))[0]
    spectrum = np.concatenate([np.linspace(1.0, 2.0, n - k), 5.0 + np.arange(k, dtype=float)])
    a = (q * spectrum) @ q.T
    null = q[:, :0]
    found = lanczos.full_lanczos(lambda x: a @ x, k, null, rng.standard_normal(n), 4 * (k + 5) + 40)
    assert found is not None
    theta, psi = found
    np.testing.assert_allclose(np.sort(theta), 5.0 + np.arange(k), rtol=1e-10)
    assert np.abs(psi.T @ psi - np.eye(k)).max() < 1e-12
    assert np.linalg.norm(a @ psi - psi * theta, axis=0).max() < 1e-6


@pytest.fixture(scope="module")
def bumpy_torus() -> Mesh:
    vertices, faces = torus(40, 20)  # 800 vertices: past the dense threshold at K = 120
    rng = np.random.default_rng(5)
    return Mesh(vertices * (1 + 0.03 * rng.standard_normal((len(vertices), 1))), faces)


@pytest.mark.parametrize("solver", SPARSE)
def test_compiled_and_blas_steps_give_the_same_spectrum(monkeypatch, bumpy_torus, solver):
    spectra = {}
    for variant in ("blas", "compiled"):
        monkeypatch.setattr(lanczos, "GRAM_SCHMIDT", variant)
        spectra[variant] = compute_spectrum(bumpy_torus, 120, solver=solver)
    blas, compiled = spectra["blas"], spectra["compiled"]
    assert compiled.solver == blas.solver == f"lanczos-{solver}"
    assert np.max(np.abs(compiled.eigenvalues / blas.eigenvalues - 1)) < 1e-10
    assert compiled.residual <= 1.5 * lanczos.LANCZOS_RESIDUAL and compiled.orthonormality < 1e-12
    # the same eigenvectors (simple eigenvalues, the spectrum's sign convention): M-inner products ~ identity
    overlap = compiled.eigenvectors.T @ (blas.mass[:, None] * blas.eigenvectors)
    assert np.abs(np.abs(np.diag(overlap)) - 1).max() < 1e-6
