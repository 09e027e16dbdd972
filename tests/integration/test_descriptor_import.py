"""Imported descriptor matrices: the .npz checks, the CLI and the API, replacement, matching and the loader.

Every bad input of issue 11 is produced as a real file and sent through the API (a problem document with its
``code``) and the CLI code path (the typed error); each time the dataset must be exactly as before: the earlier
set of the same NAME intact, no shape added.
"""

from __future__ import annotations

import io
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner

from service import errors
from service.descriptor_files import read_descriptor_file, validate_descriptor_arrays
from tests.helpers import REPO, ellipsoid_off, new_dataset, unique_name

pytestmark = pytest.mark.services


def npz_bytes(**arrays) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def good_arrays(n: int = 12, d: int = 8, seed: int = 0, prefix: str = "s") -> dict:
    rng = np.random.default_rng(seed)
    return {"names": np.array([f"{prefix}{i}" for i in range(n)]),
            "labels": np.array([f"c{i % 3}" for i in range(n)]),
            "X": rng.random((n, d))}


def _bad_files() -> dict[str, tuple[bytes, str, str]]:
    """case -> (file bytes, NAME, expected code). Each is one bad input of the issue (plus dtype cases)."""
    g = good_arrays()
    nan_X = g["X"].copy()
    nan_X[3, 2] = np.nan
    inf_X = g["X"].copy()
    inf_X[0, 0] = np.inf
    npy = io.BytesIO()
    np.save(npy, g["X"])
    return {
        "not_npz_text": (b"names,labels\na,b\n", "MINE", "descriptor_not_npz"),
        "not_npz_npy": (npy.getvalue(), "MINE", "descriptor_not_npz"),
        "missing_names": (npz_bytes(labels=g["labels"], X=g["X"]), "MINE", "descriptor_missing_array"),
        "missing_labels": (npz_bytes(names=g["names"], X=g["X"]), "MINE", "descriptor_missing_array"),
        "missing_X": (npz_bytes(names=g["names"], labels=g["labels"]), "MINE", "descriptor_missing_array"),
        "length_mismatch": (npz_bytes(names=g["names"][:-1], labels=g["labels"], X=g["X"]), "MINE",
                            "descriptor_length_mismatch"),
        "duplicate_names": (npz_bytes(names=np.array(["a", "b"] * 6), labels=g["labels"], X=g["X"]), "MINE",
                            "descriptor_duplicate_names"),
        "nan": (npz_bytes(names=g["names"], labels=g["labels"], X=nan_X), "MINE", "descriptor_non_finite"),
        "inf": (npz_bytes(names=g["names"], labels=g["labels"], X=inf_X), "MINE", "descriptor_non_finite"),
        "odd_d_without_scales": (npz_bytes(names=g["names"], labels=g["labels"], X=g["X"][:, :7]), "MINE",
                                 "descriptor_odd_dimension"),
        "scales_negative": (npz_bytes(**g, scales=np.array([0, 1, 2, 3, -1, 1, 2, 3])), "MINE",
                            "descriptor_bad_scales"),
        "scales_beyond_n_scales": (npz_bytes(**g, scales=np.array([0, 1, 2, 3, 4, 1, 2, 3]), n_scales=4), "MINE",
                                   "descriptor_bad_scales"),
        "scales_wrong_length": (npz_bytes(**g, scales=np.array([0, 1, 2, 3])), "MINE", "descriptor_bad_scales"),
        "scales_not_integers": (npz_bytes(**g, scales=np.arange(8) / 2.0), "MINE", "descriptor_bad_scales"),
        "scale_without_dimension": (npz_bytes(**g, scales=np.array([0, 0, 2, 2, 3, 3, 0, 2])), "MINE",
                                    "descriptor_empty_scale"),
        "one_shape": (npz_bytes(names=g["names"][:1], labels=g["labels"][:1], X=g["X"][:1]), "MINE",
                      "descriptor_too_few_shapes"),
        "X_integers": (npz_bytes(names=g["names"], labels=g["labels"], X=np.ones((12, 8), dtype=np.int64)), "MINE",
                       "descriptor_bad_array"),
        "X_one_dimensional": (npz_bytes(names=g["names"], labels=g["labels"], X=np.ones(12)), "MINE",
                              "descriptor_bad_array"),
        "names_pickled_objects": (npz_bytes(names=np.array([f"s{i}" for i in range(12)], dtype=object),
                                            labels=g["labels"], X=g["X"]), "MINE", "descriptor_bad_array"),
        "reserved_HKS": (npz_bytes(**g), "HKS", "descriptor_reserved_name"),
        "reserved_wks_lowercase": (npz_bytes(**g), "wks", "descriptor_reserved_name"),
        "reserved_SIHKS": (npz_bytes(**g), "SIHKS", "descriptor_reserved_name"),
        "reserved_ShapeDNA": (npz_bytes(**g), "ShapeDNA", "descriptor_reserved_name"),
        "name_with_slash": (npz_bytes(**g), "HKS/K100/T32/c=4pi2", "descriptor_name_invalid"),
    }


