"""Every error status of the API, each produced by a real bad request against the real app and database.

Every error must be an RFC 9457 problem document, and a rejected upload must leave nothing stored.
"""

from __future__ import annotations

import io

import pytest

from tests.helpers import create_key, new_dataset, sphere_obj, upload

pytestmark = pytest.mark.services

TETRAHEDRON_OFF = b"OFF\n4 4 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 2\n3 0 1 3\n3 0 2 3\n3 1 2 3\n"
QUAD_OFF = b"OFF\n4 1 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n"


def nan_obj() -> bytes:
    """A valid sphere whose first vertex is NaN (enough vertices: the coordinate check is what fails)."""
    lines = sphere_obj(2).split(b"\n")
    lines[0] = b"v nan 0.5 0.5"
    return b"\n".join(lines)


def assert_problem(response, status: int, code: str | None = None) -> dict:
    assert response.status_code == status, response.get_data(as_text=True)
    assert response.mimetype == "application/problem+json"
    body = response.get_json()
    assert {"type", "title", "status", "detail"} <= set(body)
    assert body["status"] == status and body["detail"]
    assert body["type"].endswith("/" + body["code"])
    if code is not None:
        assert body["code"] == code, body
    return body


def mesh_total(client, dataset_id: int) -> int:
    return client.get(f"/api/v1/datasets/{dataset_id}").get_json()["counts"]["total"]


# ------------------------------------------------------------------------------------------------ 400


def test_400_malformed_requests(client, auth):
    assert_problem(client.post("/api/v1/datasets", data="{not json", headers=auth,
                               content_type="application/json"), 400)
    body = assert_problem(client.post("/api/v1/datasets", json={"nam": "x"}, headers=auth), 400, "invalid_request")
    assert "name" in body["detail"]
    assert_problem(client.post("/api/v1/datasets", json={"name": "tab\there"}, headers=auth), 400)
    dataset_id = new_dataset(client, auth)
    assert_problem(client.get(f"/api/v1/datasets/{dataset_id}/meshes?per_page=0"), 400)
    assert_problem(client.get(f"/api/v1/datasets/{dataset_id}/meshes?status=exploded"), 400)
    # multipart without a file part, a text field named file, a label with a control character
    assert_problem(client.post(f"/api/v1/datasets/{dataset_id}/meshes", data={"label": "x"}, headers=auth,
                               content_type="multipart/form-data"), 400)
    assert_problem(client.post(f"/api/v1/datasets/{dataset_id}/meshes", data={"file": "not a file"},
                               headers=auth, content_type="multipart/form-data"), 400)
    assert_problem(upload(client, auth, dataset_id, [("s.obj", sphere_obj())], label="bad\x07label"), 400)
    assert mesh_total(client, dataset_id) == 0
    body = assert_problem(client.post(f"/api/v1/datasets/{dataset_id}/analyses", json={"n_boot": 5}, headers=auth),
                          400, "invalid_request")
    assert "n_boot" in body["detail"]
    body = assert_problem(client.post(f"/api/v1/datasets/{dataset_id}/analyses", json={"n_random": 0},
                                      headers=auth), 400, "invalid_request")  # refused here, not by the job later
    assert "n_random" in body["detail"]
    accepted = client.post(f"/api/v1/datasets/{dataset_id}/analyses", json={"n_boot": 200}, headers=auth)
    assert accepted.status_code == 202 and accepted.get_json()["parameters"]["n_boot"] == 200


def test_400_bad_neighbour_queries(client, auth):
    dataset_id = new_dataset(client, auth)
    mesh_id = upload(client, auth, dataset_id, [("s.obj", sphere_obj())]).get_json()["id"]
    base = f"/api/v1/meshes/{mesh_id}/neighbors"
    assert_problem(client.get(base + "?k=0"), 400)
    assert_problem(client.get(base + "?descriptor=SIFT"), 400)
    assert_problem(client.get(base + "?weights=1,2,3"), 400, "invalid_weights")  # not T numbers
    assert_problem(client.get(base + "?T=4&K=50&weights=1,-1,1,1"), 400, "invalid_weights")
    assert_problem(client.get(base + "?T=4&K=50&weights=0,0,0,0"), 400, "invalid_weights")
    assert_problem(client.get(base + "?weights=saliency:abc"), 400, "invalid_weights")
    assert_problem(client.get(base + "?weights=banana"), 400, "invalid_weights")


# ------------------------------------------------------------------------------------------------ 401


