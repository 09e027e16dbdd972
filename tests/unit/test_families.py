"""The built-in families beyond the paper: SI-HKS (scale invariance) and ShapeDNA (against LaPy), their keys and
scale maps, and the pipeline storing them like HKS and WKS."""

from __future__ import annotations

import numpy as np
import pytest

from service import descriptors as D
from service.descriptors import DescriptorParams
from tests.helpers import shared_dataset


@pytest.fixture(scope="module")
def faust_mesh():
    from service.mesh import load_mesh

    return load_mesh(shared_dataset("faust-5k") / "meshes" / "tr_reg_000.off")


@pytest.fixture(scope="module")
def scaled_spectra(faust_mesh):
    """K = 100 spectra of one FAUST mesh at scales 1, 0.5 and 2 (three independent solves)."""
    from service.mesh import Mesh
    from service.spectrum import compute_spectrum

    return {s: compute_spectrum(Mesh(faust_mesh.vertices * s, faust_mesh.faces), 100) for s in (1.0, 0.5, 2.0)}


def _relative(a, b) -> float:
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def test_sihks_of_a_mesh_scaled_by_half_and_two_is_the_same(scaled_spectra):
    params = DescriptorParams("SIHKS", 100, 16)
    reference = D.global_descriptor(scaled_spectra[1.0], params)
    assert reference.shape == (32,) and np.isclose(np.linalg.norm(reference), 1.0)
    for s in (0.5, 2.0):
        # the eigenvalues really moved (by 1/s^2): the invariance is the descriptor's, not the input's
        assert np.allclose(scaled_spectra[s].eigenvalues, scaled_spectra[1.0].eigenvalues / s**2, rtol=1e-6)
        assert _relative(D.global_descriptor(scaled_spectra[s], params), reference) < 1e-3


def test_the_papers_absolute_grid_is_scale_invariant_through_the_dft(scaled_spectra):
    """anchor="absolute" (t = 2^tau, no reference to the spectrum): the shift in tau is absorbed by |DFT| alone."""
    def g(s):
        spectrum = scaled_spectra[s]
        return D.pool(D.sihks(spectrum.eigenvalues, spectrum.eigenvectors, 16, anchor="absolute",
                              zero_mode=D.zero_mode(spectrum)))

    reference = g(1.0)
    assert _relative(g(0.5), reference) < 1e-3 and _relative(g(2.0), reference) < 1e-3


def test_the_log_heat_ends_at_the_constant_mode_inside_the_grid(scaled_spectra):
    """With the constant mode in the heat sum (Bronstein and Kokkinos), log h tends to log(1 / area): the
    difference in tau vanishes well inside the grid instead of following the ramp -lambda_1 t to a floor."""
    spectrum = scaled_spectra[1.0]
    lam, phi = spectrum.eigenvalues, spectrum.eigenvectors
    heat = 1.0 / spectrum.mass.sum() + phi**2 @ np.exp(-np.outer(lam, 2.0 ** D.sihks_taus() / lam[0]))
    signal = np.diff(np.log(heat), axis=1)
    assert np.abs(signal[:, -100:]).max() < 1e-12  # lambda_1 t > 2^9.8: the signal has ended
    assert np.abs(signal).max() < 1.0  # no ramp (the old definition reached 700 (2^(1/16) - 1) = 31)


def test_sihks_matches_an_independent_fft_computation(scaled_spectra):
    spectrum = scaled_spectra[1.0]
    lam, phi = spectrum.eigenvalues, spectrum.eigenvectors
    tau = np.arange(-24 * 16, 16 * 16 + 1) / 16.0  # the documented grid: lambda_1 t = 2^tau, tau -24..16 by 1/16
    # the published heat kernel: the constant mode 1 / area plus every positive pair
    heat = np.stack([1.0 / spectrum.mass.sum() + (phi**2 * np.exp(-lam * 2.0**x / lam[0])).sum(axis=1)
                     for x in tau], axis=1)
    expected = np.abs(np.fft.fft(np.diff(np.log(heat), axis=1), axis=1))[:, :16]
    got = D.per_vertex(spectrum, DescriptorParams("SIHKS", 100, 16))
    assert got.shape == (phi.shape[0], 16)
    np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-9 * expected.max())