BAD_FILES = _bad_files()


# ------------------------------------------------------------------------------------------------ the format


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_every_bad_file_is_a_typed_error(case):
    data, name, code = BAD_FILES[case]
    from service.descriptor_files import check_set_name

    with pytest.raises(errors.DescriptorImportError) as caught:
        check_set_name(name)
        read_descriptor_file(data)
    assert caught.value.code == code, caught.value.detail
    assert caught.value.http_status == 422


def test_file_over_the_limit_is_413():
    data = npz_bytes(**good_arrays())
    with pytest.raises(errors.DescriptorFileTooLargeError) as caught:
        read_descriptor_file(data, max_bytes=len(data) - 1)
    assert caught.value.code == "file_too_large" and caught.value.http_status == 413
    assert read_descriptor_file(data, max_bytes=len(data)).n_shapes == 12


def test_default_layout_is_the_pooled_one_and_float32_is_accepted():
    g = good_arrays(d=10)
    checked = read_descriptor_file(npz_bytes(names=g["names"], labels=g["labels"], X=g["X"].astype(np.float32)))
    assert checked.pooled_default and checked.n_scales == 5
    assert checked.scales.tolist() == [0, 1, 2, 3, 4, 0, 1, 2, 3, 4]
    assert checked.X.dtype == np.float32 and np.array_equal(checked.X, g["X"].astype(np.float32))  # no copy
    explicit = read_descriptor_file(npz_bytes(**g, scales=np.array([2, 2, 1, 1, 0, 0, 0, 1, 2, 2])))
    assert explicit.n_scales == 3 and not explicit.pooled_default


# ------------------------------------------------------------------------------------------------ repository


def _dataset(session):
    from service.storage import repository as repo

    return repo.get_or_create_dataset(session, unique_name("desc"))


def test_names_match_stored_meshes_others_become_descriptor_only_shapes(db_session):
    from service.storage import repository as repo
    from service.storage.models import Descriptor, Mesh

    ds = _dataset(db_session)
    first = repo.add_mesh(db_session, ds, ellipsoid_off(seed=1), name="m1.off", fmt="off", label="cats")
    second = repo.add_mesh(db_session, ds, ellipsoid_off(seed=2), name="m2.off", fmt="off", label="dogs")
    version = repo.dataset_version(db_session, ds.id)
    X = np.arange(24, dtype=np.float64).reshape(3, 8)
    stats: dict = {}
    row = repo.import_descriptor_set(db_session, ds, "MINE", ["new1", "m2.off", "m1.off"], ["birds", "", "x"], X,
                                     stats=stats)
    assert (row.n_shapes, row.n_dims, row.n_scales, row.source) == (3, 8, 4, "import")
    assert stats == {"matched": 2, "created": 1, "removed": 0, "replaced": False}
    assert repo.dataset_version(db_session, ds.id) > version
    new = db_session.query(Mesh).filter_by(dataset_id=ds.id, name="new1").one()
    assert (new.data, new.format, new.sha256, new.status, new.label) == (None, None, None, "done", "birds")
    assert new.position == 2  # after the stored meshes
    # the stored meshes keep their own label and get the descriptor attached
    assert db_session.get(Mesh, first.id).label == "cats"
    vec = db_session.query(Descriptor).filter_by(mesh_id=second.id, key="MINE").one()
    assert vec.kind == "import" and np.array_equal(np.frombuffer(vec.vector), X[1])

    m = repo.load_descriptor_set_matrix(db_session, ds.id, "MINE")
    assert m.names == ["m1.off", "m2.off", "new1"]  # position order, not file order
    assert m.mesh_ids.tolist() == [first.id, second.id, new.id] and m.positions.tolist() == [0, 1, 2]
    assert m.labels == ["cats", "dogs", "birds"]
    assert np.array_equal(m.X, X[[2, 1, 0]])
    assert m.scales.tolist() == [0, 1, 2, 3, 0, 1, 2, 3]
    # compute never picks a shape without a file
    assert repo.meshes_to_compute(db_session, ds.id, ["HKS/K100/T32/c=4pi2"]) == [first.id, second.id]


