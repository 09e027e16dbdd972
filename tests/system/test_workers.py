"""Mesh tasks on a REAL Celery worker (Redis broker, PostgreSQL), and the local pool on SQLite.

Bad meshes end ``failed`` with their reason without stopping the others; a worker SIGKILLed in the middle
of a mesh leaves that mesh recomputed by the next worker with exactly one spectrum row.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from sqlalchemy import func, select

from service.config import Settings
from service.pipeline import compute_mesh, descriptor_grid, descriptor_keys, required_k_max
from service.storage import repository as repo
from service.storage.db import session_scope
from service.storage.models import Descriptor, Spectrum
from tests.helpers import ellipsoid_off, off_bytes, unique_name
from workers.dispatch import submit_meshes, wait_for_meshes
from workers.tasks import compute_mesh_job

pytestmark = pytest.mark.services

def _nan_sphere() -> bytes:
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=2)
    vertices = sphere.vertices.copy()
    vertices[5, 0] = np.nan
    return off_bytes(vertices, sphere.faces)


BAD_MESHES = {  # name -> (bytes, expected error code)
    "garbage.off": (b"\x00\x01 this is not a mesh \xff" * 4, None),
    "nan.off": (_nan_sphere(), "non_finite_coordinates"),
    "tiny.off": (b"OFF\n4 4 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 2\n3 0 1 3\n3 0 2 3\n3 1 2 3\n",
                 "too_few_vertices"),
}


def _count(session, model, mesh_id) -> int:
    return session.scalar(select(func.count()).select_from(model).where(model.mesh_id == mesh_id))


def _ingest(settings, files: dict[str, bytes], label="c") -> tuple[str, dict[str, int]]:
    name = unique_name("w")
    with session_scope(settings) as session:
        ds = repo.get_or_create_dataset(session, name)
        ids = {n: repo.add_mesh(session, ds, data, name=n, fmt="off", label=label).id for n, data in files.items()}
    return name, ids


def test_celery_worker_computes_good_meshes_and_fails_bad_ones(celery_settings, start_worker):
    good = {f"e{i}.off": ellipsoid_off((1, 1 + 0.2 * i, 1), seed=i) for i in range(3)}
    _, ids = _ingest(celery_settings, {**good, **{n: b for n, (b, _) in BAD_MESHES.items()}})
    start_worker(concurrency=2)
    statuses = submit_meshes(list(ids.values()), settings=celery_settings, progress=False, timeout=60)

    assert {n: statuses[i] for n, i in ids.items()} == {**dict.fromkeys(good, "done"),
                                                       **dict.fromkeys(BAD_MESHES, "failed")}
    grid = descriptor_grid(celery_settings.k, celery_settings.t)
    with session_scope(celery_settings) as session:
        for name, (_, code) in BAD_MESHES.items():
            mesh = repo.require_mesh(session, ids[name])
            assert mesh.error and (code is None or mesh.error_code == code), (mesh.error_code, mesh.error)
            assert _count(session, Spectrum, mesh.id) == 0
        for name, data in good.items():
            mesh = repo.require_mesh(session, ids[name])
            assert (mesh.n_vertices, mesh.n_faces) == (162, 320) and mesh.error is None
            assert _count(session, Spectrum, mesh.id) == 1
            # the worker's descriptors equal the in-memory path on the same bytes
            expected = compute_mesh(data, "off", k_max=required_k_max(grid, celery_settings), hks_c="4pi2",
                                    grid=grid, settings=celery_settings).descriptors
            bulk = {row.key: np.frombuffer(row.vector) for row in
                    session.scalars(select(Descriptor).where(Descriptor.mesh_id == mesh.id))}
            assert set(bulk) == {p.key for p in expected}
            for params, vector in expected.items():
                np.testing.assert_allclose(bulk[params.key], vector, rtol=1e-10, atol=1e-13)


def test_sigkilled_worker_mid_mesh_is_recomputed_once(celery_settings, start_worker):
    # 2,562 vertices: ~0.5 s of eigensolve, ample time to catch it computing and kill the worker
    _, ids = _ingest(celery_settings, {"big.off": ellipsoid_off(subdivisions=4, seed=7)})
    mesh_id = ids["big.off"]
    first = start_worker()
    submit_meshes([mesh_id], settings=celery_settings, wait=False)
    deadline = time.monotonic() + 30
    while True:
        with session_scope(celery_settings) as session:
            if repo.require_mesh(session, mesh_id).status == "computing":
                break
        assert time.monotonic() < deadline, first.log()
        time.sleep(0.01)
    first.kill()
    with session_scope(celery_settings) as session:  # killed mid-mesh: nothing written
        assert repo.require_mesh(session, mesh_id).status == "computing"
        assert _count(session, Spectrum, mesh_id) == 0

    second = start_worker()  # the unacknowledged message comes back after the visibility timeout
    try:
        statuses = wait_for_meshes([mesh_id], settings=celery_settings, progress=False, timeout=60)
    except TimeoutError as exc:
        raise AssertionError(f"not redelivered:\n{first.log()}\n---\n{second.log()}") from exc
    assert statuses[mesh_id] == "done", second.log()
    with session_scope(celery_settings) as session:
        assert _count(session, Spectrum, mesh_id) == 1
        # HKS and WKS per (K, T) of the grid, SIHKS and ShapeDNA per K (issue 11)
        assert _count(session, Descriptor, mesh_id) == len(
            descriptor_keys(descriptor_grid(celery_settings.k, celery_settings.t), "4pi2"))


def test_job_is_idempotent_and_reuses_stored_spectrum(tmp_path):
    settings = Settings(database_url=f"sqlite:///{tmp_path / 'i.db'}", workers=1)
    from service.storage.db import upgrade

    upgrade(settings)
    _, ids = _ingest(settings, {"a.off": ellipsoid_off(seed=1)})
    mesh_id = ids["a.off"]
    assert compute_mesh_job(mesh_id, settings=settings) == "done"
    with session_scope(settings) as session:
        spectrum_row = session.scalar(select(Spectrum).where(Spectrum.mesh_id == mesh_id))
        first_created = spectrum_row.created_at
        n_desc = _count(session, Descriptor, mesh_id)
        # simulate a crash after the commit but before the acknowledgement: the task runs again
        repo.set_mesh_status(session, mesh_id, "computing")
    assert compute_mesh_job(mesh_id, settings=settings) == "done"
    # a new HKS constant needs new HKS descriptors only, derived from the stored spectrum
    assert compute_mesh_job(mesh_id, settings=settings, hks_c="4ln10") == "done"
    with session_scope(settings) as session:
        rows = list(session.scalars(select(Spectrum).where(Spectrum.mesh_id == mesh_id)))
        assert len(rows) == 1 and rows[0].created_at == first_created  # never recomputed
        # only the HKS keys are new (one per (K, T) of the grid); WKS, SIHKS and ShapeDNA do not depend on c
        assert _count(session, Descriptor, mesh_id) == n_desc + len(descriptor_grid(settings.k, settings.t))


def test_local_pool_on_sqlite_runs_meshes_in_processes(tmp_path):
    settings = Settings(database_url=f"sqlite:///{tmp_path / 'l.db'}", workers=2)
    from service.storage.db import upgrade

    upgrade(settings)
    files = {f"s{i}.off": ellipsoid_off((1, 1, 1 + 0.3 * i), seed=i) for i in range(3)}
    files["bad.off"] = BAD_MESHES["garbage.off"][0]
    _, ids = _ingest(settings, files)
    statuses = submit_meshes(list(ids.values()), settings=settings, progress=False)
    assert statuses == {i: ("failed" if n == "bad.off" else "done") for n, i in ids.items()}
    with session_scope(settings) as session:
        assert repo.require_mesh(session, ids["bad.off"]).error
        assert all(_count(session, Spectrum, ids[n]) == 1 for n in files if n != "bad.off")


def test_celery_reliability_settings(celery_env):
    from workers.celery_app import app, visibility_timeout

    conf = app.conf
    assert conf.task_acks_late and conf.task_reject_on_worker_lost and conf.worker_prefetch_multiplier == 1
    assert conf.broker_transport_options["visibility_timeout"] > conf.task_time_limit > conf.task_soft_time_limit
    assert conf.task_default_queue == celery_env.queue
    assert visibility_timeout(Settings(task_time_limit=3600)) > 3600


def test_local_pool_processes_are_not_forked_from_the_calling_process(tmp_path):
    """The caller may run threads (the API's job thread); a fork from it could copy a lock another thread holds.
    Then the pool's processes come from the forkserver (their parent is not the caller), and a run started from a
    thread while another thread holds a lock finishes; a single-threaded caller (the CLI) forks."""
    import os
    import threading
    from concurrent.futures import ProcessPoolExecutor

    from workers import local

    assert local._pool_context(threaded=False).get_start_method() == "fork"
    context = local._pool_context(threaded=True)
    assert context.get_start_method() == "forkserver"
    with ProcessPoolExecutor(max_workers=1, mp_context=context) as pool:
        assert pool.submit(os.getppid).result(timeout=120) != os.getpid()

    settings = Settings(database_url=f"sqlite:///{tmp_path / 't.db'}", workers=2)
    from service.storage.db import upgrade

    upgrade(settings)
    _, ids = _ingest(settings, {f"t{i}.off": ellipsoid_off((1, 1 + 0.2 * i, 1), seed=i) for i in range(3)})
    held, release = threading.Lock(), threading.Event()

    def holder():
        with held:
            release.wait(120)

    threading.Thread(target=holder, daemon=True).start()
    result: dict = {}
    runner = threading.Thread(target=lambda: result.update(submit_meshes(list(ids.values()), settings=settings,
                                                                        progress=False)))
    runner.start()
    runner.join(180)
    release.set()
    assert not runner.is_alive() and set(result.values()) == {"done"}, result


def test_the_report_mesh_provider_draws_the_analysis_k_and_t(tmp_path):
    """Figure 6's per-vertex WKS is computed at the analysis' own K and T (not the server's defaults)."""
    from service.descriptors import DescriptorParams, per_vertex
    from service.storage.db import upgrade
    from workers.tasks import make_mesh_provider

    settings = Settings(database_url=f"sqlite:///{tmp_path / 'p.db'}", workers=1)
    upgrade(settings)
    name, ids = _ingest(settings, {"a.off": ellipsoid_off(seed=3)}, label="c")
    assert compute_mesh_job(ids["a.off"], settings=settings) == "done"
    with session_scope(settings) as session:
        dataset_id = repo.require_dataset(session, name).id
        spectrum = repo.load_spectrum(session, ids["a.off"])
    mesh, wks = make_mesh_provider(settings, dataset_id, K=50, T=16)("c")
    assert wks.shape == (mesh.n_vertices, 16)
    np.testing.assert_allclose(wks, per_vertex(spectrum, DescriptorParams("WKS", 50, 16)), rtol=1e-12)
    assert make_mesh_provider(settings, dataset_id)("c")[1].shape[1] == settings.t  # default: the server's T
