"""Repository functions against the real PostgreSQL (rolled back per test), plus SQLite specifics."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from sqlalchemy import event, func, select
from sqlalchemy.exc import IntegrityError

from service.config import Settings
from service.spectrum import Spectrum as SpectrumValue
from service.storage import repository as repo
from service.storage.db import (
    backend_name,
    make_engine,
    normalize_url,
    session_scope,
    upgrade,
)
from service.storage.models import Descriptor, Mesh, Spectrum
from tests.helpers import unique_name

pytestmark = pytest.mark.services


class _Params:
    """A stand-in with DescriptorParams' fields (the repository only reads them)."""

    def __init__(self, kind, K, T):
        self.kind, self.K, self.T, self.hks_c, self.wks_sigma = kind, K, T, "4pi2", "paper"
        self.key = f"{kind}/K{K}/T{T}/x"


def _spectrum(n=7, k=4, seed=0) -> SpectrumValue:
    rng = np.random.default_rng(seed)
    return SpectrumValue(np.sort(rng.random(k)) + 0.1, rng.standard_normal((n, k)), rng.random(n) + 0.5, "dense", 0.01)


@pytest.fixture()
def dataset(db_session):
    return repo.get_or_create_dataset(db_session, unique_name("storage"))


def test_duplicate_upload_is_detected_within_a_dataset_only(db_session, dataset):
    first = repo.add_mesh(db_session, dataset, b"OFF same bytes", name="a.off", fmt="off", label="x")
    with pytest.raises(repo.DuplicateMeshError) as info:
        repo.add_mesh(db_session, dataset, b"OFF same bytes", name="b.off", fmt="OFF")
    assert info.value.existing_id == first.id and info.value.code == "duplicate_mesh"
    assert "a.off" in info.value.detail
    # the failed insert must not poison the session: more work goes on
    second = repo.add_mesh(db_session, dataset, b"OFF other bytes", name="b.off", fmt=".OFF")
    assert (first.position, second.position, second.format) == (0, 1, "off")
    other = repo.get_or_create_dataset(db_session, unique_name("other"))
    assert repo.add_mesh(db_session, other, b"OFF same bytes", name="a.off", fmt="off").position == 0


def test_unique_sha_constraint_holds_even_without_the_check(db_session, dataset):
    mesh = repo.add_mesh(db_session, dataset, b"bytes", name="a", fmt="off")
    db_session.add(Mesh(dataset_id=dataset.id, name="b", sha256=mesh.sha256, format="off", data=b"bytes", position=5))
    with pytest.raises(IntegrityError):
        db_session.flush()


def test_list_meshes_filters_and_paginates(db_session, dataset):
    ids = [repo.add_mesh(db_session, dataset, bytes([i]) * 3, name=f"m{i}", fmt="off",
                         label="cat" if i % 2 else "dog").id for i in range(7)]
    repo.set_mesh_status(db_session, ids[3], "failed", error="bad", error_code="parse_error")
    page, total = repo.list_meshes(db_session, dataset_id=dataset.id, offset=2, limit=3)
    assert total == 7 and [m.id for m in page] == ids[2:5]
    cats, n_cats = repo.list_meshes(db_session, dataset_id=dataset.id, label="cat")
    assert n_cats == 3 and all(m.label == "cat" for m in cats)
    failed, n_failed = repo.list_meshes(db_session, dataset_id=dataset.id, status="failed")
    assert n_failed == 1 and failed[0].error == "bad" and failed[0].error_code == "parse_error"
    with pytest.raises(ValueError):
        repo.list_meshes(db_session, status="exploded")
    assert repo.dataset_status_counts(db_session, dataset.id) == {"queued": 6, "computing": 0, "done": 0, "failed": 1}


