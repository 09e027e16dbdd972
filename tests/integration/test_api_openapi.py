"""/openapi.json is a valid OpenAPI 3 document, real responses conform to it, and a bounded fuzzing pass finds
no 500 (schemathesis against the document, with a valid key so that write endpoints are reached too)."""

from __future__ import annotations

import time
import uuid
from collections import Counter

import numpy as np
import pytest

from tests.helpers import sphere_obj, upload

pytestmark = pytest.mark.services

FUZZ_SECONDS = 50  # the whole fuzzing pass stops after this (checked between examples)
REQUIRED_PATHS = {
    "/api/v1/datasets": {"get", "post"},
    "/api/v1/datasets/{dataset_id}": {"get"},
    "/api/v1/datasets/{dataset_id}/meshes": {"get", "post"},
    "/api/v1/meshes/{mesh_id}": {"get", "delete"},
    "/api/v1/meshes/{mesh_id}/file": {"get"},
    "/api/v1/meshes/{mesh_id}/neighbors": {"get"},
    "/api/v1/search": {"post"},
    "/api/v1/datasets/{dataset_id}/analyses": {"post"},
    "/api/v1/analyses/{analysis_id}": {"get"},
    "/api/v1/analyses/{analysis_id}/results": {"get"},
    "/api/v1/analyses/{analysis_id}/report": {"get"},
    "/api/v1/analyses/{analysis_id}/figures/{name}.png": {"get"},
    "/healthz": {"get"},
    "/readyz": {"get"},
}


@pytest.fixture()
def spec(client) -> dict:
    response = client.get("/openapi.json")
    assert response.status_code == 200
    return response.get_json()


def assert_conforms(spec: dict, path: str, method: str, response) -> None:
    """Validate a real response (status, media type, body) against the document's schema for it."""
    from openapi_schema_validator import OAS30Validator

    responses = spec["paths"][path][method]["responses"]
    documented = responses.get(str(response.status_code)) or responses["default"]
    if "$ref" in documented:
        documented = spec["components"]["responses"][documented["$ref"].rsplit("/", 1)[-1]]
    content = documented.get("content")
    if not content:
        return
    assert response.mimetype in content, (response.mimetype, list(content))
    schema = {**content[response.mimetype]["schema"], "components": spec["components"]}
    OAS30Validator(schema).validate(response.get_json())


def test_document_is_valid_openapi_3_with_every_path(spec):
    from openapi_spec_validator import validate

    validate(spec)
    assert spec["openapi"].startswith("3.")
    for path, methods in REQUIRED_PATHS.items():
        assert methods <= set(spec["paths"][path]), path
    upload_op = spec["paths"]["/api/v1/datasets/{dataset_id}/meshes"]["post"]
    assert "multipart/form-data" in upload_op["requestBody"]["content"]
    assert upload_op["security"] == [{"bearerAuth": []}]
    assert "search_max_vertices" in spec["paths"]["/api/v1/search"]["post"]["description"]
    assert "20000 vertices" in spec["info"]["description"]
    problem = spec["components"]["responses"]["NOT_FOUND"]["content"]
    assert "application/problem+json" in problem


def test_real_responses_conform_to_the_document(client, auth, spec, api_settings):
    from service.descriptors import DescriptorParams
    from service.storage import repository as repo
    from service.storage.db import session_scope

    created = client.post("/api/v1/datasets", json={"name": f"oas-{time.time_ns()}"}, headers=auth)
    assert_conforms(spec, "/api/v1/datasets", "post", created)
    dataset_id = created.get_json()["id"]
    assert_conforms(spec, "/api/v1/datasets", "get", client.get("/api/v1/datasets"))
    assert_conforms(spec, "/api/v1/datasets/{dataset_id}", "get", client.get(f"/api/v1/datasets/{dataset_id}"))
    uploaded = upload(client, auth, dataset_id, [(f"s{s}.obj", sphere_obj(s)) for s in (2, 3, 4)], label="sphere")
    assert_conforms(spec, "/api/v1/datasets/{dataset_id}/meshes", "post", uploaded)
    ids = [m["id"] for m in uploaded.get_json()["meshes"]]

    # Descriptors stored as a worker would (random unit vectors): the neighbours document can be checked.
    rng = np.random.default_rng(0)
    with session_scope(api_settings) as session:
        for mesh_id in ids:
            vector = rng.random(64)
            repo.save_descriptors(session, mesh_id, {DescriptorParams("WKS"): vector / np.linalg.norm(vector)})
            repo.set_mesh_status(session, mesh_id, "done")
    listing = client.get(f"/api/v1/datasets/{dataset_id}/meshes?status=done&per_page=2")
    assert listing.get_json()["total"] == 3 and len(listing.get_json()["items"]) == 2
    assert_conforms(spec, "/api/v1/datasets/{dataset_id}/meshes", "get", listing)
    assert_conforms(spec, "/api/v1/meshes/{mesh_id}", "get", client.get(f"/api/v1/meshes/{ids[0]}"))
    near = client.get(f"/api/v1/meshes/{ids[0]}/neighbors?k=5")
    assert [n["rank"] for n in near.get_json()["neighbors"]] == [1, 2]  # k capped at the other shapes
    assert_conforms(spec, "/api/v1/meshes/{mesh_id}/neighbors", "get", near)
    analysis = client.post(f"/api/v1/datasets/{dataset_id}/analyses", json={"seed": 3}, headers=auth)
    assert_conforms(spec, "/api/v1/datasets/{dataset_id}/analyses", "post", analysis)
    analysis_id = analysis.get_json()["id"]
    assert_conforms(spec, "/api/v1/analyses/{analysis_id}", "get", client.get(f"/api/v1/analyses/{analysis_id}"))
    for path, response in [
        ("/api/v1/meshes/{mesh_id}", client.get("/api/v1/meshes/999999999")),
        ("/api/v1/datasets", client.post("/api/v1/datasets", json={})),
        ("/api/v1/datasets/{dataset_id}/meshes", upload(client, auth, dataset_id, [("x.txt", b"1")])),
        ("/api/v1/analyses/{analysis_id}/results", client.get(f"/api/v1/analyses/{analysis_id}/results")),
    ]:
        assert response.status_code >= 400
        method = "post" if path in ("/api/v1/datasets", "/api/v1/datasets/{dataset_id}/meshes") else "get"
        assert_conforms(spec, path, method, response)
    assert_conforms(spec, "/healthz", "get", client.get("/healthz"))
    ready = client.get("/readyz")
    assert ready.get_json() == {"status": "ready", "checks": {"database": "ok", "broker": "ok"}}
    assert_conforms(spec, "/readyz", "get", ready)


