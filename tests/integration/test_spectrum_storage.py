"""A stored spectrum reads back as it was computed, including the count of connected components (migration 0002)."""

from __future__ import annotations

import numpy as np
import pytest

from bench.meshgen import two_spheres
from tests.helpers import off_bytes, unique_name

pytestmark = pytest.mark.services


def test_disconnected_spectrum_round_trips_with_its_components(pg_settings):
    from service.mesh import Mesh
    from service.spectrum import compute_spectrum
    from service.storage import repository as repo
    from service.storage.db import session_scope

    vertices, faces = two_spheres()
    spectrum = compute_spectrum(Mesh(vertices, faces), 20)
    assert spectrum.n_components == 2
    with session_scope(pg_settings) as session:
        dataset = repo.get_or_create_dataset(session, unique_name("spec"))
        mesh_id = repo.add_mesh(session, dataset, off_bytes(vertices, faces), name="two.off", fmt="off").id
        repo.save_spectrum(session, mesh_id, spectrum, k_max=20)
    with session_scope(pg_settings) as session:
        loaded = repo.load_spectrum(session, mesh_id, 20)
    assert loaded.n_components == 2 and loaded.solver == spectrum.solver
    # the eigenpair certificate of the solve is stored beside it (spectra.residual / spectra.orthonormality)
    assert spectrum.residual is not None and spectrum.orthonormality is not None
    assert (loaded.residual, loaded.orthonormality) == (spectrum.residual, spectrum.orthonormality)
    np.testing.assert_array_equal(loaded.eigenvalues, spectrum.eigenvalues)
    np.testing.assert_allclose(loaded.eigenvectors, spectrum.eigenvectors, rtol=0, atol=1e-6)  # stored as float32
