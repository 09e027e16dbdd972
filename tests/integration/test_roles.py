"""Roles, ownership and sharing end to end: the CLI's key and sharing commands, the API's visibility and grants,
deleting datasets and analyses, relabelling meshes (caches refresh), environment keys, the migration's defaults.

``tests/integration/test_permissions_table.py`` checks every endpoint against every caller; this file checks the flows.
"""

from __future__ import annotations

import io

import numpy as np
import pytest
from click.testing import CliRunner
from sqlalchemy import text

from tests.helpers import create_key, ellipsoid_off, new_dataset, unique_name, upload


def bearer(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


def cli_run(args: list[str], settings):
    from cli import cli

    return CliRunner().invoke(cli, args, env={"DATABASE_URL": settings.database_url})


def import_set(settings, dataset_id: int, n: int = 6, seed: int = 0) -> dict[str, int]:
    """An imported set PERM (n shapes s0.., D = 8) in the dataset: ``{name: mesh id}``."""
    from service.storage import repository as repo
    from service.storage.db import session_scope

    rng = np.random.default_rng(seed)
    with session_scope(settings) as session:
        dataset = repo.get_dataset_by_id(session, dataset_id)
        repo.import_descriptor_set(session, dataset, "PERM", np.array([f"s{i}" for i in range(n)]),
                                   np.array(["a", "b"] * (n // 2)), rng.standard_normal((n, 8)), np.arange(8) % 4,
                                   n_scales=4)
        rows = session.execute(text("SELECT name, id FROM meshes WHERE dataset_id = :d"), {"d": dataset_id}).all()
    return dict(rows)


def version(pg_engine, dataset_id: int) -> int | None:
    with pg_engine.connect() as conn:
        return conn.execute(text("SELECT version FROM datasets WHERE id = :d"), {"d": dataset_id}).scalar()


# ------------------------------------------------------------------------------------------------ pure rules


def test_a_principal_has_a_known_role():
    from service.access import Principal

    assert Principal("a", "reader").role == "reader"
    with pytest.raises(ValueError, match="unknown role"):
        Principal("a", "root")


def test_the_rules_over_every_combination():
    """may_read / may_write / may_manage / may_create against a literal statement of the rules."""
    from itertools import product

    from service.access import Principal, Standing, may_create, may_manage, may_read, may_write

    for role, is_owner, granted, visibility, owned in product(("reader", "writer", "admin"), (False, True),
                                                              (False, True), ("team", "private"), (False, True)):
        if is_owner and not owned:
            continue
        me = Principal("me", role, 7)
        standing = Standing(7 if is_owner else (3 if owned else None), visibility, granted)
        case = (role, is_owner, granted, visibility, owned)
        assert may_read(me, standing) == (visibility == "team" or role == "admin" or is_owner or granted), case
        assert may_write(me, standing) == (role != "reader" and (role == "admin" or is_owner or granted)), case
        assert may_manage(me, standing) == (role != "reader" and (role == "admin" or is_owner)), case
        assert may_create(me) == (role != "reader")
        assert may_read(None, standing) == (visibility == "team")
        assert not may_write(None, standing) and not may_manage(None, standing)
    # an unstored key (environment, operator) never owns by a null id
    assert not may_write(Principal("env", "writer", None), Standing(None, "team", False))


# ------------------------------------------------------------------------------------------------ CLI


@pytest.mark.services
def test_cli_keys_have_roles_and_a_role_can_change(api_settings, client):
    name = unique_name("cli-reader")
    created = cli_run(["apikey", "create", name, "--role", "reader"], api_settings)
    assert created.exit_code == 0, created.output
    lines = created.stdout.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ss_")  # the key alone on standard output
    key = lines[0]
    listed = cli_run(["apikey", "list"], api_settings).output
    row = next(line for line in listed.splitlines() if line.startswith(name + "\t"))
    assert "\treader\t" in row
    refused = client.post("/api/v1/datasets", json={"name": unique_name("r")}, headers=bearer(key))
    assert refused.status_code == 403 and refused.get_json()["code"] == "forbidden"
    assert "is a reader" in refused.get_json()["detail"]
    changed = cli_run(["apikey", "role", name, "writer"], api_settings)
    assert changed.exit_code == 0 and "reader -> writer" in changed.output
    made = client.post("/api/v1/datasets", json={"name": unique_name("w")}, headers=bearer(key))
    assert made.status_code == 201 and made.get_json()["owner"] == name
    # the default role is writer; an unknown role is a usage error
    default = unique_name("cli-default")
    assert cli_run(["apikey", "create", default], api_settings).exit_code == 0
    assert f"{default}\t" in cli_run(["apikey", "list"], api_settings).output
    assert "\twriter\t" in next(x for x in cli_run(["apikey", "list"], api_settings).output.splitlines()
                                 if x.startswith(default + "\t"))
    assert cli_run(["apikey", "create", unique_name("x"), "--role", "root"], api_settings).exit_code == 2
    assert cli_run(["apikey", "role", "no-such-key-" + unique_name(), "admin"], api_settings).exit_code != 0


@pytest.mark.services
def test_cli_sharing_of_an_operator_dataset(api_settings, client):
    """A dataset made with direct database access is the operator's: a writer may read it but not write into
    it until the operator shares it (or gives it to the key)."""
    from service.storage import repository as repo
    from service.storage.db import session_scope

    name = unique_name("op")
    with session_scope(api_settings) as session:
        dataset_id = repo.get_or_create_dataset(session, name).id
    key_name, key = create_key(api_settings)
    assert client.get(f"/api/v1/datasets/{dataset_id}").get_json()["owner"] is None
    refused = upload(client, bearer(key), dataset_id, [("a.off", ellipsoid_off(seed=1))])
    assert refused.status_code == 403 and "the operator" in refused.get_json()["detail"]
    assert cli_run(["dataset", "share", name, key_name], api_settings).exit_code == 0
    assert upload(client, bearer(key), dataset_id, [("a.off", ellipsoid_off(seed=1))]).status_code == 202
    # a grantee writes but does not manage
    assert client.patch(f"/api/v1/datasets/{dataset_id}", json={"visibility": "private"},
                        headers=bearer(key)).status_code == 403
    assert cli_run(["dataset", "visibility", name, "private"], api_settings).exit_code == 0
    assert client.get(f"/api/v1/datasets/{dataset_id}").status_code == 404  # anonymous
    assert client.get(f"/api/v1/datasets/{dataset_id}", headers=bearer(key)).status_code == 200  # grantee
    shown = cli_run(["dataset", "access", name], api_settings).output
    assert "owner\t(operator)" in shown and "visibility\tprivate" in shown and f"shared with\t{key_name}" in shown
    assert cli_run(["dataset", "unshare", name, key_name], api_settings).exit_code == 0
    assert client.get(f"/api/v1/datasets/{dataset_id}", headers=bearer(key)).status_code == 404
    assert cli_run(["dataset", "owner", name, key_name], api_settings).exit_code == 0
    assert client.patch(f"/api/v1/datasets/{dataset_id}", json={"visibility": "team"},
                        headers=bearer(key)).get_json()["owner"] == key_name
    assert cli_run(["dataset", "owner", name, "--operator"], api_settings).exit_code == 0
    assert client.get(f"/api/v1/datasets/{dataset_id}").get_json()["owner"] is None


# ------------------------------------------------------------------------------------------------ API


@pytest.mark.services
def test_private_datasets_and_grants_through_the_api(client, api_settings):
    owner_name, owner = create_key(api_settings)
    other_name, other = create_key(api_settings)
    dataset_id = new_dataset(client, bearer(owner), "mine")
    doc = client.get(f"/api/v1/datasets/{dataset_id}").get_json()
    assert (doc["owner"], doc["visibility"]) == (owner_name, "team")
    mesh_id = upload(client, bearer(owner), dataset_id, [("a.off", ellipsoid_off(seed=2))]).get_json()["id"]
    # team: the other writer reads but does not write (403, nothing changed)
    assert client.get(f"/api/v1/meshes/{mesh_id}", headers=bearer(other)).status_code == 200
    refused = client.delete(f"/api/v1/meshes/{mesh_id}", headers=bearer(other))
    assert refused.status_code == 403 and owner_name in refused.get_json()["detail"]
    assert client.get(f"/api/v1/meshes/{mesh_id}").status_code == 200
    # private: the same requests are 404, exactly as for ids that do not exist
    assert client.patch(f"/api/v1/datasets/{dataset_id}", json={"visibility": "private"},
                        headers=bearer(owner)).get_json()["visibility"] == "private"
    for path in (f"/api/v1/datasets/{dataset_id}", f"/api/v1/meshes/{mesh_id}", f"/api/v1/meshes/{mesh_id}/file"):
        for headers in ({}, bearer(other)):
            hidden = client.get(path, headers=headers)
            missing = client.get(path.replace(f"/{dataset_id}", "/2147483646").replace(f"/{mesh_id}", "/2147483646"),
                                 headers=headers)
            assert hidden.status_code == missing.status_code == 404
            assert hidden.get_json()["code"] == missing.get_json()["code"]
    assert client.delete(f"/api/v1/meshes/{mesh_id}", headers=bearer(other)).status_code == 404
    listed = {d["id"] for d in client.get("/api/v1/datasets", headers=bearer(other)).get_json()["items"]}
    assert dataset_id not in listed
    assert dataset_id in {d["id"] for d in client.get("/api/v1/datasets", headers=bearer(owner)).get_json()["items"]}
    # share: the grantee reads and writes; the grant list is the owner's
    assert client.put(f"/api/v1/datasets/{dataset_id}/grants/{other_name}", headers=bearer(owner)).status_code == 204
    assert client.put(f"/api/v1/datasets/{dataset_id}/grants/{other_name}", headers=bearer(owner)).status_code == 204
    grants = client.get(f"/api/v1/datasets/{dataset_id}/grants", headers=bearer(owner)).get_json()["items"]
    assert [(g["key"], g["role"]) for g in grants] == [(other_name, "writer")]
    assert client.get(f"/api/v1/datasets/{dataset_id}/grants", headers=bearer(other)).status_code == 403
    assert upload(client, bearer(other), dataset_id, [("b.off", ellipsoid_off(seed=3))]).status_code == 202
    assert client.put(f"/api/v1/datasets/{dataset_id}/grants/{unique_name('nobody')}",
                      headers=bearer(owner)).get_json()["code"] == "api_key_not_found"
    # unshare: back to 404
    assert client.delete(f"/api/v1/datasets/{dataset_id}/grants/{other_name}", headers=bearer(owner)).status_code == 204
    assert client.delete(f"/api/v1/datasets/{dataset_id}/grants/{other_name}",
                         headers=bearer(owner)).get_json()["code"] == "grant_not_found"
    assert client.get(f"/api/v1/datasets/{dataset_id}", headers=bearer(other)).status_code == 404


@pytest.mark.services
def test_environment_keys_are_admins_whose_datasets_are_the_operators(make_app, api_settings):
    env = make_app(api_keys=("ss_from_the_environment_x",)).test_client()
    admin = bearer("ss_from_the_environment_x")
    _, writer = create_key(api_settings)
    theirs = new_dataset(env, bearer(writer), "theirs")
    env.patch(f"/api/v1/datasets/{theirs}", json={"visibility": "private"}, headers=bearer(writer))
    assert env.get(f"/api/v1/datasets/{theirs}", headers=admin).status_code == 200  # an admin reads everything
    made = env.post("/api/v1/datasets", json={"name": unique_name("env")}, headers=admin).get_json()
    assert made["owner"] is None
    assert upload(env, bearer(writer), made["id"], [("a.off", ellipsoid_off(seed=4))]).status_code == 403


@pytest.mark.services
def test_deleting_a_dataset_removes_everything_in_it(client, auth, api_settings, pg_engine):
    from service.storage import repository as repo
    from service.storage.db import session_scope

    dataset_id = new_dataset(client, auth, "gone")
    upload(client, auth, dataset_id, [("a.off", ellipsoid_off(seed=5))])
    import_set(api_settings, dataset_id)
    other_name, _ = create_key(api_settings)
    assert client.put(f"/api/v1/datasets/{dataset_id}/grants/{other_name}", headers=auth).status_code == 204
    started = client.post(f"/api/v1/datasets/{dataset_id}/analyses", json={}, headers=auth)
    assert started.status_code == 202
    busy = client.delete(f"/api/v1/datasets/{dataset_id}", headers=auth)
    assert busy.status_code == 409 and busy.get_json()["code"] == "analysis_running"
    with session_scope(api_settings) as session:
        analysis = repo.get_analysis(session, started.get_json()["id"])
        analysis.status = "failed"
        repo.replace_figures(session, analysis.id, {"f.png": b"png"})
    assert client.delete(f"/api/v1/datasets/{dataset_id}", headers=auth).status_code == 204
    assert client.get(f"/api/v1/datasets/{dataset_id}").status_code == 404
    with pg_engine.connect() as conn:
        for table, column in (("meshes", "dataset_id"), ("analyses", "dataset_id"), ("descriptor_sets", "dataset_id"),
                              ("dataset_grants", "dataset_id"), ("datasets", "id")):
            n = conn.execute(text(f"SELECT count(*) FROM {table} WHERE {column} = :d"), {"d": dataset_id}).scalar()
            assert n == 0, table
        assert conn.execute(text("SELECT count(*) FROM figures WHERE analysis_id = :a"),
                            {"a": started.get_json()["id"]}).scalar() == 0


@pytest.mark.services
def test_deleting_an_analysis(client, auth, api_settings, pg_engine):
    from service.storage import repository as repo
    from service.storage.db import session_scope

    dataset_id = new_dataset(client, auth, "an")
    analysis_id = client.post(f"/api/v1/datasets/{dataset_id}/analyses", json={}, headers=auth).get_json()["id"]
    with pg_engine.connect() as conn:
        owner = conn.execute(text("SELECT owner_key_id FROM analyses WHERE id = :a"), {"a": analysis_id}).scalar()
    assert owner is not None  # the key that started it
    queued = client.delete(f"/api/v1/analyses/{analysis_id}", headers=auth)
    assert queued.status_code == 409 and queued.get_json()["code"] == "analysis_running"
    with session_scope(api_settings) as session:
        repo.get_analysis(session, analysis_id).status = "done"
        repo.replace_figures(session, analysis_id, {"f.png": b"png"})
    before = version(pg_engine, dataset_id)
    assert client.delete(f"/api/v1/analyses/{analysis_id}", headers=auth).status_code == 204
    assert client.get(f"/api/v1/analyses/{analysis_id}").status_code == 404
    assert version(pg_engine, dataset_id) > before
    assert client.delete(f"/api/v1/analyses/{analysis_id}", headers=auth).status_code == 404


@pytest.mark.services
def test_relabelling_a_mesh_refreshes_neighbour_answers(client, auth, api_settings, pg_engine):
    dataset_id = new_dataset(client, auth, "relabel")
    ids = import_set(api_settings, dataset_id)
    query = f"/api/v1/meshes/{ids['s0']}/neighbors?k=5&descriptor=PERM"
    first = client.get(query).get_json()["neighbors"]
    target = first[0]["id"]
    before = version(pg_engine, dataset_id)
    changed = client.patch(f"/api/v1/meshes/{target}", json={"label": "renamed class"}, headers=auth)
    assert changed.status_code == 200 and changed.get_json()["label"] == "renamed class"
    assert version(pg_engine, dataset_id) > before
    again = client.get(query).get_json()["neighbors"]
    assert [n["id"] for n in again] == [n["id"] for n in first]
    assert next(n["class"] for n in again if n["id"] == target) == "renamed class"
    assert client.patch(f"/api/v1/meshes/{target}", json={"label": None}, headers=auth).get_json()["label"] is None
    for bad in ("a\x00b", " padded", "", "x" * 201):
        assert client.patch(f"/api/v1/meshes/{target}", json={"label": bad}, headers=auth).status_code == 400, bad
    assert client.patch(f"/api/v1/meshes/{target}", json={}, headers=auth).status_code == 400
    assert client.get(f"/api/v1/meshes/{target}").get_json()["label"] is None


@pytest.mark.services
def test_private_analyses_do_not_leak_through_weights_or_comparisons(client, api_settings):
    """saliency:<id> weights and the dashboard's comparison of someone else's private analysis are 404."""
    from service.storage import repository as repo
    from service.storage.db import session_scope
    from service.storage.models import utcnow

    _, owner = create_key(api_settings)
    _, other = create_key(api_settings)
    secret = new_dataset(client, bearer(owner), "secret")
    client.patch(f"/api/v1/datasets/{secret}", json={"visibility": "private"}, headers=bearer(owner))
    public = new_dataset(client, bearer(other), "public")
    ids = import_set(api_settings, public)
    analyses = {}
    for dataset_id in (secret, public):
        with session_scope(api_settings) as session:
            row = repo.create_analysis(session, repo.get_dataset_by_id(session, dataset_id), {"K": 10, "T": 4})
            row.status, row.finished_at = "done", utcnow()
            row.results = {"saliency": {"PERM": [0.4, 0.3, 0.2, 0.1]}, "retrieval": {"secret-metric": {"map": 0.5}}}
            row.report = "# r\n"
            analyses[dataset_id] = row.id
    weights = f"/api/v1/meshes/{ids['s0']}/neighbors?k=3&descriptor=PERM&weights=saliency:"
    hidden = client.get(weights + str(analyses[secret]), headers=bearer(other))
    assert hidden.status_code == 404 and hidden.get_json()["code"] == "analysis_not_found"
    assert client.get(weights + str(analyses[secret]), headers=bearer(owner)).status_code == 200
    assert client.get(weights + str(analyses[public]), headers=bearer(other)).status_code == 200
    page = client.get(f"/analyses/{analyses[public]}?compare={analyses[secret]}", headers=bearer(other))
    assert page.status_code == 200 and "secret-metric" not in page.get_data(as_text=True)
    assert client.get(f"/analyses/{analyses[public]}/compare/{analyses[secret]}/saliency.png").status_code == 404
    shown = client.get(f"/analyses/{analyses[public]}?compare={analyses[secret]}", headers=bearer(owner))
    assert "secret-metric" in shown.get_data(as_text=True)


@pytest.mark.services
def test_a_private_page_opened_without_a_key_is_the_key_shell(client, api_settings):
    """With open reads a page is anonymous: someone's private dataset and an unknown id give the same 404 shell,
    whose script loads the page again with the tab's key; with the owner's key the page itself."""
    _, owner = create_key(api_settings)
    dataset_id = new_dataset(client, bearer(owner), "page")
    client.patch(f"/api/v1/datasets/{dataset_id}", json={"visibility": "private"}, headers=bearer(owner))
    hidden, missing = client.get(f"/datasets/{dataset_id}"), client.get("/datasets/2147483646")
    assert hidden.status_code == missing.status_code == 404
    assert hidden.get_data() == missing.get_data() and b"locked.js" in hidden.get_data()
    mine = client.get(f"/datasets/{dataset_id}", headers=bearer(owner))
    assert mine.status_code == 200 and b'data-read-requires-key="true"' in mine.get_data()  # images with the key


def test_the_migration_makes_old_keys_admins_and_old_datasets_the_operators(tmp_path):
    """Revision 0005 on a database of 0004: existing keys become admin (no power taken away), existing datasets
    have no owner (the operator's) and team visibility; a key inserted afterwards without a role is a writer."""
    from service.config import Settings
    from service.storage.db import make_engine, upgrade

    settings = Settings(database_url=f"sqlite:///{tmp_path / 'old.db'}")
    upgrade(settings, "0004")
    engine = make_engine(settings.database_url)
    try:
        with engine.begin() as conn:
            conn.execute(text("INSERT INTO api_keys (name, key_hash, prefix, created_at) "
                              "VALUES ('old', 'h1', 'ss_x', CURRENT_TIMESTAMP)"))
            conn.execute(text("INSERT INTO datasets (name, created_at, version) VALUES ('old', CURRENT_TIMESTAMP, 0)"))
        upgrade(settings)
        with engine.begin() as conn:
            assert conn.execute(text("SELECT role FROM api_keys WHERE name = 'old'")).scalar() == "admin"
            assert conn.execute(text("SELECT owner_key_id, visibility FROM datasets WHERE name = 'old'")).one() == (
                None, "team")
            conn.execute(text("INSERT INTO api_keys (name, key_hash, prefix, created_at) "
                              "VALUES ('new', 'h2', 'ss_y', CURRENT_TIMESTAMP)"))
            assert conn.execute(text("SELECT role FROM api_keys WHERE name = 'new'")).scalar() == "writer"
    finally:
        engine.dispose()


@pytest.mark.services
def test_keyed_reads_keep_private_datasets_private(make_app, api_settings):
    keyed = make_app(read_requires_key=True).test_client()
    _, owner = create_key(api_settings)
    _, reader = create_key(api_settings, role="reader")
    dataset_id = new_dataset(keyed, bearer(owner), "keyed")
    keyed.patch(f"/api/v1/datasets/{dataset_id}", json={"visibility": "private"}, headers=bearer(owner))
    assert keyed.get(f"/api/v1/datasets/{dataset_id}").status_code == 401
    assert keyed.get(f"/api/v1/datasets/{dataset_id}", headers=bearer(reader)).status_code == 404
    assert keyed.get(f"/api/v1/datasets/{dataset_id}", headers=bearer(owner)).status_code == 200
    body = {"file": (io.BytesIO(ellipsoid_off(seed=9)), "a.off")}
    refused = keyed.post(f"/api/v1/datasets/{dataset_id}/meshes", data=body, headers=bearer(reader),
                         content_type="multipart/form-data")
    assert refused.status_code == 404  # a reader may not even learn that it exists
