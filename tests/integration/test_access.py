"""Access control against the real app and PostgreSQL: every write endpoint refuses missing, malformed, wrong
and revoked keys (and changes nothing); keys are stored as sha256 only; the comparison is constant-time; the
upload rate limit is per key and shared by every API process through Redis.

``POST /api/v1/search`` stores nothing but computes a spectrum per request, so it is keyed (and rate-limited) too.
"""

from __future__ import annotations

import ast
import hashlib
import inspect
import io
import textwrap

import pytest
from click.testing import CliRunner
from sqlalchemy import text

from tests.helpers import create_key, ellipsoid_off, new_dataset, unique_name, upload

pytestmark = pytest.mark.services

READ_METHODS = {"GET", "HEAD", "OPTIONS"}
# POSTs that only read (a request body too large for a query string): open like every read, rate-limited as reads
READ_POSTS = {("POST", "/api/v1/datasets/<id:dataset_id>/neighbors")}
EXPECTED_WRITES = {
    ("POST", "/api/v1/datasets"),
    ("POST", "/api/v1/datasets/<id:dataset_id>/meshes"),
    ("DELETE", "/api/v1/meshes/<id:mesh_id>"),
    ("POST", "/api/v1/datasets/<id:dataset_id>/analyses"),
    ("POST", "/api/v1/search"),
    ("POST", "/api/v1/datasets/<id:dataset_id>/descriptors"),  # issue 11: import a descriptor matrix
    # issue 28: delete a dataset or an analysis, relabel a mesh, visibility and sharing
    ("DELETE", "/api/v1/datasets/<id:dataset_id>"),
    ("PATCH", "/api/v1/datasets/<id:dataset_id>"),
    ("PUT", "/api/v1/datasets/<id:dataset_id>/grants/<string:key_name>"),
    ("DELETE", "/api/v1/datasets/<id:dataset_id>/grants/<string:key_name>"),
    ("DELETE", "/api/v1/analyses/<id:analysis_id>"),
    ("PATCH", "/api/v1/meshes/<id:mesh_id>"),
    ("PATCH", "/api/v1/datasets/<id:dataset_id>/defaults"),  # issue 24: repair and Laplacian of new uploads
}
# reads that need a key all the same: who a dataset is shared with is its owner's business
KEYED_READS = {("GET", "/api/v1/datasets/<id:dataset_id>/grants")}


def _descriptor_npz() -> bytes:
    import numpy as np

    buffer = io.BytesIO()
    np.savez(buffer, names=np.array(["a", "b"]), labels=np.array(["x", "y"]), X=np.ones((2, 4)))
    return buffer.getvalue()


def write_endpoints(app) -> set[tuple[str, str]]:
    """(method, rule) of every state-changing route the app serves, read from its URL map."""
    found = set()
    for rule in app.url_map.iter_rules():
        if not rule.rule.startswith("/api/"):
            continue
        found |= {(method, rule.rule) for method in rule.methods - READ_METHODS}
    return found - READ_POSTS


def revoked_key(settings) -> str:
    from service.storage import repository as repo
    from service.storage.db import session_scope

    name, key = create_key(settings)
    with session_scope(settings) as session:
        repo.revoke_api_key(session, name)
    return key