def test_spectrum_round_trip_and_one_row_per_kmax(db_session, dataset):
    mesh = repo.add_mesh(db_session, dataset, b"m", name="m", fmt="off")
    spectrum = _spectrum()
    repo.save_spectrum(db_session, mesh.id, spectrum, k_max=4)
    repo.save_spectrum(db_session, mesh.id, _spectrum(seed=1), k_max=4)  # a rerun replaces, never adds
    count = db_session.scalar(select(func.count()).select_from(Spectrum).where(Spectrum.mesh_id == mesh.id))
    assert count == 1
    back = repo.load_spectrum(db_session, mesh.id, 4)
    again = _spectrum(seed=1)
    np.testing.assert_array_equal(back.eigenvalues, again.eigenvalues)  # float64: exact
    np.testing.assert_array_equal(back.mass, again.mass)
    assert back.eigenvectors.shape == (7, 4)
    np.testing.assert_allclose(back.eigenvectors, again.eigenvectors, rtol=1e-6)  # float32 storage
    assert not np.array_equal(back.eigenvectors, again.eigenvectors.astype(np.float32).astype(np.float64) + 1)
    with pytest.raises(repo.NotFoundError):
        repo.load_spectrum(db_session, mesh.id, 99)
    with pytest.raises(ValueError, match="inconsistent"):
        bad = SimpleNamespace(eigenvalues=np.ones(3), eigenvectors=np.ones((7, 4)), mass=np.ones(7), solver="x",
                              seconds=0.0)
        repo.save_spectrum(db_session, mesh.id, bad, k_max=4)


def test_bulk_descriptor_load_is_one_query_in_position_order(db_session, pg_engine, dataset):
    params = [_Params("HKS", 10, 4), _Params("WKS", 10, 4)]
    rng = np.random.default_rng(3)
    expected = {p.key: [] for p in params}
    ids = []
    for i in range(5):
        mesh = repo.add_mesh(db_session, dataset, f"mesh {i}".encode(), name=f"m{i}", fmt="off", label=f"c{i % 2}")
        ids.append(mesh.id)
        if i == 4:  # a queued mesh without descriptors: excluded
            continue
        vectors = {p: rng.standard_normal(8) for p in params}
        repo.save_descriptors(db_session, mesh.id, vectors)
        repo.save_descriptors(db_session, mesh.id, vectors)  # idempotent
        repo.set_mesh_status(db_session, mesh.id, "done")
        for p in params:
            expected[p.key].append(vectors[p])
    db_session.flush()

    statements = []
    listener = lambda *args: statements.append(args[2])  # noqa: E731
    event.listen(pg_engine, "before_cursor_execute", listener)
    try:
        bulk = repo.load_descriptor_matrices(db_session, dataset.id, [p.key for p in params])
    finally:
        event.remove(pg_engine, "before_cursor_execute", listener)
    assert len(statements) == 1
    assert bulk.mesh_ids == ids[:4] and bulk.positions == [0, 1, 2, 3] and bulk.labels == ["c0", "c1", "c0", "c1"]
    for p in params:
        np.testing.assert_array_equal(bulk.matrices[p.key], np.array(expected[p.key]))
    assert db_session.scalar(select(func.count()).select_from(Descriptor).where(Descriptor.mesh_id.in_(ids))) == 8
    with pytest.raises(ValueError, match="shape"):
        repo.save_descriptors(db_session, ids[0], {params[0]: np.zeros(5)})


def test_meshes_to_compute_finds_queued_and_incomplete(db_session, dataset):
    params = [_Params("HKS", 10, 4), _Params("WKS", 10, 4)]
    a, b, c, d = (repo.add_mesh(db_session, dataset, bytes([i]), name=str(i), fmt="off") for i in range(4))
    for mesh in (a, b):
        repo.set_mesh_status(db_session, mesh.id, "done")
    repo.save_descriptors(db_session, a.id, {p: np.zeros(8) for p in params})
    repo.save_descriptors(db_session, b.id, {params[0]: np.zeros(8)})  # missing WKS
    repo.set_mesh_status(db_session, d.id, "failed", error="x")
    keys = [p.key for p in params]
    assert repo.meshes_to_compute(db_session, dataset.id, keys) == [b.id, c.id]
    assert repo.meshes_to_compute(db_session, dataset.id, keys, statuses=["queued", "failed"]) == [b.id, c.id, d.id]