def test_replacing_a_name_keeps_named_shapes_and_drops_the_others(db_session):
    from service.storage import repository as repo

    ds = _dataset(db_session)
    g = good_arrays(n=10)
    repo.import_descriptor_set(db_session, ds, "MINE", g["names"], g["labels"], g["X"])
    repo.import_descriptor_set(db_session, ds, "OTHER", g["names"][:2], g["labels"][:2], g["X"][:2, :4])
    before = repo.load_descriptor_set_matrix(db_session, ds.id, "MINE")
    names = np.concatenate([g["names"][:5], ["t0", "t1"]])
    X = np.random.default_rng(5).random((7, 6))
    stats: dict = {}
    row = repo.import_descriptor_set(db_session, ds, "MINE", names, ["c0"] * 7, X,
                                     scales=np.array([0, 0, 1, 1, 2, 2]), stats=stats)
    assert (row.n_shapes, row.n_dims, row.n_scales) == (7, 6, 3)
    # s5..s9 are described by nothing any more: removed; s0, s1 also carry OTHER, s0..s4 are named again
    assert stats == {"matched": 5, "created": 2, "removed": 5, "replaced": True}
    after = repo.load_descriptor_set_matrix(db_session, ds.id, "MINE")
    assert after.names == list(names)
    assert after.mesh_ids[:5].tolist() == before.mesh_ids[:5].tolist()  # same shapes, same ids
    assert after.positions[5:].tolist() == [5, 6]  # next free positions once s5..s9 are gone
    assert np.array_equal(after.X, X) and after.scales.tolist() == [0, 0, 1, 1, 2, 2]
    assert repo.dataset_status_counts(db_session, ds.id)["done"] == 7
    assert [s.name for s in repo.list_descriptor_sets(db_session, ds.id)] == ["MINE", "OTHER"]
    assert repo.load_descriptor_set_matrix(db_session, ds.id, "OTHER").names == ["s0", "s1"]


def test_a_replacement_is_invisible_until_commit_and_a_rollback_keeps_the_old_set(pg_settings):
    """Atomicity against a real concurrent reader: another connection sees the old set while the import's
    transaction is open, the new one after commit; a rolled-back import leaves the old set exactly."""
    from service.storage import repository as repo
    from service.storage.db import session_factory, session_scope

    name = unique_name("atomic")
    g = good_arrays(n=20)
    with session_scope(pg_settings) as session:
        ds = repo.get_or_create_dataset(session, name)
        repo.import_descriptor_set(session, ds, "MINE", g["names"], g["labels"], g["X"])
        dataset_id = ds.id
    new = good_arrays(n=30, seed=9, prefix="n")
    factory = session_factory(pg_settings)
    writer = factory()
    try:
        ds = writer.get(repo.Dataset, dataset_id)
        repo.import_descriptor_set(writer, ds, "MINE", new["names"], new["labels"], new["X"])
        with session_scope(pg_settings) as reader:
            seen = repo.load_descriptor_set_matrix(reader, dataset_id, "MINE")
            assert np.array_equal(seen.X, g["X"]) and seen.names == list(g["names"])
        writer.rollback()
    finally:
        writer.close()
    with session_scope(pg_settings) as reader:
        kept = repo.load_descriptor_set_matrix(reader, dataset_id, "MINE")
        assert np.array_equal(kept.X, g["X"]) and repo.dataset_status_counts(reader, dataset_id)["done"] == 20
    with session_scope(pg_settings) as session:
        repo.import_descriptor_set(session, session.get(repo.Dataset, dataset_id), "MINE", new["names"],
                                   new["labels"], new["X"])
    with session_scope(pg_settings) as reader:
        assert np.array_equal(repo.load_descriptor_set_matrix(reader, dataset_id, "MINE").X, new["X"])
        assert repo.dataset_status_counts(reader, dataset_id)["done"] == 30