def test_401_missing_wrong_and_revoked_keys(client, api_settings):
    from service.storage import repository as repo
    from service.storage.db import session_scope

    assert_problem(client.post("/api/v1/datasets", json={"name": "x"}), 401, "missing_api_key")
    assert_problem(client.post("/api/v1/datasets", json={"name": "x"}, headers={"Authorization": "Basic abc"}),
                   401, "malformed_authorization")
    response = client.post("/api/v1/datasets", json={"name": "x"}, headers={"Authorization": "Bearer ss_wrong"})
    assert_problem(response, 401, "invalid_api_key")
    assert response.headers["WWW-Authenticate"].startswith("Bearer")
    name, key = create_key(api_settings)
    with session_scope(api_settings) as session:
        repo.revoke_api_key(session, name)
    assert_problem(client.post("/api/v1/datasets", json={"name": "x"}, headers={"Authorization": f"Bearer {key}"}),
                   401, "revoked_api_key")
    assert_problem(client.delete("/api/v1/meshes/1"), 401)
    assert_problem(client.post("/api/v1/datasets/1/analyses", json={}), 401)


def test_reads_keyed_by_configuration(make_app, auth):
    keyed = make_app(read_requires_key=True).test_client()
    assert_problem(keyed.get("/api/v1/datasets"), 401, "missing_api_key")
    assert keyed.get("/api/v1/datasets", headers=auth).status_code == 200
    assert keyed.get("/healthz").status_code == 200  # probes stay open


def test_environment_keys_are_accepted(make_app):
    keyed = make_app(api_keys=("ss_from_the_environment",)).test_client()
    response = keyed.post("/api/v1/datasets", json={"name": f"env-{id(keyed)}"},
                          headers={"Authorization": "Bearer ss_from_the_environment"})
    assert response.status_code == 201


# ------------------------------------------------------------------------------------------------ 404 / 405


def test_404_and_405(client, auth):
    assert_problem(client.get("/api/v1/datasets/999999999"), 404, "dataset_not_found")
    assert_problem(client.get("/api/v1/meshes/999999999"), 404, "mesh_not_found")
    assert_problem(client.get("/api/v1/meshes/99999999999999"), 404)  # beyond a 32-bit id: no database error
    assert_problem(client.get("/api/v1/meshes/999999999/file"), 404)
    assert_problem(client.get("/api/v1/meshes/999999999/neighbors"), 404)
    assert_problem(client.get("/api/v1/analyses/999999999"), 404, "analysis_not_found")
    assert_problem(client.get("/api/v1/analyses/999999999/figures/x.png"), 404)
    assert_problem(client.get("/api/v1/no/such/route"), 404)
    assert_problem(upload(client, auth, 999999999, [("s.obj", sphere_obj())]), 404)
    assert_problem(client.delete("/api/v1/meshes/999999999", headers=auth), 404)
    assert_problem(client.get("/api/v1/meshes/1/neighbors?weights=saliency:999999999"), 404)
    assert_problem(client.put("/api/v1/datasets", json={}), 405)


# ------------------------------------------------------------------------------------------------ 409


def test_409_duplicates_and_not_ready(client, auth):
    dataset_id = new_dataset(client, auth)
    name = client.get(f"/api/v1/datasets/{dataset_id}").get_json()["name"]
    assert_problem(client.post("/api/v1/datasets", json={"name": name}, headers=auth), 409, "duplicate_dataset")

    first = upload(client, auth, dataset_id, [("a.obj", sphere_obj())])
    assert first.status_code == 202
    mesh_id = first.get_json()["id"]
    again = assert_problem(upload(client, auth, dataset_id, [("renamed.obj", sphere_obj())]), 409, "duplicate_mesh")
    assert again["existing_id"] == mesh_id
    # two equal files in one request: rejected whole
    assert_problem(upload(client, auth, dataset_id, [("b.obj", sphere_obj(2)), ("c.obj", sphere_obj(2))]), 409)
    assert mesh_total(client, dataset_id) == 1
    # no worker ran: the mesh is queued and has no descriptor yet
    assert_problem(client.get(f"/api/v1/meshes/{mesh_id}/neighbors"), 409, "descriptor_missing")

    analysis = client.post(f"/api/v1/datasets/{dataset_id}/analyses", json={}, headers=auth)
    assert analysis.status_code == 202
    analysis_id = analysis.get_json()["id"]
    assert_problem(client.get(f"/api/v1/analyses/{analysis_id}/results"), 409, "analysis_not_done")
    assert_problem(client.get(f"/api/v1/analyses/{analysis_id}/report"), 409)
    assert_problem(client.get(f"/api/v1/meshes/{mesh_id}/neighbors?weights=saliency:{analysis_id}"), 409)
    assert_problem(client.post(f"/api/v1/datasets/{dataset_id}/analyses", json={"K": 77, "T": 5}, headers=auth),
                   409, "parameters_not_computed")


# ------------------------------------------------------------------------------------------------ 413 / 415 / 422