def test_every_write_endpoint_refuses_bad_keys_and_changes_nothing(app, client, auth, api_settings):
    assert write_endpoints(app) == EXPECTED_WRITES  # a new write route must be added here (and keyed)
    dataset_id = new_dataset(client, auth, "access")
    mesh_id = upload(client, auth, dataset_id, [("a.off", ellipsoid_off(seed=11))]).get_json()["id"]
    revoked = revoked_key(api_settings)
    bad_headers = {
        "missing_api_key": {},
        "malformed_authorization": {"Authorization": "Basic dXNlcjpwYXNz"},
        "malformed_authorization ": {"Authorization": "Bearer "},
        "invalid_api_key": {"Authorization": "Bearer ss_not-a-key"},
        "invalid_api_key ": {"Authorization": f"Bearer {auth['Authorization'].split()[1].upper()}"},
        "revoked_api_key": {"Authorization": f"Bearer {revoked}"},
    }
    requests = {
        ("POST", "/api/v1/datasets"): lambda h: client.post("/api/v1/datasets", json={"name": unique_name("x")},
                                                            headers=h),
        ("POST", "/api/v1/datasets/<id:dataset_id>/meshes"): lambda h: upload(
            client, h, dataset_id, [("b.off", ellipsoid_off(seed=12))]),
        ("DELETE", "/api/v1/meshes/<id:mesh_id>"): lambda h: client.delete(f"/api/v1/meshes/{mesh_id}", headers=h),
        ("PATCH", "/api/v1/meshes/<id:mesh_id>"): lambda h: client.patch(f"/api/v1/meshes/{mesh_id}",
                                                                         json={"label": "x"}, headers=h),
        ("POST", "/api/v1/datasets/<id:dataset_id>/analyses"): lambda h: client.post(
            f"/api/v1/datasets/{dataset_id}/analyses", json={}, headers=h),
        ("POST", "/api/v1/datasets/<id:dataset_id>/descriptors"): lambda h: client.post(
            f"/api/v1/datasets/{dataset_id}/descriptors", headers=h, content_type="multipart/form-data",
            data={"name": "MINE", "file": (io.BytesIO(_descriptor_npz()), "d.npz")}),
        ("POST", "/api/v1/search"): lambda h: client.post(
            f"/api/v1/search?dataset={dataset_id}", data={"file": (io.BytesIO(ellipsoid_off(seed=13)), "q.off")},
            content_type="multipart/form-data", headers=h),
        ("DELETE", "/api/v1/datasets/<id:dataset_id>"): lambda h: client.delete(f"/api/v1/datasets/{dataset_id}",
                                                                                headers=h),
        ("PATCH", "/api/v1/datasets/<id:dataset_id>"): lambda h: client.patch(
            f"/api/v1/datasets/{dataset_id}", json={"visibility": "private"}, headers=h),
        ("PUT", "/api/v1/datasets/<id:dataset_id>/grants/<string:key_name>"): lambda h: client.put(
            f"/api/v1/datasets/{dataset_id}/grants/somebody", headers=h),
        ("DELETE", "/api/v1/datasets/<id:dataset_id>/grants/<string:key_name>"): lambda h: client.delete(
            f"/api/v1/datasets/{dataset_id}/grants/somebody", headers=h),
        ("PATCH", "/api/v1/datasets/<id:dataset_id>/defaults"): lambda h: client.patch(
            f"/api/v1/datasets/{dataset_id}/defaults", json={"laplacian": "robust"}, headers=h),
        ("DELETE", "/api/v1/analyses/<id:analysis_id>"): lambda h: client.delete("/api/v1/analyses/1", headers=h),
        ("GET", "/api/v1/datasets/<id:dataset_id>/grants"): lambda h: client.get(
            f"/api/v1/datasets/{dataset_id}/grants", headers=h),
    }
    n_datasets = len(client.get("/api/v1/datasets").get_json()["items"])
    tried = 0
    for endpoint in sorted(EXPECTED_WRITES | KEYED_READS):
        for code, headers in bad_headers.items():
            response = requests[endpoint](headers)
            assert response.status_code == 401, (endpoint, code, response.get_data(as_text=True))
            assert response.mimetype == "application/problem+json"
            assert response.get_json()["code"] == code.strip(), (endpoint, code)
            assert response.headers["WWW-Authenticate"].startswith("Bearer")
            tried += 1
    assert tried == 6 * len(requests) == 84
    # nothing changed: no dataset, mesh or analysis was created or deleted
    assert len(client.get("/api/v1/datasets").get_json()["items"]) == n_datasets
    shown = client.get(f"/api/v1/datasets/{dataset_id}").get_json()
    assert shown["counts"]["total"] == 1 and shown["visibility"] == "team"
    assert client.get(f"/api/v1/meshes/{mesh_id}").get_json()["label"] is None
    assert client.get(f"/api/v1/meshes/{mesh_id}").status_code == 200
    from service.storage import repository as repo
    from service.storage.db import session_scope

    with session_scope(api_settings) as session:
        assert repo.list_analyses(session, dataset_id) == []
        assert repo.list_descriptor_sets(session, dataset_id) == []
    # and the good key does work on the same endpoint
    assert client.delete(f"/api/v1/meshes/{mesh_id}", headers=auth).status_code == 204


def test_openapi_marks_exactly_the_keyed_endpoints(client):
    spec = client.get("/openapi.json").get_json()
    keyed = set()
    for path, operations in spec["paths"].items():
        for method, operation in operations.items():
            if method == "parameters":  # path-level parameters, not an operation
                continue
            if operation.get("security"):
                keyed.add((method.upper(), path))
    converted = {(m, r.replace("<id:dataset_id>", "{dataset_id}").replace("<id:mesh_id>", "{mesh_id}")
                  .replace("<id:analysis_id>", "{analysis_id}").replace("<string:key_name>", "{key_name}"))
                 for m, r in EXPECTED_WRITES | KEYED_READS}
    assert keyed == converted