def test_loader_of_built_in_families_uses_their_scale_map(db_session):
    from service.descriptors import DescriptorParams
    from service.storage import repository as repo

    ds = _dataset(db_session)
    params = DescriptorParams("HKS", K=100, T=4)
    rng = np.random.default_rng(3)
    vectors = {}
    for i in range(3):
        mesh = repo.add_mesh(db_session, ds, ellipsoid_off(seed=10 + i), name=f"m{i}.off", fmt="off", label="a")
        vectors[mesh.id] = rng.random(8)
        repo.save_descriptors(db_session, mesh.id, {params: vectors[mesh.id]})
        repo.set_mesh_status(db_session, mesh.id, "done")
    by_key = repo.load_descriptor_set_matrix(db_session, ds.id, params.key)
    bare = repo.load_descriptor_set_matrix(db_session, ds.id, "HKS", T=4)
    for m in (by_key, bare):
        assert m.scales.tolist() == [0, 1, 2, 3, 0, 1, 2, 3]
        assert np.array_equal(m.X, np.stack([vectors[i] for i in m.mesh_ids.tolist()]))
        assert m.names == ["m0.off", "m1.off", "m2.off"]
    with pytest.raises(errors.NotFoundError):
        repo.load_descriptor_set_matrix(db_session, ds.id, "NOPE")


def test_sqlite_backend_imports_and_loads_the_same(tmp_path):
    from service.config import Settings
    from service.storage import repository as repo
    from service.storage.db import session_scope, upgrade

    settings = Settings(database_url=f"sqlite:///{tmp_path / 'x.db'}")
    upgrade(settings)
    g = good_arrays(n=9, d=6)
    with session_scope(settings) as session:
        ds = repo.get_or_create_dataset(session, "d")
        repo.add_mesh(session, ds, ellipsoid_off(seed=1), name="s4", fmt="off", label="kept")
        repo.import_descriptor_set(session, ds, "MINE", g["names"], g["labels"], g["X"])
        repo.import_descriptor_set(session, ds, "MINE", g["names"][::-1], g["labels"], g["X"] * 2)
    with session_scope(settings) as session:
        m = repo.load_descriptor_set_matrix(session, 1, "MINE")
        assert m.names[0] == "s4" and m.labels[0] == "kept"
        order = [list(g["names"][::-1]).index(n) for n in m.names]
        assert np.array_equal(m.X, (g["X"] * 2)[order])
        assert m.scales.tolist() == [0, 1, 2, 0, 1, 2]


# ------------------------------------------------------------------------------------------------ CLI


def _stored(settings, dataset: str, name: str):
    from service.storage import repository as repo
    from service.storage.db import session_scope

    with session_scope(settings) as session:
        ds = repo.require_dataset(session, dataset)
        return (repo.load_descriptor_set_matrix(session, ds.id, name),
                repo.dataset_status_counts(session, ds.id)["done"], repo.dataset_version(session, ds.id))


