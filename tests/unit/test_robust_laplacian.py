"""The robust Laplacian (Sharp and Crane 2020): close to the cotangent one on clean manifold meshes, defined on
non-manifold meshes and point clouds (accepted only with it), and part of a spectrum's and descriptor's identity."""

from __future__ import annotations

import numpy as np
import pytest

from bench.defectgen import apply_defect, write_mesh
from bench.meshgen import icosphere
from service import errors
from service.descriptors import DescriptorParams
from service.laplacian import LAPLACIANS, laplacian_matrices
from service.mesh import Mesh, load_mesh
from service.spectrum import compute_spectrum


def test_on_a_clean_delaunay_mesh_it_equals_the_cotangent_laplacian():
    mesh = Mesh(*icosphere(3))  # every edge of an icosphere is already Delaunay
    cotan, robust = compute_spectrum(mesh, 30), compute_spectrum(mesh, 30, laplacian="robust")
    assert (cotan.laplacian, robust.laplacian) == ("cotan", "robust")
    np.testing.assert_allclose(robust.eigenvalues, cotan.eigenvalues, rtol=1e-3)
    assert robust.eigenvalues[0] == pytest.approx(2.0, rel=0.02)  # the unit sphere's l = 1 band
    stiffness, mass, components = laplacian_matrices(mesh, "robust")
    assert components == 1 and abs(stiffness - stiffness.T).max() == 0.0
    assert mass.sum() == pytest.approx(mesh.area, rel=1e-6)
    assert robust.truncate(10).laplacian == "robust"


def test_non_manifold_meshes_get_a_spectrum_without_repair():
    V, F = icosphere(3)
    V2, F2 = apply_defect(V, F, "fin", np.random.default_rng(0))
    clean = compute_spectrum(Mesh(V, F), 20, laplacian="robust")
    finned = compute_spectrum(Mesh(V2, F2), 20, laplacian="robust")
    # one small flap perturbs the low spectrum only slightly
    np.testing.assert_allclose(finned.eigenvalues, clean.eigenvalues, rtol=0.05)


@pytest.mark.parametrize("fmt", ["xyz", "ply", "off"])
def test_point_clouds_load_only_with_the_robust_laplacian(tmp_path, fmt):
    V, F = icosphere(4)  # 2562 points
    path = write_mesh(tmp_path / f"cloud.{fmt}", V, np.empty((0, 3), int))
    with pytest.raises(errors.PointCloudError) as info:
        load_mesh(path)
    assert info.value.code == "mesh_point_cloud"
    assert "--laplacian robust" in info.value.detail and "laplacian=robust" in info.value.detail
    cloud = load_mesh(path, laplacian="robust")
    assert (cloud.n_vertices, cloud.n_faces) == (len(V), 0)
    np.testing.assert_array_equal(cloud.vertices, V)


def test_a_point_cloud_spectrum_approximates_the_surface(tmp_path):
    V, F = icosphere(4)
    surface = compute_spectrum(Mesh(V, F), 15)
    V2, F2 = apply_defect(V, F, "point_cloud", np.random.default_rng(0))
    cloud = compute_spectrum(load_mesh(write_mesh(tmp_path / "c.xyz", V2, F2), laplacian="robust"), 15,
                             laplacian="robust")
    assert cloud.n_components == 1
    np.testing.assert_allclose(cloud.eigenvalues, surface.eigenvalues, rtol=0.05)


def test_the_pipeline_keys_robust_descriptors_apart(tmp_path):
    from service.pipeline import compute_mesh, descriptor_keys

    V, F = icosphere(3)
    data = write_mesh(tmp_path / "s.off", V, F).read_bytes()
    grid = [(50, 16)]
    cotan = compute_mesh(data, "off", k_max=50, hks_c="4pi2", grid=grid)
    robust = compute_mesh(data, "off", k_max=50, hks_c="4pi2", grid=grid, laplacian="robust")
    assert {p.key for p in cotan.descriptors} == set(descriptor_keys(grid, "4pi2"))
    assert all(p.key.endswith("/L=robust") and p.laplacian == "robust" for p in robust.descriptors)
    for params, vector in cotan.descriptors.items():
        twin = DescriptorParams(params.kind, params.K, params.T, params.hks_c, params.wks_sigma, "robust")
        np.testing.assert_allclose(robust.descriptors[twin], vector, atol=2e-3)
    with pytest.raises(errors.LaplacianError) as info:
        compute_mesh(data, "off", k_max=50, hks_c="4pi2", grid=grid, laplacian="belkin")
    assert info.value.code == "laplacian_invalid" and info.value.http_status == 422