def test_shapedna_equals_lapy(faust_mesh, scaled_spectra):
    from lapy import TriaMesh
    from lapy.shapedna import normalize_ev, reweight_ev

    spectrum = scaled_spectra[1.0]
    tria = TriaMesh(faust_mesh.vertices, faust_mesh.faces)
    # LaPy's eigenvalues start with the zero one (weight 1/1): lambda_k is divided by k + 1; its constant 0 is
    # left out of ScaleScope's (K,) vector
    lapy_evals = np.concatenate([[0.0], spectrum.eigenvalues])
    expected = reweight_ev(normalize_ev(tria, lapy_evals, method="geometry"))
    got = D.global_descriptor(spectrum, DescriptorParams("ShapeDNA", 100, 20))
    assert got.shape == (100,) and expected[0] == 0.0
    np.testing.assert_allclose(got, expected[1:], rtol=1e-10)
    # lambda * area is scale-free: the scaled meshes give the same ShapeDNA
    for s in (0.5, 2.0):
        scaled = D.global_descriptor(scaled_spectra[s], DescriptorParams("ShapeDNA", 100, 20))
        assert _relative(scaled, got) < 1e-6
    with pytest.raises(ValueError, match="global only"):
        D.per_vertex(spectrum, DescriptorParams("ShapeDNA", 100, 20))


@pytest.mark.parametrize("kind, K, T", [("HKS", 100, 32), ("WKS", 50, 16), ("SIHKS", 100, 16),
                                        ("ShapeDNA", 100, 20), ("ShapeDNA", 50, 32), ("ShapeDNA", 7, 7)])
def test_scale_maps_and_keys(kind, K, T):
    params = DescriptorParams(kind, K, T)
    scales = D.scale_map(params)
    assert scales.shape == (params.n_dims,) and scales.dtype == np.int64
    counts = np.bincount(scales, minlength=T)
    assert counts.size == T and counts.min() >= 1  # every scale owns a dimension
    if kind == "ShapeDNA":
        assert params.n_dims == K
        assert np.all(np.diff(scales) >= 0)  # bands of consecutive eigenvalues
        assert counts.max() - counts.min() <= 1
    else:
        assert params.n_dims == 2 * T and np.array_equal(scales, np.arange(2 * T) % T)
    assert DescriptorParams.from_key(params.key) == params


def test_family_keys_and_bad_parameters():
    assert DescriptorParams("sihks", 100, 16).key == "SIHKS/K100/T16"
    assert DescriptorParams("shapedna", 100, 20).key == "ShapeDNA/K100/T20"
    with pytest.raises(ValueError, match="bands"):
        DescriptorParams("ShapeDNA", 10, 11)
    with pytest.raises(ValueError, match="frequencies"):
        DescriptorParams("SIHKS", 100, 400)
    with pytest.raises(ValueError):
        DescriptorParams.from_key("SIHKS/K100/T16/c=4pi2")


def test_family_sets_equal_the_single_descriptors(scaled_spectra):
    from service.spectrum import Spectrum

    full = scaled_spectra[1.0]
    sets = D.family_sets(full, [50, 100])
    assert {p.key for p in sets} == {"SIHKS/K50/T16", "ShapeDNA/K50/T20", "SIHKS/K100/T16", "ShapeDNA/K100/T20"}
    for params, vector in sets.items():
        np.testing.assert_allclose(vector, D.global_descriptor(full, params), rtol=1e-12, atol=1e-15)
    # K = 50 from the K = 100 spectrum is the K = 50 prefix
    prefix = Spectrum(full.eigenvalues[:50], full.eigenvectors[:, :50], full.mass, full.solver, 0.0)
    np.testing.assert_allclose(sets[DescriptorParams("SIHKS", 50, 16)],
                               D.global_descriptor(prefix, DescriptorParams("SIHKS", 50, 16)), rtol=1e-12)