def test_cli_import_list_and_every_bad_file(pg_settings, tmp_path, monkeypatch):
    from cli import cli

    monkeypatch.setenv("DATABASE_URL", pg_settings.database_url)
    dataset = unique_name("cli")
    good = tmp_path / "good.npz"
    good.write_bytes(npz_bytes(**good_arrays()))
    runner = CliRunner()
    result = runner.invoke(cli, ["descriptors", "import", dataset, str(good), "--name", "MINE"])
    assert result.exit_code == 0, result.output
    assert f"imported 'MINE' in dataset '{dataset}': 12 shapes x 8 dims, 4 scales" in result.output
    assert "rows/s" in result.output
    before = _stored(pg_settings, dataset, "MINE")
    for case, (data, name, code) in BAD_FILES.items():
        path = tmp_path / f"{case}.npz"
        path.write_bytes(data)
        result = runner.invoke(cli, ["descriptors", "import", dataset, str(path), "--name", name])
        assert isinstance(result.exception, errors.DescriptorImportError), (case, result.output)
        assert result.exception.code == code, case
        matrix, done, version = _stored(pg_settings, dataset, "MINE")
        assert np.array_equal(matrix.X, before[0].X) and (done, version) == before[1:], case
    listing = runner.invoke(cli, ["descriptors", "list", dataset])
    assert listing.exit_code == 0 and "MINE" in listing.output and " 12 " in listing.output


