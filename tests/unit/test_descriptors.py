"""HKS/WKS descriptors: identities that hold for any M-orthonormal basis, grids, pooling, truncation."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from service import descriptors as D
from service.descriptors import DescriptorParams


@dataclass(frozen=True)
class FakeSpectrum:
    """Stand-in for service.spectrum.Spectrum: random M-orthonormal vectors phi = Q / sqrt(mass)."""

    eigenvalues: np.ndarray
    eigenvectors: np.ndarray
    mass: np.ndarray

    def truncate(self, k: int) -> FakeSpectrum:
        return FakeSpectrum(self.eigenvalues[:k], self.eigenvectors[:, :k], self.mass)


def fake_spectrum(n: int = 300, K: int = 150, seed: int = 0) -> FakeSpectrum:
    rng = np.random.default_rng(seed)
    mass = rng.uniform(0.5, 2.0, n) / n
    Q, _ = np.linalg.qr(rng.standard_normal((n, K)))
    # Eigenvalues growing roughly linearly like a surface Laplacian's (Weyl), strictly positive, sorted.
    lam = np.sort(rng.uniform(0.5, 1.5, K).cumsum())
    return FakeSpectrum(lam, Q / np.sqrt(mass)[:, None], mass)


@pytest.fixture(scope="module")
def spec() -> FakeSpectrum:
    return fake_spectrum()


def test_stand_in_is_m_orthonormal(spec):
    phi, M = spec.eigenvectors, spec.mass
    np.testing.assert_allclose(phi.T @ (M[:, None] * phi), np.eye(phi.shape[1]), atol=1e-10)


# --- parameters ---------------------------------------------------------------------------------------------


def test_params_keys_round_trip_and_hash():
    h = DescriptorParams("HKS")
    w = DescriptorParams("WKS", K=50, T=16)
    assert h.key == "HKS/K100/T32/c=4pi2"
    assert w.key == "WKS/K50/T16/sigma=paper"
    assert DescriptorParams("HKS", hks_c="4ln10").key == "HKS/K100/T32/c=4ln10"
    assert DescriptorParams("WKS", wks_sigma="pyfm").key == "WKS/K100/T32/sigma=pyfm"
    for p in (h, w, DescriptorParams("HKS", 150, 64, hks_c="4ln10"), DescriptorParams("WKS", wks_sigma="pyfm")):
        assert DescriptorParams.from_key(p.key) == p
    # The option that does not apply to the kind is irrelevant, so it cannot split equal descriptors in a dict.
    assert DescriptorParams("WKS", hks_c="4ln10") == DescriptorParams("WKS")
    assert len({DescriptorParams("HKS"), DescriptorParams("hks", 100, 32), h}) == 1
    with pytest.raises(AttributeError):
        h.K = 3  # frozen


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"kind": "GPS"}, "kind"),  # SIHKS became a family (issue 11)
        ({"kind": "HKS", "K": 1}, "K"),
        ({"kind": "HKS", "K": 10.5}, "K"),
        ({"kind": "HKS", "K": True}, "K"),
        ({"kind": "WKS", "T": 0}, "T"),
        ({"kind": "WKS", "T": "32"}, "T"),
        ({"kind": "HKS", "hks_c": "4pi"}, "hks_c"),
        ({"kind": "WKS", "wks_sigma": "aubry"}, "wks_sigma"),
    ],
)
def test_params_reject_bad_values(kwargs, message):
    with pytest.raises(ValueError, match=message):
        DescriptorParams(**kwargs)


@pytest.mark.parametrize("key", ["HKS/K100/T32", "HKS/K100/T32/sigma=paper", "XKS/K1/T2/c=4pi2", "HKS/K1/T32/c=4pi2"])
def test_from_key_rejects_malformed(key):
    with pytest.raises(ValueError):
        DescriptorParams.from_key(key)


# --- grids --------------------------------------------------------------------------------------------------


def test_hks_times_are_the_papers_geomspace():
    lam = np.array([0.5, 1.0, 3.0, 20.0])
    t = D.hks_times(lam, 8)
    c = 4 * math.pi**2
    assert t[0] == pytest.approx(c / 20.0, rel=1e-14) and t[-1] == pytest.approx(c / 0.5, rel=1e-14)
    np.testing.assert_allclose(np.diff(np.log(t)), np.log(40.0) / 7, rtol=1e-12)  # log-spaced
    np.testing.assert_allclose(D.hks_times(lam, 8, "4ln10"), t * math.log(10) / math.pi**2, rtol=1e-14)


def test_wks_energies_and_sigma_follow_the_formulas():
    lam = np.array([0.5, 1.0, 3.0, 20.0])
    e, sigma = D.wks_energies(lam, 32)
    np.testing.assert_allclose(e, np.linspace(math.log(0.5), math.log(20.0), 32), rtol=0, atol=1e-15)
    R = math.log(40.0)
    assert sigma == pytest.approx(7 * R / 32, rel=1e-14)
    e_pyfm, sigma_pyfm = D.wks_energies(lam, 32, "pyfm")
    assert sigma_pyfm == sigma
    # pyFM keeps 12.5% of the range at T = 32: the endpoints move in by 2 sigma each.
    assert e_pyfm[-1] - e_pyfm[0] == pytest.approx(R / 8, rel=1e-12)
    assert e_pyfm[0] == pytest.approx(math.log(0.5) + 2 * sigma, rel=1e-12)


@pytest.mark.parametrize("bad", [[1.0], [0.0, 1.0], [-1.0, 2.0], [2.0, 1.0], [1.0, np.nan]])
def test_bad_eigenvalues_are_rejected(bad):
    with pytest.raises(ValueError, match="eigenvalues"):
        D.hks_times(np.array(bad), 4)


def test_mismatched_eigenvectors_are_rejected(spec):
    with pytest.raises(ValueError, match="shape"):
        D.hks(spec.eigenvalues[:10], spec.eigenvectors[:, :11], 4)
    with pytest.raises(ValueError, match="fewer than"):
        D.per_vertex(spec, DescriptorParams("HKS", K=200))


# --- per-vertex descriptors ---------------------------------------------------------------------------------


def test_hks_and_wks_equal_their_definitions_summed_term_by_term(spec):
    lam, phi = spec.eigenvalues[:40], spec.eigenvectors[:, :40]
    t = D.hks_times(lam, 16)
    ref_h = np.einsum("kt,xk->xt", np.exp(-lam[:, None] * t[None, :]), phi**2)
    np.testing.assert_allclose(D.hks(lam, phi, 16), ref_h, rtol=1e-12)

    e, sigma = D.wks_energies(lam, 16)
    gauss = np.exp(-((e[None, :] - np.log(lam)[:, None]) ** 2) / (2 * sigma**2))  # (K, T)
    ref_w = np.einsum("kt,xk->xt", gauss, phi**2) / gauss.sum(axis=0)
    np.testing.assert_allclose(D.wks(lam, phi, 16), ref_w, rtol=1e-12)


@pytest.mark.parametrize("c", ["4pi2", "4ln10"])
def test_heat_trace_identity(spec, c):
    # sum_x M_xx HKS(x, t) = sum_k exp(-lambda_k t), because every phi_k has unit M-norm.
    lam, phi = spec.eigenvalues[:100], spec.eigenvectors[:, :100]
    t = D.hks_times(lam, 32, c)
    lhs = spec.mass @ D.hks(lam, phi, 32, c)
    rhs = np.exp(-np.outer(t, lam)).sum(axis=1)
    np.testing.assert_allclose(lhs, rhs, rtol=1e-10)


@pytest.mark.parametrize("rule", ["paper", "pyfm"])
def test_wks_is_normalised(spec, rule):
    # With C_e the sum of the Gaussians, sum_x M_xx WKS(x, e) = 1 at every energy.
    lam, phi = spec.eigenvalues[:100], spec.eigenvectors[:, :100]
    np.testing.assert_allclose(spec.mass @ D.wks(lam, phi, 32, rule), np.ones(32), rtol=1e-10)


def test_descriptors_ignore_eigenvector_signs(spec):
    signs = np.random.default_rng(1).choice([-1.0, 1.0], spec.eigenvalues.size)
    flipped = FakeSpectrum(spec.eigenvalues, spec.eigenvectors * signs, spec.mass)
    assert np.any(signs < 0)
    for kind in D.KINDS:
        p = DescriptorParams(kind)
        np.testing.assert_array_equal(D.global_descriptor(spec, p), D.global_descriptor(flipped, p))
        np.testing.assert_array_equal(D.per_vertex(spec, p), D.per_vertex(flipped, p))


def test_hks_decreases_with_time_and_wks_is_positive(spec):
    h = D.per_vertex(spec, DescriptorParams("HKS"))
    assert np.all(np.diff(h, axis=1) <= 0)  # heat only leaves a point
    assert np.all(D.per_vertex(spec, DescriptorParams("WKS")) > 0)


# --- pooling and combination --------------------------------------------------------------------------------


def test_pool_layout_is_means_then_maxes_over_vertices():
    d = np.array([[1.0, 4.0], [3.0, 0.0], [2.0, 2.0]])  # 3 vertices, T = 2
    raw = np.array([2.0, 2.0, 3.0, 4.0])
    np.testing.assert_allclose(D.pool(d), raw / np.linalg.norm(raw))
    with pytest.raises(ValueError, match="zero"):
        D.pool(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="shape"):
        D.pool(np.ones(5))


def test_global_descriptors_have_unit_norm_and_2T_dims(spec):
    for kind in D.KINDS:
        for T in (16, 32):
            g = D.global_descriptor(spec, DescriptorParams(kind, K=50, T=T))
            assert g.shape == (2 * T,)
            assert np.linalg.norm(g) == pytest.approx(1.0, abs=1e-14)


def test_combine_concatenates_unit_vectors_and_renormalises():
    rng = np.random.default_rng(2)
    H = rng.random((5, 8))
    W = rng.random((5, 8)) * 100  # a non-unit input must not dominate: each part is normalised first
    C = D.combine(H, W)
    assert C.shape == (5, 16)
    np.testing.assert_allclose(np.linalg.norm(C, axis=1), 1.0, rtol=1e-14)
    np.testing.assert_allclose(np.linalg.norm(C[:, :8], axis=1), np.linalg.norm(C[:, 8:], axis=1), rtol=1e-13)
    h, w = H[0] / np.linalg.norm(H[0]), W[0] / np.linalg.norm(W[0])
    np.testing.assert_allclose(D.combine(h, w), np.concatenate([h, w]) / math.sqrt(2), rtol=1e-14)
    np.testing.assert_allclose(D.combine(H[0], W[0]), C[0], rtol=1e-14)
    with pytest.raises(ValueError):
        D.combine(H, W[:4])
    with pytest.raises(ValueError):
        D.combine(H, W[0])


# --- descriptor sets ----------------------------------------------------------------------------------------


def test_descriptor_sets_cover_the_grid_and_match_single_computations(spec):
    sets = D.descriptor_sets(spec)
    assert len(sets) == 18
    assert {(p.kind, p.K, p.T) for p in sets} == {(k, K, T) for k in D.KINDS for K, T in D.SENSITIVITY_GRID}
    for p, g in sets.items():
        assert g.shape == (2 * p.T,)
        np.testing.assert_allclose(g, D.global_descriptor(spec, p), rtol=1e-12, atol=1e-300)
    # Different K give different descriptors: truncation really changes the input.
    assert not np.allclose(sets[DescriptorParams("WKS", 50, 32)], sets[DescriptorParams("WKS", 150, 32)])


def test_truncation_consistency(spec):
    # K = 50 taken from the 150-pair solve equals a spectrum that only ever had 50 pairs.
    small = FakeSpectrum(spec.eigenvalues[:50].copy(), spec.eigenvectors[:, :50].copy(), spec.mass)
    sets = D.descriptor_sets(spec, hks_c="4ln10")
    for kind in D.KINDS:
        for T in (16, 32, 64):
            p = DescriptorParams(kind, 50, T, hks_c="4ln10")
            np.testing.assert_allclose(sets[p], D.global_descriptor(small, p), rtol=1e-12)
            np.testing.assert_allclose(sets[p], D.global_descriptor(spec.truncate(50), p), rtol=1e-12)


def test_descriptor_sets_custom_grid_and_options(spec):
    sets = D.descriptor_sets(spec, grid=[(20, 8)], wks_sigma="pyfm")
    assert set(sets) == {DescriptorParams("HKS", 20, 8), DescriptorParams("WKS", 20, 8, wks_sigma="pyfm")}
    with pytest.raises(ValueError, match="fewer than"):
        D.descriptor_sets(spec, grid=[(200, 8)])
    with pytest.raises(ValueError, match="empty"):
        D.descriptor_sets(spec, grid=[])


# --- on a real mesh spectrum (when service.spectrum and bench/meshgen.py have landed) ----------------------


def _real_icosphere_spectrum(K: int):
    spectrum_mod = pytest.importorskip("service.spectrum", reason="service.spectrum not available yet")
    try:
        from bench.meshgen import icosphere
    except ImportError:
        pytest.skip("bench/meshgen.py (icosphere) not available yet")
    from service.mesh import Mesh

    mesh = icosphere(3)
    if not isinstance(mesh, Mesh):  # accept (vertices, faces) too
        mesh = Mesh(*mesh)
    return spectrum_mod.compute_spectrum(mesh, K)


def test_identities_on_a_real_icosphere_spectrum():
    spectrum = _real_icosphere_spectrum(60)
    lam, phi, M = spectrum.eigenvalues, spectrum.eigenvectors, spectrum.mass
    t = D.hks_times(lam, 16)
    np.testing.assert_allclose(M @ D.hks(lam, phi, 16), np.exp(-np.outer(t, lam)).sum(axis=1), rtol=1e-8)
    np.testing.assert_allclose(M @ D.wks(lam, phi, 16), 1.0, rtol=1e-8)
    # On a sphere the HKS is (nearly) constant over vertices: the mean and max halves nearly agree.
    g = D.global_descriptor(spectrum, DescriptorParams("HKS", K=48, T=16))
    np.testing.assert_allclose(g[:16], g[16:], rtol=0.05)