def test_readiness_reports_a_broker_that_does_not_answer(make_app):
    down = make_app(broker_url="redis://127.0.0.1:1/0").test_client().get("/readyz")
    assert down.status_code == 503
    assert down.get_json()["checks"]["broker"].startswith("error") and down.get_json()["checks"]["database"] == "ok"


def test_request_id_is_echoed_and_generated(client):
    assert client.get("/healthz", headers={"X-Request-ID": "trace-42"}).headers["X-Request-ID"] == "trace-42"
    generated = client.get("/api/v1/meshes/999999999")
    assert len(generated.headers["X-Request-ID"]) == 32
    assert generated.get_json()["request_id"] == generated.headers["X-Request-ID"]
    assert client.get("/healthz", headers={"X-Request-ID": "bad id; x"}).headers["X-Request-ID"] != "bad id; x"


@pytest.fixture()
def fuzz_app(api_settings, pg_url):
    """The app on a database of its own: the fuzzer's valid key deletes and creates whatever ids it guesses."""
    from dataclasses import replace

    from api import create_app
    from service.storage.db import upgrade
    from tests.helpers import create_database, create_key, drop_database

    name = f"scalescope_api_fuzz_{uuid.uuid4().hex[:8]}"
    settings = replace(api_settings, database_url=create_database(name))
    upgrade(settings)
    _, key = create_key(settings)
    try:
        yield create_app(settings), {"Authorization": f"Bearer {key}"}
    finally:
        from service.storage.db import dispose_engines

        dispose_engines()
        drop_database(name)


def test_fuzzing_finds_no_server_error(fuzz_app):
    """schemathesis generates requests from /openapi.json for every operation; none may answer 5xx."""
    import schemathesis
    from hypothesis import HealthCheck, given, settings

    app, auth = fuzz_app
    schema = schemathesis.openapi.from_wsgi("/openapi.json", app)
    deadline = time.monotonic() + FUZZ_SECONDS
    failures: list[str] = []
    counted = {"calls": 0}
    statuses: Counter[int] = Counter()
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 15

    for operation in operations:
        if time.monotonic() > deadline:
            break

        @settings(max_examples=40, deadline=None, database=None, derandomize=True,
                  suppress_health_check=list(HealthCheck))
        @given(case=operation.as_strategy())
        def exercise(case):
            if time.monotonic() > deadline:
                return
            case.headers = {**(case.headers or {}), **auth}  # a valid key, so writes get past authentication
            response = case.call()
            counted["calls"] += 1
            statuses[response.status_code] += 1
            if response.status_code >= 500:
                failures.append(f"{case.method} {case.formatted_path} -> {response.status_code}: "
                                f"{response.text[:200]}")
            elif response.status_code >= 400:
                content_type = response.headers.get("content-type") or response.headers.get("Content-Type")
                content_type = content_type[0] if isinstance(content_type, list) else content_type
                assert content_type == "application/problem+json", (case.method, case.formatted_path)

        exercise()
    print(f"fuzzing: {counted['calls']} requests over {len(operations)} operations, statuses {dict(statuses)}")
    assert counted["calls"] >= 50
    assert sum(n for code, n in statuses.items() if code < 300) > 0  # not everything was refused
    assert not failures, "\n".join(failures[:10])
