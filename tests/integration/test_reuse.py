"""A mesh whose bytes (sha256) are already computed in ANY dataset with the same k_max, Laplacian and repair policy
gets that spectrum and its descriptors copied instead of a new eigen solve (workers/tasks.py ``_reuse``,
``repository.copy_computation``), on the real PostgreSQL with the embedded pool.

The evidence that no solve happened: the source's stored spectrum is marked (its ``solver`` is replaced by a
sentinel no solver records); a solve would store the solver it used, a copy the sentinel.
"""

from __future__ import annotations

import uuid
from dataclasses import replace

import numpy as np
import pytest

pytestmark = pytest.mark.services
SENTINEL = "sentinel-not-a-solver"


@pytest.fixture()
def folder(tmp_path):
    """Three labelled 642-vertex meshes (more than K_max + 1 vertices) and labels.csv, with bytes no earlier run
    stored (the test database persists, and a copy may come from any dataset): the seed is new each run."""
    import trimesh

    rng = np.random.default_rng(uuid.uuid4().int % 2**63)
    sphere = trimesh.creation.icosphere(subdivisions=3)
    (tmp_path / "meshes").mkdir()
    rows = []
    for i in range(3):
        V = sphere.vertices * (1.0, 1.0 + 0.25 * i, 1.0) + rng.normal(scale=1e-3, size=sphere.vertices.shape)
        trimesh.Trimesh(V, sphere.faces, process=False).export(tmp_path / "meshes" / f"m{i}.off")
        rows.append(f"meshes/m{i}.off,{'ab'[i % 2]}")
    (tmp_path / "labels.csv").write_text("file,class\n" + "\n".join(rows) + "\n")
    return tmp_path


def _meshes(settings, name):
    from service.storage import repository as repo
    from service.storage.db import session_scope

    with session_scope(settings) as session:
        ds = repo.require_dataset(session, name)
        meshes, _ = repo.list_meshes(session, dataset_id=ds.id, limit=None)
        out = []
        for m in meshes:
            spectrum = repo.load_spectrum(session, m.id) if m.status == "done" else None
            out.append({"id": m.id, "sha256": m.sha256, "status": m.status, "n_vertices": m.n_vertices,
                        "area": m.area, "spectrum": spectrum, "keys": repo.descriptor_keys(session, m.id)})
        return out


def _mark_sources(settings, meshes):
    from service.storage import repository as repo
    from service.storage.db import session_scope

    with session_scope(settings) as session:
        for m in meshes:
            row = repo.load_spectrum(session, m["id"])
            repo.save_spectrum(session, m["id"], replace(row, solver=SENTINEL), k_max=row.k)


def test_the_same_bytes_in_a_new_dataset_are_copied_not_solved(pg_settings, folder):
    from service.usecases import compute_dataset, ingest_dataset
    from workers.dispatch import dispatcher

    first, second = f"reuse-a-{uuid.uuid4().hex[:6]}", f"reuse-b-{uuid.uuid4().hex[:6]}"
    work = dispatcher(pg_settings)
    ingest_dataset(folder, dataset=first, settings=pg_settings)
    assert compute_dataset(work, first, settings=pg_settings, progress=False).failed == 0
    sources = _meshes(pg_settings, first)
    assert all(m["status"] == "done" and m["spectrum"].solver != SENTINEL for m in sources)
    _mark_sources(pg_settings, sources)

    ingest_dataset(folder, dataset=second, settings=pg_settings)
    summary = compute_dataset(work, second, settings=pg_settings, progress=False)
    assert summary.submitted == 3 and summary.failed == 0
    copies = _meshes(pg_settings, second)
    by_sha = {m["sha256"]: m for m in sources}
    for copy in copies:
        source = by_sha[copy["sha256"]]
        assert copy["id"] != source["id"] and copy["status"] == "done"
        assert copy["spectrum"].solver == SENTINEL  # copied: a solve records its own solver
        assert copy["spectrum"].seconds == source["spectrum"].seconds
        np.testing.assert_array_equal(copy["spectrum"].eigenvalues, source["spectrum"].eigenvalues)
        np.testing.assert_array_equal(copy["spectrum"].eigenvectors, source["spectrum"].eigenvectors)
        assert copy["keys"] == source["keys"] and copy["keys"]
        assert (copy["n_vertices"], copy["area"]) == (source["n_vertices"], source["area"])


def test_other_parameters_are_solved_again(pg_settings, folder):
    """A different Laplacian is a different spectrum: no copy across it."""
    from service.usecases import compute_dataset, ingest_dataset
    from workers.dispatch import dispatcher

    first, robust = f"reuse-c-{uuid.uuid4().hex[:6]}", f"reuse-r-{uuid.uuid4().hex[:6]}"
    work = dispatcher(pg_settings)
    ingest_dataset(folder, dataset=first, settings=pg_settings)
    compute_dataset(work, first, settings=pg_settings, progress=False)
    _mark_sources(pg_settings, _meshes(pg_settings, first))
    ingest_dataset(folder, dataset=robust, settings=pg_settings, laplacian="robust")
    assert compute_dataset(work, robust, settings=pg_settings, progress=False).failed == 0
    assert all(m["spectrum"].solver != SENTINEL for m in _meshes(pg_settings, robust))


def test_the_mesh_job_copies_too(pg_settings, folder):
    """The Celery path: the mesh job's claim (workers/tasks.py) copies instead of handing out a solve."""
    from service.usecases import compute_dataset, ingest_dataset
    from workers.dispatch import dispatcher
    from workers.tasks import claim_meshes

    first, second = f"reuse-j-{uuid.uuid4().hex[:6]}", f"reuse-k-{uuid.uuid4().hex[:6]}"
    ingest_dataset(folder, dataset=first, settings=pg_settings)
    compute_dataset(dispatcher(pg_settings), first, settings=pg_settings, progress=False)
    _mark_sources(pg_settings, _meshes(pg_settings, first))
    ingest_dataset(folder, dataset=second, settings=pg_settings)
    ids = [m["id"] for m in _meshes(pg_settings, second)]
    assert claim_meshes(ids, settings=pg_settings) == [None, None, None]  # nothing left to compute
    assert all(m["status"] == "done" and m["spectrum"].solver == SENTINEL for m in _meshes(pg_settings, second))