def test_keys_are_stored_as_sha256_only(api_settings, pg_engine):
    """`scalescope apikey create` prints the key once; the table holds its sha256 and an 8-character prefix."""
    from cli import cli

    env = {"DATABASE_URL": api_settings.database_url}
    name = unique_name("cli-key")
    created = CliRunner().invoke(cli, ["apikey", "create", name], env=env)
    assert created.exit_code == 0, created.output
    plaintext = created.stdout.strip().splitlines()[0]
    assert plaintext.startswith("ss_") and len(plaintext) >= 40  # 32 random bytes, url-safe base64
    with pg_engine.connect() as conn:
        row = conn.execute(text("SELECT * FROM api_keys WHERE name = :n"), {"n": name}).mappings().one()
    assert row["key_hash"] == hashlib.sha256(plaintext.encode()).hexdigest()
    assert row["prefix"] == plaintext[:8]
    stored_text = " ".join(str(v) for v in row.values())
    assert plaintext not in stored_text and plaintext[8:] not in stored_text
    listed = CliRunner().invoke(cli, ["apikey", "list"], env=env)
    assert name in listed.output and plaintext not in listed.output

    from api import create_app

    client = create_app(api_settings).test_client()
    headers = {"Authorization": f"Bearer {plaintext}"}
    assert client.post("/api/v1/datasets", json={"name": unique_name("k")}, headers=headers).status_code == 201
    revoked = CliRunner().invoke(cli, ["apikey", "revoke", name], env=env)
    assert revoked.exit_code == 0, revoked.output
    response = client.post("/api/v1/datasets", json={"name": unique_name("k")}, headers=headers)
    assert response.status_code == 401 and response.get_json()["code"] == "revoked_api_key"
    # a second key is different (random, not derived from the name)
    other = CliRunner().invoke(cli, ["apikey", "create", name + "-2"], env=env).stdout.strip().splitlines()[0]
    assert other != plaintext


def _calls(tree: ast.AST) -> list[str]:
    return [ast.unparse(node.func) for node in ast.walk(tree) if isinstance(node, ast.Call)]


def test_key_comparison_is_constant_time():
    """Read the code path itself: the request's key reaches authenticate(), which compares hashes only with
    hmac.compare_digest, never with == / != (whose run time leaks the length of the common prefix)."""
    import api.auth
    import api.state

    assert api.state.authenticate is api.auth.authenticate  # the function current_caller() really calls
    tree = ast.parse(textwrap.dedent(inspect.getsource(api.auth.authenticate)))
    assert _calls(tree).count("hmac.compare_digest") == 2  # environment keys and the stored row
    secret_names = {"digest", "token", "env_key", "key_hash", "hash_key"}
    for node in ast.walk(tree):
        if isinstance(node, ast.Compare) and any(isinstance(op, (ast.Eq, ast.NotEq)) for op in node.ops):
            if ast.unparse(node.left).startswith("ApiKey."):  # a SQL WHERE clause built by SQLAlchemy
                continue
            names = {n.id for n in ast.walk(node) if isinstance(n, ast.Name)}
            names |= {n.attr for n in ast.walk(node) if isinstance(n, ast.Attribute)}
            assert not names & secret_names, ast.unparse(node)
    # the plaintext never reaches the database query: only its hash does
    source = inspect.getsource(api.auth.authenticate)
    assert "get_api_key_by_hash(session, digest)" in source and "get_api_key_by_hash(session, token)" not in source


def test_upload_rate_limit_is_per_key_and_shared_by_api_processes(make_app, api_settings):
    first_process, second_process = (make_app(upload_rate_per_minute=3).test_client() for _ in range(2))
    _, key_a = create_key(api_settings)
    _, key_b = create_key(api_settings, role="admin")  # b uploads into a's dataset: an admin may
    a, b = ({"Authorization": f"Bearer {k}"} for k in (key_a, key_b))
    dataset_id = new_dataset(first_process, a, "rate")
    assert upload(first_process, a, dataset_id, [("a1.off", ellipsoid_off(seed=21))]).status_code == 202
    bad = upload(first_process, a, dataset_id, [("bad.off", b"not a mesh")])  # refused uploads count too
    assert bad.status_code == 422
    assert upload(second_process, a, dataset_id, [("a2.off", ellipsoid_off(seed=22))]).status_code == 202
    for client in (first_process, second_process):  # the budget of 3 is spent in both processes
        refused = upload(client, a, dataset_id, [("a3.off", ellipsoid_off(seed=23))])
        assert refused.status_code == 429 and refused.get_json()["code"] == "rate_limited"
        assert 1 <= int(refused.headers["Retry-After"]) <= 60
    assert upload(second_process, b, dataset_id, [("b1.off", ellipsoid_off(seed=23))]).status_code == 202
    assert first_process.get(f"/api/v1/datasets/{dataset_id}").get_json()["counts"]["total"] == 3


def test_rate_limit_holds_when_redis_is_unreachable():
    """The Redis limiter falls back to a per-process window instead of letting every upload through."""
    from api.auth import RedisRateLimiter
    from bench.faultkit import free_port

    limiter = RedisRateLimiter(f"redis://127.0.0.1:{free_port()}/0", limit=2)
    assert limiter.hit("k") is None and limiter.hit("k") is None
    wait = limiter.hit("k")
    assert wait is not None and 0 < wait <= 60
    assert limiter.hit("other") is None