def test_delete_mesh_removes_what_was_derived(db_session, dataset):
    mesh = repo.add_mesh(db_session, dataset, b"x", name="x", fmt="off")
    repo.save_spectrum(db_session, mesh.id, _spectrum(), k_max=4)
    repo.save_descriptors(db_session, mesh.id, {_Params("HKS", 4, 2): np.ones(4)})
    repo.delete_mesh(db_session, mesh.id)
    assert db_session.scalar(select(func.count()).select_from(Spectrum).where(Spectrum.mesh_id == mesh.id)) == 0
    assert db_session.scalar(select(func.count()).select_from(Descriptor).where(Descriptor.mesh_id == mesh.id)) == 0
    with pytest.raises(repo.NotFoundError):
        repo.delete_mesh(db_session, mesh.id)


def test_analysis_results_and_figures(db_session, dataset):
    analysis = repo.create_analysis(db_session, dataset, {"K": 100, "T": 32})
    analysis.results = {"retrieval": {"HKS": {"mAP": 0.5}}, "nested": [1, 2.5, None]}
    repo.set_analysis_progress(db_session, analysis.id, stage="retrieval", progress=1.7)
    repo.replace_figures(db_session, analysis.id, {"a.png": b"\x89PNG1", "b.png": b"\x89PNG2"})
    repo.replace_figures(db_session, analysis.id, {"a.png": b"\x89PNG3"})
    db_session.flush()
    db_session.expire_all()
    back = repo.require_analysis(db_session, analysis.id)
    assert back.results["nested"] == [1, 2.5, None] and back.progress == 1.0 and back.stage == "retrieval"
    assert repo.figure_names(db_session, analysis.id) == ["a.png"]
    assert repo.figure_png(db_session, analysis.id, "a.png") == b"\x89PNG3"


def test_api_keys_store_only_a_hash(db_session):
    name = unique_name("key")
    row, plaintext = repo.create_api_key(db_session, name)
    assert row.key_hash == repo.hash_api_key(plaintext) and plaintext not in (row.key_hash, row.prefix)
    assert row.prefix == plaintext[:8]
    assert repo.find_active_api_key(db_session, plaintext).id == row.id
    with pytest.raises(repo.DuplicateNameError):
        repo.create_api_key(db_session, name)
    repo.revoke_api_key(db_session, name)
    assert repo.find_active_api_key(db_session, plaintext) is None
    assert repo.find_active_api_key(db_session, plaintext + "x") is None


def test_url_normalisation():
    assert normalize_url("postgres://u:p@h/db") == "postgresql+psycopg://u:p@h/db"
    assert normalize_url("postgresql://h/db") == "postgresql+psycopg://h/db"
    assert normalize_url("postgresql+psycopg2://h/db") == "postgresql+psycopg://h/db"
    assert normalize_url("sqlite:///x.db") == "sqlite:///x.db"
    assert backend_name("postgres://h/db") == "postgresql" and backend_name("sqlite://") == "sqlite"


def test_sqlite_enforces_cascades(tmp_path):
    settings = Settings(database_url=f"sqlite:///{tmp_path / 'c.db'}")
    upgrade(settings)
    with session_scope(settings) as session:
        ds = repo.get_or_create_dataset(session, "d")
        mesh = repo.add_mesh(session, ds, b"x", name="x", fmt="off")
        repo.save_spectrum(session, mesh.id, _spectrum(), k_max=4)
    engine = make_engine(settings.database_url)
    with engine.begin() as conn:  # a raw DELETE relies on ON DELETE CASCADE, i.e. on PRAGMA foreign_keys
        conn.exec_driver_sql("DELETE FROM datasets")
        assert conn.exec_driver_sql("SELECT count(*) FROM spectra").scalar() == 0
    engine.dispose()