def test_cli_process_prints_the_code_and_exits_2(pg_settings, tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(BAD_FILES["duplicate_names"][0])
    env = {"DATABASE_URL": pg_settings.database_url, "PATH": "/usr/bin:/bin"}
    proc = subprocess.run([sys.executable, "-m", "cli", "descriptors", "import", unique_name("p"), str(bad),
                           "--name", "MINE"], cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    if "No module named cli.__main__" in proc.stderr:
        proc = subprocess.run([sys.executable, "-c", "from cli import main; main()", "descriptors",
                               "import", unique_name("p"), str(bad), "--name", "MINE"], cwd=REPO, env=env,
                              capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "error [descriptor_duplicate_names]" in proc.stderr and "'a'" in proc.stderr


# ------------------------------------------------------------------------------------------------ API


def post_npz(client, auth, dataset_id: int, data: bytes, name: str | None = "MINE", filename: str = "d.npz"):
    form: dict = {"file": (io.BytesIO(data), filename)}
    if name is not None:
        form["name"] = name
    return client.post(f"/api/v1/datasets/{dataset_id}/descriptors", data=form, headers=auth,
                       content_type="multipart/form-data")


def _api_state(client, dataset_id: int) -> tuple:
    listing = client.get(f"/api/v1/datasets/{dataset_id}/descriptors").get_json()["items"]
    counts = client.get(f"/api/v1/datasets/{dataset_id}").get_json()["counts"]
    return [(d["name"], d["n_shapes"], d["n_dims"], d["updated_at"]) for d in listing], counts


def test_api_import_list_and_openapi(client, auth, api_settings):
    from tests.integration.test_api_openapi import assert_conforms

    dataset_id = new_dataset(client, auth, "dapi")
    response = post_npz(client, auth, dataset_id, npz_bytes(**good_arrays(), scales=np.arange(8) // 2))
    assert response.status_code == 201, response.get_data(as_text=True)
    body = response.get_json()
    assert (body["name"], body["n_shapes"], body["n_dims"], body["n_scales"], body["source"]) == \
        ("MINE", 12, 8, 4, "import")
    assert (body["matched"], body["created"], body["replaced"]) == (0, 12, False)
    assert body["scales"] == [0, 0, 1, 1, 2, 2, 3, 3]
    spec = client.get("/openapi.json").get_json()
    path = "/api/v1/datasets/{dataset_id}/descriptors"
    assert {"get", "post"} <= set(spec["paths"][path])
    assert "multipart/form-data" in spec["paths"][path]["post"]["requestBody"]["content"]
    assert_conforms(spec, path, "post", response)
    listing = client.get(f"/api/v1/datasets/{dataset_id}/descriptors")
    assert listing.status_code == 200 and [d["name"] for d in listing.get_json()["items"]] == ["MINE"]
    assert_conforms(spec, path, "get", listing)

    # descriptor-only shapes behave as shapes: listed as done without file, their download is a clear 404
    meshes = client.get(f"/api/v1/datasets/{dataset_id}/meshes").get_json()
    assert meshes["total"] == 12 and {m["status"] for m in meshes["items"]} == {"done"}
    assert all(m["sha256"] is None and m["format"] is None for m in meshes["items"])
    assert meshes["items"][0]["descriptors"] == ["MINE"]
    assert_conforms(spec, "/api/v1/datasets/{dataset_id}/meshes", "get",
                    client.get(f"/api/v1/datasets/{dataset_id}/meshes"))
    download = client.get(f"/api/v1/meshes/{meshes['items'][0]['id']}/file")
    assert download.status_code == 404 and download.get_json()["code"] == "no_mesh_file"

    # a second import of the same NAME replaces it
    again = post_npz(client, auth, dataset_id, npz_bytes(**good_arrays(seed=4)))
    assert again.status_code == 201 and again.get_json()["replaced"] and again.get_json()["matched"] == 12


def test_api_every_bad_input_is_a_problem_and_stores_nothing(client, auth, make_app, api_key):
    from tests.integration.test_api_errors import assert_problem

    dataset_id = new_dataset(client, auth, "dbad")
    assert post_npz(client, auth, dataset_id, npz_bytes(**good_arrays())).status_code == 201
    before = _api_state(client, dataset_id)
    for case, (data, name, code) in BAD_FILES.items():
        response = post_npz(client, auth, dataset_id, data, name)
        assert_problem(response, 422, code)
        assert _api_state(client, dataset_id) == before, case
    # the size limit: 413 with the same code as meshes; a missing field is a 400; no key a 401; no dataset 404
    data = npz_bytes(**good_arrays(n=200, d=16))
    small = make_app(max_upload_bytes=len(data) - 10).test_client()
    assert_problem(post_npz(small, auth, dataset_id, data), 413, "file_too_large")
    assert_problem(post_npz(client, auth, dataset_id, npz_bytes(**good_arrays()), name=None), 400)
    assert_problem(post_npz(client, {}, dataset_id, npz_bytes(**good_arrays())), 401)
    assert_problem(post_npz(client, auth, 2**31 - 1, npz_bytes(**good_arrays())), 404)
    assert _api_state(client, dataset_id) == before


def test_validate_arrays_accepts_lists_of_str_and_refuses_mixed_objects():
    g = good_arrays()
    checked = validate_descriptor_arrays(list(g["names"]), list(g["labels"]), g["X"])
    assert checked.names.dtype.kind == "U"
    with pytest.raises(errors.DescriptorArrayError):
        validate_descriptor_arrays([1, "b"] + list(g["names"][2:]), g["labels"], g["X"])
    with pytest.raises(errors.DescriptorArrayError):
        validate_descriptor_arrays(["a\tb"] + list(g["names"][1:]), g["labels"], g["X"])


def test_a_name_carried_by_two_stored_meshes_is_refused_and_nothing_is_stored(db_session):
    from service.storage import repository as repo

    ds = _dataset(db_session)
    repo.add_mesh(db_session, ds, ellipsoid_off(seed=1), name="dup.off", fmt="off")
    repo.add_mesh(db_session, ds, ellipsoid_off(seed=2), name="dup.off", fmt="off")
    version = repo.dataset_version(db_session, ds.id)
    with pytest.raises(errors.DescriptorNameError) as caught:
        repo.import_descriptor_set(db_session, ds, "MINE", ["dup.off", "other"], ["", ""], np.ones((2, 4)))
    assert caught.value.code == "descriptor_name_invalid" and "dup.off" in caught.value.detail
    assert repo.get_descriptor_set(db_session, ds.id, "MINE") is None
    assert repo.dataset_status_counts(db_session, ds.id)["queued"] == 2
    assert repo.dataset_version(db_session, ds.id) == version


def test_float32_rows_are_stored_as_float64_values(db_session):
    from service.storage import repository as repo

    ds = _dataset(db_session)
    g = good_arrays(n=5, d=6)
    X32 = g["X"].astype(np.float32)
    repo.import_descriptor_set(db_session, ds, "F32", g["names"], g["labels"], X32)
    m = repo.load_descriptor_set_matrix(db_session, ds.id, "F32")
    assert m.X.dtype == np.float64 and np.array_equal(m.X, X32.astype(np.float64))
