"""SCALESCOPE_FAMILIES=off through the whole mesh job (claim, compute, store) and the analysis job's input loading
on SQLite: the paper sets only, then SIHKS and ShapeDNA derived from the stored spectra when turned on."""

from __future__ import annotations

import numpy as np
import pytest

from service import descriptors as D
from service.descriptors import DescriptorParams
from tests.helpers import ellipsoid_off


def test_families_off_stores_the_paper_sets_and_turning_them_on_derives_them_from_the_stored_spectra(tmp_path):
    """SCALESCOPE_FAMILIES=off: a mesh is done with the 18 HKS/WKS sets only, and an analysis naming SIHKS says
    how to get it. Computing again with it on adds SIHKS and ShapeDNA from the stored spectrum (no second solve),
    equal to a mesh computed with families from the start."""
    from dataclasses import replace

    from sqlalchemy import select

    from service.analysis.request import AnalysisRequest
    from service.config import Settings
    from service.errors import AnalysisError
    from service.pipeline import compute_mesh, descriptor_grid, descriptor_keys
    from service.storage import repository as repo
    from service.storage.db import session_scope, upgrade
    from service.storage.models import Spectrum
    from service.usecases import analysis_parameters
    from workers.jobs.inputs import load_inputs
    from workers.jobs.mesh import compute_mesh_job

    on = Settings(database_url=f"sqlite:///{tmp_path / 'f.db'}", workers=1)
    off = replace(on, families=False)
    upgrade(on)
    grid = descriptor_grid(on.k, on.t)
    files = {f"e{i}.off": ellipsoid_off((1, 1 + 0.2 * i, 1), subdivisions=3, seed=i) for i in range(3)}
    with session_scope(on) as session:
        ds = repo.get_or_create_dataset(session, "fam-off")
        ids = {n: repo.add_mesh(session, ds, data, name=n, fmt="off", label="a").id for n, data in files.items()}
    assert [compute_mesh_job(i, settings=off) for i in ids.values()] == ["done"] * 3
    sihks = AnalysisRequest.from_params(analysis_parameters(descriptors=["SIHKS"]))
    with session_scope(on) as session:
        assert all(repo.descriptor_keys(session, i) == set(descriptor_keys(grid, "4pi2", families=False))
                   for i in ids.values())
        assert repo.meshes_to_compute(session, ds.id, descriptor_keys(grid, "4pi2", families=False)) == []
        assert sorted(repo.meshes_to_compute(session, ds.id, descriptor_keys(grid, "4pi2"))) == sorted(ids.values())
        with pytest.raises(AnalysisError, match="SCALESCOPE_FAMILIES"):
            load_inputs(session, ds.id, "fam-off", sihks)
        solved = {r.mesh_id: r.created_at for r in session.scalars(select(Spectrum))}

    assert [compute_mesh_job(i, settings=on) for i in ids.values()] == ["done"] * 3
    with session_scope(on) as session:
        assert {r.mesh_id: r.created_at for r in session.scalars(select(Spectrum))} == solved  # not solved again
        assert all(repo.descriptor_keys(session, i) == set(descriptor_keys(grid, "4pi2")) for i in ids.values())
        matrices, _ = load_inputs(session, ds.id, "fam-off", sihks)
        stored = matrices.matrices["SIHKS"]
    fresh = np.stack([compute_mesh(files[n], "off", k_max=on.k_max, hks_c="4pi2", grid=grid).descriptors[
        DescriptorParams("SIHKS", on.k, D.SIHKS_T)] for n in matrices.names])
    # stored eigenvectors are float32 (relative rounding 6e-8 per entry): the derived SI-HKS agrees to ~1e-8
    np.testing.assert_allclose(stored, fresh, rtol=1e-7, atol=1e-9)