@pytest.mark.parametrize("key", ["HKS/K100/T32/c=4pi2", "WKS/K50/T16/sigma=pyfm", "SIHKS/K100/T16",
                                 "ShapeDNA/K100/T20"])
def test_keys_are_unchanged_for_cotan_and_suffixed_for_robust(key):
    params = DescriptorParams.from_key(key)
    assert params.laplacian == "cotan" and params.key == key
    robust = DescriptorParams.from_key(key + "/L=robust")
    assert robust.laplacian == "robust" and robust.key == key + "/L=robust" and robust != params
    for bad in (key + "/L=cotan", key + "/L=belkin", key + "/L="):
        with pytest.raises(ValueError):
            DescriptorParams.from_key(bad)
    with pytest.raises(ValueError, match="laplacian"):
        DescriptorParams(params.kind, params.K, params.T, laplacian="Robust")
    assert LAPLACIANS == ("cotan", "robust")


def test_hostile_point_clouds_are_refused_with_their_own_code(tmp_path):
    from service.pipeline import compute_mesh

    V, _ = icosphere(4)
    line = np.c_[np.linspace(0, 1, 400), np.zeros(400), np.zeros(400)]
    for points, code in ((np.zeros((300, 3)), "degenerate_point_cloud"), (line, "degenerate_point_cloud")):
        data = write_mesh(tmp_path / "c.xyz", points, np.empty((0, 3), int)).read_bytes()
        with pytest.raises(errors.MeshError) as info:
            compute_mesh(data, "xyz", k_max=50, hks_c="4pi2", grid=[(50, 16)], laplacian="robust")
        assert info.value.code == code
    # every point given twice: refused as stored (zero distances, an ill-posed Laplacian); repair welds the copies
    # and gives the cloud's own spectrum
    data = write_mesh(tmp_path / "d.xyz", np.vstack([V, V]), np.empty((0, 3), int)).read_bytes()
    with pytest.raises(errors.CoincidentPointsError, match="--repair"):
        compute_mesh(data, "xyz", k_max=20, hks_c="4pi2", grid=[(20, 16)], laplacian="robust")
    welded = compute_mesh(data, "xyz", k_max=20, hks_c="4pi2", grid=[(20, 16)], laplacian="robust", repair=True)
    single = compute_spectrum(Mesh(V, np.empty((0, 3), int)), 20, laplacian="robust")
    assert welded.quality["coincident_vertices"] == 2 * len(V)
    assert welded.repair_log["steps"][0] == {"step": "weld_exact", "changed": len(V)}
    np.testing.assert_allclose(welded.spectrum.eigenvalues, single.eigenvalues, rtol=1e-10)


@pytest.mark.parametrize(("level", "neighbors"), [(3, 12), (3, 30), (4, 16), (4, 30)])
def test_where_the_local_triangulations_reproduce_the_mesh_the_cloud_laplacian_is_its_cotangent_one(level,
                                                                                                   neighbors):
    # The mechanism behind bench/README.md item 13b: a point cloud's Laplacian is the cotangent Laplacian of the
    # union of its points' local Delaunay triangulations (each triangle counted from its three corners, then / 3).
    # Where those triangulations are the mesh's own triangles (an icosphere; FAUST's coarsely sampled body) the
    # two Laplacians are equal to rounding, so what the cloud loses comes only from where they are not (FAUST's
    # densely sampled, curved hands, feet and face, whose neighbourhoods reach other fingers and toes).
    from service.laplacian import cotangent_stiffness, lumped_mass, robust_matrices

    V, F = icosphere(level)
    stiffness, mass = robust_matrices(V, np.empty((0, 3), np.int64), n_neighbors=neighbors)
    assert abs(stiffness - cotangent_stiffness(V, F)).max() < 1e-12
    np.testing.assert_allclose(mass, lumped_mass(V, F), rtol=1e-12)