def test_413_over_the_limits(make_app, auth):
    small = make_app(max_upload_bytes=4000).test_client()
    dataset_id = new_dataset(small, auth)
    big = sphere_obj(3)  # ~40 kB: over MAX_CONTENT_LENGTH, refused before the body is read
    body = assert_problem(upload(small, auth, dataset_id, [("big.obj", big * 3)]), 413)
    assert "limit" in body["detail"]
    medium = sphere_obj(2) + b"# " + b"x" * 2000 + b"\n"  # under the envelope, over the per-file limit
    assert 4000 < len(medium) < 4000 + 64 * 1024
    assert_problem(upload(small, auth, dataset_id, [("medium.obj", medium)]), 413, "file_too_large")
    few = make_app(max_vertices=200).test_client()
    assert_problem(upload(few, auth, dataset_id, [("sphere.obj", sphere_obj(3))]), 413, "too_many_vertices")
    assert mesh_total(small, dataset_id) == 0


def test_415_unknown_format(client, auth):
    dataset_id = new_dataset(client, auth)
    body = assert_problem(upload(client, auth, dataset_id, [("mesh.txt", sphere_obj())]), 415, "unsupported_format")
    assert ".off" in body["detail"]
    assert_problem(upload(client, auth, dataset_id, [("no_extension", sphere_obj())]), 415)
    assert mesh_total(client, dataset_id) == 0


@pytest.mark.parametrize(
    ("name", "content", "code"),
    [
        ("garbage.off", bytes(range(256)) * 4, None),
        ("empty.obj", b"", "empty_file"),
        ("quad.off", QUAD_OFF, "non_triangular_faces"),
        ("nan.obj", nan_obj(), "non_finite_coordinates"),
        ("tetrahedron.off", TETRAHEDRON_OFF, "too_few_vertices"),
    ],
)
def test_422_meshes_failing_validation(client, auth, name, content, code):
    dataset_id = new_dataset(client, auth)
    body = assert_problem(upload(client, auth, dataset_id, [(name, content)]), 422, code)
    assert body["detail"].startswith(name)
    assert mesh_total(client, dataset_id) == 0


def test_one_bad_file_rejects_the_whole_request(client, auth):
    dataset_id = new_dataset(client, auth)
    response = upload(client, auth, dataset_id, [("good.obj", sphere_obj()), ("bad.off", QUAD_OFF)])
    assert_problem(response, 422, "non_triangular_faces")
    assert mesh_total(client, dataset_id) == 0


def test_path_traversal_name_is_reduced_to_its_base_name(client, auth):
    dataset_id = new_dataset(client, auth)
    response = upload(client, auth, dataset_id, [("../../etc/passwd.obj", sphere_obj())])
    assert response.status_code == 202
    assert response.get_json()["meshes"][0]["name"] == "passwd.obj"


# ------------------------------------------------------------------------------------------------ 429


def test_429_upload_rate_limit_per_key(make_app, api_settings):
    limited = make_app(upload_rate_per_minute=2).test_client()  # Redis-backed: the broker is Redis
    _, key_a = create_key(api_settings)
    _, key_b = create_key(api_settings, role="admin")  # b uploads into a's dataset: an admin may
    a, b = ({"Authorization": f"Bearer {k}"} for k in (key_a, key_b))
    dataset_id = new_dataset(limited, a)
    assert upload(limited, a, dataset_id, [("s2.obj", sphere_obj(2)), ("s3.obj", sphere_obj(3))]).status_code == 202
    response = upload(limited, a, dataset_id, [("s4.obj", sphere_obj(4))])
    assert_problem(response, 429, "rate_limited")
    assert 1 <= int(response.headers["Retry-After"]) <= 60
    # another key has its own budget; the refused file was not stored
    assert upload(limited, b, dataset_id, [("s4.obj", sphere_obj(4))]).status_code == 202
    assert mesh_total(limited, dataset_id) == 3


def test_multipart_upload_of_a_real_file_stream(client, auth):
    """The upload reads the part as a stream (not only BytesIO): a 202 and the exact bytes back."""
    dataset_id = new_dataset(client, auth)
    content = sphere_obj()
    response = client.post(f"/api/v1/datasets/{dataset_id}/meshes",
                           data={"file": (io.BytesIO(content), "sphere.obj"), "label": "sphere"},
                           headers=auth, content_type="multipart/form-data")
    assert response.status_code == 202
    assert response.headers["Location"] == f"/api/v1/meshes/{response.get_json()['id']}"
    mesh = response.get_json()["meshes"][0]
    assert (mesh["label"], mesh["status"], mesh["n_vertices"]) == ("sphere", "queued", 642)
    download = client.get(f"/api/v1/meshes/{mesh['id']}/file")
    assert download.status_code == 200 and download.data == content
