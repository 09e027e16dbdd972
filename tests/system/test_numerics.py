"""Numerical edge cases of the spectral core, and what the service does with them end to end.

- Eigensolver non-convergence: ``service.spectrum`` exposes no iteration option, so the real ARPACK is run with
  a budget of one restart (``maxiter=1``) by wrapping ``scipy.sparse.linalg.eigsh``: every shift of the retry
  ladder fails for real, and the service must raise ``SolverError`` naming each attempt (a stored mesh: failed
  with ``solver_failed``, no spectrum row).
- Repeated eigenvalues (a sphere: l(l+1) with multiplicity 2l+1): Lanczos must find every copy (same count and
  values as the dense solver) and the descriptors, which are invariant to the basis of an eigenspace, agree.
- Disconnected meshes: one zero eigenvalue per component; the service drops ``n_components`` zero modes, so two
  equal spheres have each sphere eigenvalue twice and no zero. Through the API with a real worker: such a mesh is
  ``done`` with a positive spectrum; one with too many components for K_max is ``failed`` (too_few_vertices).
- Scale: eigenvalues scale as 1/s^2 at s = 1e6 and 1e-6, and the unit-norm global descriptors are unchanged.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse.linalg as sla

from bench.meshgen import icosphere, two_spheres
from service.descriptors import DescriptorParams, global_descriptor
from service.errors import SolverError
from service.mesh import Mesh
from service.spectrum import compute_spectrum
from tests.helpers import off_bytes


def _noisy_sphere(subdivisions: int, seed: int = 0, noise: float = 0.02) -> Mesh:
    v, f = icosphere(subdivisions)
    rng = np.random.default_rng(seed)
    return Mesh(v * (1 + noise * rng.standard_normal((len(v), 1))), f)


@pytest.fixture()
def one_restart_arpack(monkeypatch):
    """ARPACK with maxiter=1 (the real solver, starved); records every attempt."""
    real = sla.eigsh
    attempts: list[int] = []

    def starved(*args, **kwargs):
        attempts.append(1)
        return real(*args, **{**kwargs, "maxiter": 1})

    monkeypatch.setattr(sla, "eigsh", starved)
    # where an unrestarted Lanczos runs first, a zero step budget sends every shift to the starved ARPACK
    import service.spectrum

    monkeypatch.setattr(service.spectrum, "LANCZOS_MAX_STEPS_PER_MODE", 0, raising=False)
    return attempts


def test_non_convergence_raises_solver_error_after_every_retry(one_restart_arpack):
    mesh = _noisy_sphere(3)
    with pytest.raises(SolverError) as caught:
        compute_spectrum(mesh, 100, solver="superlu")
    detail = caught.value.detail
    assert caught.value.code == "solver_failed"
    assert len(one_restart_arpack) >= 3 and detail.count("sigma=") == 3  # three shifts tried, each named
    assert "ArpackNoConvergence" in detail and "101 modes on 642 vertices" in detail


def test_non_convergence_marks_a_stored_mesh_failed(one_restart_arpack, tmp_path):
    from sqlalchemy import func, select

    from service.config import Settings
    from service.storage import repository as repo
    from service.storage.db import session_scope, upgrade
    from service.storage.models import Descriptor, Spectrum
    from workers.tasks import compute_mesh_job

    settings = Settings(database_url=f"sqlite:///{tmp_path / 'n.db'}", workers=1)
    upgrade(settings)
    mesh = _noisy_sphere(4)  # 2,562 vertices: above the dense threshold, so "auto" picks Lanczos
    with session_scope(settings) as session:
        ds = repo.get_or_create_dataset(session, "numerics")
        mesh_id = repo.add_mesh(session, ds, off_bytes(mesh.vertices, mesh.faces), name="s.off", fmt="off").id
    assert compute_mesh_job(mesh_id, settings=settings) == "failed"
    with session_scope(settings) as session:
        row = repo.require_mesh(session, mesh_id)
        assert row.error_code == "solver_failed" and "sigma=" in row.error
        for model in (Spectrum, Descriptor):
            assert session.scalar(select(func.count()).select_from(model).where(model.mesh_id == mesh_id)) == 0


def test_sphere_multiplicities_found_by_lanczos():
    v, f = icosphere(3)
    mesh = Mesh(v, f)
    k = 48  # l = 1..6: 3 + 5 + 7 + 9 + 11 + 13 eigenvalues
    dense = compute_spectrum(mesh, k, solver="dense")
    lanczos = compute_spectrum(mesh, k, solver="superlu")
    np.testing.assert_allclose(lanczos.eigenvalues, dense.eigenvalues, rtol=1e-8)
    # clusters near l(l+1), in the right sizes, separated by clear gaps
    start, previous_max = 0, 0.0
    for l in range(1, 7):
        cluster = dense.eigenvalues[start:start + 2 * l + 1]
        np.testing.assert_allclose(cluster, l * (l + 1), rtol=0.015 * l)  # discretisation error grows with l
        assert cluster.min() > previous_max + 0.2 * l  # a clear gap to the previous cluster
        previous_max = cluster.max()
        start += 2 * l + 1
    # l = 1 and l = 2 stay irreducible under the icosahedral symmetry: exactly 3- and 5-fold eigenvalues,
    # the case where plain Lanczos misses copies
    for cluster in (lanczos.eigenvalues[0:3], lanczos.eigenvalues[3:8]):
        assert np.ptp(cluster) < 1e-9 * cluster[0]
    # the eigenvectors of a cluster are a different basis of the same space; HKS/WKS do not depend on it
    for kind in ("HKS", "WKS"):
        params = DescriptorParams(kind, K=k, T=16)
        np.testing.assert_allclose(global_descriptor(lanczos, params), global_descriptor(dense, params),
                                   rtol=1e-6, atol=1e-9)


def test_two_spheres_drop_one_zero_mode_per_component():
    v, f = icosphere(2)
    single = compute_spectrum(Mesh(v, f), 20, solver="dense")
    pair = compute_spectrum(Mesh(*two_spheres(2)), 40, solver="dense")
    assert (single.n_components, pair.n_components) == (1, 2)
    assert pair.eigenvalues[0] > 1.0  # no zero left: the first is the sphere's lambda_1 ~ 2
    np.testing.assert_allclose(pair.eigenvalues, np.repeat(single.eigenvalues, 2), rtol=1e-9)
    lanczos = compute_spectrum(Mesh(*two_spheres(2)), 40, solver="superlu")
    np.testing.assert_allclose(lanczos.eigenvalues, pair.eigenvalues, rtol=1e-8)
    # M-orthonormal eigenvectors, and each of them orthogonal to both constant-per-component modes
    labels = Mesh(*two_spheres(2)).component_labels
    gram = pair.eigenvectors.T @ (pair.mass[:, None] * pair.eigenvectors)
    np.testing.assert_allclose(gram, np.eye(40), atol=1e-8)
    for component in (0, 1):
        indicator = (labels == component).astype(float)
        assert np.abs(indicator @ (pair.mass[:, None] * pair.eigenvectors)).max() < 1e-8


def test_too_many_components_for_k_is_a_clear_error():
    from service.errors import TooFewVerticesError

    tetra_v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    tetra_f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    v = np.concatenate([tetra_v + [3.0 * i, 0, 0] for i in range(40)])
    f = np.concatenate([tetra_f + 4 * i for i in range(40)])
    with pytest.raises(TooFewVerticesError, match="40 zero modes dropped"):
        compute_spectrum(Mesh(v, f), 150)


@pytest.mark.parametrize("scale", [1e6, 1e-6])
@pytest.mark.parametrize("solver", ["dense", "superlu"])
def test_descriptors_are_scale_invariant(scale, solver):
    mesh = _noisy_sphere(3, seed=4)
    base = compute_spectrum(mesh, 50, solver=solver)
    scaled = compute_spectrum(Mesh(mesh.vertices * scale, mesh.faces), 50, solver=solver)
    np.testing.assert_allclose(scaled.eigenvalues, base.eigenvalues / scale**2, rtol=1e-7)
    for kind in ("HKS", "WKS"):
        params = DescriptorParams(kind, K=50, T=16)
        np.testing.assert_allclose(global_descriptor(scaled, params), global_descriptor(base, params),
                                   rtol=1e-6, atol=1e-10)


@pytest.mark.parametrize("scale", [1e6, 1e-6])
def test_scaled_file_through_the_pipeline(scale):
    """The same bytes at another scale (OFF text): the stored descriptors are the same vectors."""
    from service.config import Settings
    from service.pipeline import compute_mesh

    mesh = _noisy_sphere(2, seed=5)
    settings = Settings()
    grid = [(50, 16), (150, 32)]
    base = compute_mesh(off_bytes(mesh.vertices, mesh.faces), "off", k_max=150, hks_c="4pi2", grid=grid,
                        settings=settings)
    scaled = compute_mesh(off_bytes(mesh.vertices * scale, mesh.faces), "off", k_max=150, hks_c="4pi2", grid=grid,
                          settings=settings)
    assert scaled.mesh.area == pytest.approx(base.mesh.area * scale**2, rel=1e-6)
    for params, vector in base.descriptors.items():
        np.testing.assert_allclose(scaled.descriptors[params], vector, rtol=1e-5, atol=1e-8)


# ------------------------------------------------------------------------------------------------ end to end


@pytest.mark.services
def test_disconnected_meshes_through_the_api_and_a_worker(client, auth, start_worker):
    from tests.helpers import new_dataset, upload, wait_until

    tetra_v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    tetra_f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    many_v = np.concatenate([tetra_v + [3.0 * i, 0, 0] for i in range(40)])  # 160 vertices, 40 components
    many_f = np.concatenate([tetra_f + 4 * i for i in range(40)])
    dataset_id = new_dataset(client, auth, "disconnected")
    start_worker()
    pair = upload(client, auth, dataset_id, [("pair.off", off_bytes(*two_spheres(2)))]).get_json()["id"]
    many = upload(client, auth, dataset_id, [("tetras.off", off_bytes(many_v, many_f))]).get_json()["id"]

    def finished(mesh_id):
        doc = client.get(f"/api/v1/meshes/{mesh_id}").get_json()
        return doc if doc["status"] in ("done", "failed") else None

    pair_doc = wait_until(lambda: finished(pair), 60, "the two-sphere mesh")
    assert pair_doc["status"] == "done", pair_doc
    first = pair_doc["eigenvalues"]["first"]
    assert first[0] > 1.0 and first[0] == pytest.approx(first[1], rel=1e-6)  # lambda_1 of each sphere, no zero
    many_doc = wait_until(lambda: finished(many), 60, "the 40-component mesh")
    assert many_doc["status"] == "failed" and "zero modes dropped" in many_doc["error"], many_doc
    assert many_doc.get("eigenvalues") is None


