"""The two family fixes of issue 24: SI-HKS with the constant mode (the debris and soup internal errors were its
0/0 at vertices no kept mode reaches) and its fast path equal to the direct definition; SI-HKS vectors of
different shapes no longer nearly parallel."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from bench.defectgen import apply_defect, write_mesh
from bench.meshgen import icosphere
from service import descriptors as D
from service.descriptors import DescriptorParams
from service.mesh import Mesh
from service.spectrum import compute_spectrum
from tests.helpers import shared_dataset


def _debris_mesh():
    V, F = icosphere(3)
    return Mesh(*apply_defect(V, F, "debris", np.random.default_rng(5)))


def test_a_mesh_with_debris_gets_every_family():
    """The old SI-HKS divided phi^2 by its row sum, which is 0 on a small component whose own modes are all above
    lambda_K: 0/0, a NaN pooled vector and 'cannot normalise a global descriptor' (internal_error)."""
    mesh = _debris_mesh()
    spectrum = compute_spectrum(mesh, 50)
    debris = mesh.component_labels != mesh.component_labels[0]
    assert spectrum.n_components == 2 and debris.sum() == 7
    assert np.all(spectrum.eigenvectors[debris] ** 2 < 1e-20)  # no kept mode reaches the debris
    sets = D.family_sets(spectrum, [20, 50], components=mesh.component_labels)
    assert all(np.all(np.isfinite(v)) for v in sets.values())
    # K = 48: whole bands of the sphere's (nearly) repeated eigenvalues (3 + 5 + ... + 13), so that a sum over them
    # does not depend on the basis each solve picks inside a band
    per_vertex = D.per_vertex(spectrum, DescriptorParams("SIHKS", 48, 16), components=mesh.component_labels)
    assert np.abs(per_vertex[debris]).max() < 1e-12  # constant heat there: a zero SI-HKS, not 0/0
    # the main component's SI-HKS is the clean sphere's: its constant mode is 1 / its own area
    clean = compute_spectrum(Mesh(*icosphere(3)), 50)
    np.testing.assert_allclose(per_vertex[~debris], D.per_vertex(clean, DescriptorParams("SIHKS", 48, 16)),
                               atol=1e-8)


def test_zero_mode_is_one_over_the_component_area():
    mesh = _debris_mesh()
    spectrum = compute_spectrum(mesh, 20)
    zero = D.zero_mode(spectrum, mesh.component_labels)
    areas = np.bincount(mesh.component_labels, weights=spectrum.mass)
    np.testing.assert_allclose(zero, 1.0 / areas[mesh.component_labels])
    np.testing.assert_allclose(D.zero_mode(spectrum), 1.0 / spectrum.mass.sum())  # without labels: one component
    with pytest.raises(ValueError, match="shape"):
        D.zero_mode(spectrum, mesh.component_labels[:-1])


def test_debris_through_the_pipeline_is_computed(tmp_path):
    from service.pipeline import compute_mesh

    V, F = icosphere(3)
    data = write_mesh(tmp_path / "d.off", *apply_defect(V, F, "debris", np.random.default_rng(1))).read_bytes()
    result = compute_mesh(data, "off", k_max=50, hks_c="4pi2", grid=[(50, 16)])
    assert "components" in result.quality["flags"] and result.repair_log is None
    assert {p.kind for p in result.descriptors} == {"HKS", "WKS", "SIHKS", "ShapeDNA"}


@pytest.mark.shared
def test_the_fast_path_equals_the_direct_definition_on_faust():
    from service.mesh import load_mesh

    spectrum = compute_spectrum(load_mesh(shared_dataset("faust-5k") / "meshes" / "tr_reg_002.off"), 150)
    sets = D.family_sets(spectrum, [50, 100, 150])
    for K in (50, 100, 150):
        params = DescriptorParams("SIHKS", K, 16)
        np.testing.assert_allclose(sets[params], D.global_descriptor(spectrum, params), rtol=0, atol=1e-10)


@pytest.mark.shared
def test_sihks_vectors_of_different_shapes_are_not_nearly_parallel():
    """One mesh per SHREC'11 class (30): with the old definition every pair had cosine >= 0.999995 (frequency 0
    was ~700 at every vertex of every mesh); now the spread is that of the paper's HKS (min 0.92, median 0.988)."""
    from service.mesh import load_mesh

    root = shared_dataset("shrec11-simplified")
    first = {}
    for row in csv.DictReader(open(root / "labels.csv")):
        first.setdefault(row["class"], row["file"])
    X = np.array([D.family_sets(compute_spectrum(load_mesh(root / f), 100), [100])[DescriptorParams("SIHKS", 100, 16)]
                  for f in first.values()])
    cosines = (X @ X.T)[np.triu_indices(len(X), 1)]
    assert len(X) == 30
    assert cosines.min() < 0.99 and np.median(cosines) < 0.999
    spread = X.std(axis=0) / np.abs(X.mean(axis=0))
    assert spread.max() > 0.1  # the old vectors differed by ~1e-3 of their values at most
