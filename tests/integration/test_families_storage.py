"""The pipeline stores the built-in families beyond the paper (SI-HKS, ShapeDNA) like HKS and WKS, and the
repository's loader reads them back (the numbers themselves: tests/unit/test_families.py)."""

from __future__ import annotations

import numpy as np

from service import descriptors as D
from service.descriptors import DescriptorParams
from tests.helpers import ellipsoid_off


def test_pipeline_stores_sihks_and_shapedna_and_the_loader_reads_them(db_session):
    from service.pipeline import compute_mesh, descriptor_grid, descriptor_keys
    from service.storage import repository as repo
    from tests.helpers import unique_name

    grid = descriptor_grid(100, 32)
    ds = repo.get_or_create_dataset(db_session, unique_name("fam"))
    computed = {}
    for i, axes in enumerate([(1, 1, 1), (1, 1.4, 1), (1.3, 1, 0.8)]):
        data = ellipsoid_off(axes, subdivisions=3, seed=i)
        mesh = repo.add_mesh(db_session, ds, data, name=f"e{i}.off", fmt="off", label="a")
        result = compute_mesh(data, "off", k_max=150, hks_c="4pi2", grid=grid)
        assert {p.key for p in result.descriptors} == set(descriptor_keys(grid, "4pi2"))
        repo.save_descriptors(db_session, mesh.id, result.descriptors)
        repo.set_mesh_status(db_session, mesh.id, "done")
        computed[mesh.id] = result.descriptors
    assert repo.meshes_to_compute(db_session, ds.id, descriptor_keys(grid, "4pi2")) == []
    paper = descriptor_keys(grid, "4pi2", families=False)
    assert len(paper) == 18 and set(descriptor_keys(grid, "4pi2")) - set(paper) == {
        f"{kind}/K{K}/T{T}" for K in (50, 100, 150) for kind, T in (("SIHKS", 16), ("ShapeDNA", 20))}
    for name, params in [("SIHKS", DescriptorParams("SIHKS", 100, 16)),
                         ("ShapeDNA", DescriptorParams("ShapeDNA", 100, 20)),
                         ("ShapeDNA/K50/T20", DescriptorParams("ShapeDNA", 50, 20))]:
        m = repo.load_descriptor_set_matrix(db_session, ds.id, name)
        assert m.names == ["e0.off", "e1.off", "e2.off"]
        np.testing.assert_array_equal(m.scales, D.scale_map(params))
        np.testing.assert_array_equal(m.X, np.stack([computed[i][params] for i in m.mesh_ids.tolist()]))
