"""Neighbours over HTTP (issue 13): any stored descriptor, every weights kind, the batch endpoint and its errors,
the read rate limit and its headers (two gunicorn processes sharing one index file:
tests/system/test_api_neighbors_gunicorn.py). Every answer is compared with a float64 brute-force ranking written
out here."""

from __future__ import annotations

import uuid

import numpy as np
import pytest

from tests.helpers import unique_name
from tests.neighbor_data import add_shapes

pytestmark = pytest.mark.services


def brute(X, positions, q, wd, k, exclude=None):
    """Rows of the k nearest by (d_w, position) and their distances, in float64."""
    d = (np.square(X - q) * wd).sum(axis=1)
    rows = np.arange(X.shape[0])
    if exclude is not None:
        rows = rows[rows != exclude]
    order = rows[np.lexsort((positions[rows], d[rows]))][:k]
    return order, d[order]


def imported_set(settings, rng, n=400, D=12, S=4):
    """An imported set with a non-pooled scale map and exact duplicates; returns (dataset id, mesh ids, X, scales)."""
    from service.storage import repository as repo
    from service.storage.db import session_scope

    X = rng.standard_normal((n, D))
    if n > 300:
        X[50:60] = X[49]  # ties decided by upload position only
        X[7] = X[300]
    scales = rng.permutation(np.arange(D) % S)
    names = [f"shape{i}" for i in range(n)]
    with session_scope(settings) as session:
        dataset = repo.get_or_create_dataset(session, unique_name("nnapi"))
        repo.import_descriptor_set(session, dataset, "MYDESC", names, [f"c{i % 5}" for i in range(n)], X, scales)
        dataset_id = dataset.id
    from sqlalchemy import select

    from service.storage.models import Mesh

    with session_scope(settings) as session:
        by_name = dict(session.execute(select(Mesh.name, Mesh.id).where(Mesh.dataset_id == dataset_id)).all())
    return dataset_id, [by_name[nm] for nm in names], X, scales


def saliency_analysis(settings, dataset_id, name, saliency):
    from service.storage import repository as repo
    from service.storage.db import session_scope
    from service.storage.models import Dataset

    with session_scope(settings) as session:
        analysis = repo.create_analysis(session, session.get(Dataset, dataset_id), {"descriptors": [name]})
        analysis.status, analysis.results = "done", {"saliency": {name: list(map(float, saliency))}}
        return analysis.id


def test_imported_descriptor_every_weights_kind_single_and_batch(client, api_settings):
    rng = np.random.default_rng(5)
    dataset_id, ids, X, scales = imported_set(api_settings, rng)
    positions = np.arange(len(ids))
    sal = np.array([0.3, -0.1, 0.05, 0.2])
    analysis_id = saliency_analysis(api_settings, dataset_id, "MYDESC", sal)
    w_sal = np.maximum(sal, 0) / np.maximum(sal, 0).sum()
    explicit = [0.0, 1.5, 0.25, 2.0]
    kinds = {"uniform": np.ones(4), f"saliency:{analysis_id}": w_sal, ",".join(map(str, explicit)): np.array(explicit)}
    for spec, w in kinds.items():
        wd = w[scales]
        for row in (49, 55, 7, 300, 0, 399):
            got = client.get(f"/api/v1/meshes/{ids[row]}/neighbors",
                             query_string={"descriptor": "MYDESC", "weights": spec, "k": 15})
            assert got.status_code == 200, got.get_data(as_text=True)
            body = got.get_json()
            rows, d = brute(X, positions, X[row], wd, 15, exclude=row)
            assert [n["id"] for n in body["neighbors"]] == [ids[r] for r in rows], spec
            np.testing.assert_allclose([n["distance"] for n in body["neighbors"]], d, rtol=1e-12, atol=1e-15)
            assert body["descriptor"] == "MYDESC" and body["collection_size"] == len(ids)
            assert body["weights"]["values"] == pytest.approx(list(w))
        # the batch: stored ids and raw vectors, answered in order, equal to the single queries
        vectors = rng.standard_normal((3, X.shape[1]))
        queries = [{"id": ids[49]}, {"vector": vectors[0].tolist()}, {"id": ids[7]}, {"vector": vectors[1].tolist()},
                   {"vector": X[55].tolist()}]
        got = client.post(f"/api/v1/datasets/{dataset_id}/neighbors",
                          json={"queries": queries, "descriptor": "MYDESC", "weights": spec, "k": 12})
        assert got.status_code == 200, got.get_data(as_text=True)
        results = got.get_json()["results"]
        expected = [brute(X, positions, X[49], wd, 12, 49), brute(X, positions, vectors[0], wd, 12),
                    brute(X, positions, X[7], wd, 12, 7), brute(X, positions, vectors[1], wd, 12),
                    brute(X, positions, X[55], wd, 12)]
        for result, (rows, d), q in zip(results, expected, queries, strict=False):
            assert [n["id"] for n in result["neighbors"]] == [ids[r] for r in rows], (spec, q.keys())
            np.testing.assert_allclose([n["distance"] for n in result["neighbors"]], d, rtol=1e-12, atol=1e-15)
        assert [r["query"]["index"] for r in results] == list(range(5)) and results[0]["query"]["id"] == ids[49]


def problem(response, status, code=None):
    assert response.status_code == status, response.get_data(as_text=True)
    assert response.headers["Content-Type"] == "application/problem+json"
    body = response.get_json()
    if code is not None:
        assert body["code"] == code, body
    return body


def test_batch_errors_are_problem_documents(client, api_settings):
    rng = np.random.default_rng(6)
    dataset_id, ids, X, _ = imported_set(api_settings, rng, n=50, D=8, S=4)
    url = f"/api/v1/datasets/{dataset_id}/neighbors"
    base = {"descriptor": "MYDESC"}
    assert "7 values" in problem(client.post(url, json={**base, "queries": [{"vector": [0.0] * 7}]}), 422,
                               "vector_length")["detail"]
    raw = '{"descriptor": "MYDESC", "queries": [{"vector": [NaN, 0, 0, 0, 0, 0, 0, 0]}]}'
    problem(client.post(url, data=raw, content_type="application/json"), 422, "non_finite_vector")
    raw = '{"descriptor": "MYDESC", "queries": [{"vector": [1e400, 0, 0, 0, 0, 0, 0, 0]}]}'  # overflows to inf
    problem(client.post(url, data=raw, content_type="application/json"), 422, "non_finite_vector")
    assert str(10**9) in problem(client.post(url, json={**base, "queries": [{"id": ids[0]}, {"id": 10**9}]}), 404,
                                 "mesh_not_found")["detail"]
    other, other_ids, _, _ = imported_set(api_settings, rng, n=5, D=8, S=4)
    problem(client.post(url, json={**base, "queries": [{"id": other_ids[0]}]}), 404, "mesh_not_found")
    for k in (0, 1001):
        problem(client.post(url, json={**base, "k": k, "queries": [{"id": ids[0]}]}), 400, "invalid_request")
    problem(client.post(url, json={**base, "queries": [{"id": ids[0]}] * 1001}), 422, "too_many_queries")
    problem(client.post(url, json={**base, "queries": []}), 400, "invalid_request")
    problem(client.post(url, json={**base, "queries": [{"id": ids[0], "vector": [0.0] * 8}]}), 400,
            "invalid_request")
    problem(client.post(url, json={"descriptor": "NOPE", "queries": [{"id": ids[0]}]}), 400, "unknown_descriptor")
    problem(client.post(url, json={**base, "weights": "1,2", "queries": [{"id": ids[0]}]}), 400, "invalid_weights")
    problem(client.post(f"/api/v1/datasets/{10**9}/neighbors", json={**base, "queries": [{"id": ids[0]}]}), 404)
    # a thousand queries are fine, answered in order
    ok = client.post(url, json={**base, "k": 3, "queries": [{"id": ids[i % 50]} for i in range(1000)]})
    assert ok.status_code == 200 and len(ok.get_json()["results"]) == 1000
    assert ok.get_json()["results"][999]["query"]["id"] == ids[999 % 50]


def test_reads_are_rate_limited_with_headers(make_app, api_settings):
    app = make_app(read_rate_per_minute=4)
    client = app.test_client()
    client.environ_base["REMOTE_ADDR"] = f"10.{uuid.uuid4().int % 250}.{uuid.uuid4().int % 250}.7"  # own window
    rng = np.random.default_rng(7)
    dataset_id, ids, _, _ = imported_set(api_settings, rng, n=20, D=8, S=4)
    first = client.get(f"/api/v1/datasets/{dataset_id}")
    assert first.status_code == 200
    assert first.headers["RateLimit-Limit"] == "4" and first.headers["RateLimit-Remaining"] == "3"
    assert 0 < int(first.headers["RateLimit-Reset"]) <= 60 and first.headers["RateLimit-Policy"] == "4;w=60"
    # a batch of 3 queries counts 3: 1 left, so it is refused and nothing is recorded
    refused = client.post(f"/api/v1/datasets/{dataset_id}/neighbors",
                          json={"descriptor": "MYDESC", "queries": [{"id": i} for i in ids[:4]]})
    body = problem(refused, 429, "rate_limited")
    assert int(refused.headers["Retry-After"]) >= 1 and "read rate limit" in body["detail"]
    assert client.get(f"/api/v1/meshes/{ids[0]}/neighbors?descriptor=MYDESC").headers["RateLimit-Remaining"] == "1"
    assert client.get(f"/api/v1/meshes/{ids[1]}").headers["RateLimit-Remaining"] == "0"
    over = client.get(f"/api/v1/meshes/{ids[1]}")
    problem(over, 429, "rate_limited")
    assert int(over.headers["Retry-After"]) >= 1 and over.headers["RateLimit-Remaining"] == "0"
    assert client.get("/healthz").status_code == 200 and "RateLimit-Limit" not in client.get("/healthz").headers
    # another client address has its own window
    client.environ_base["REMOTE_ADDR"] = "10.255.255.1" if client.environ_base["REMOTE_ADDR"] != "10.255.255.1" \
        else "10.255.255.2"
    assert client.get(f"/api/v1/meshes/{ids[1]}").status_code == 200


def test_batch_endpoint_is_in_the_openapi_document(client):
    spec = client.get("/openapi.json").get_json()
    op = spec["paths"]["/api/v1/datasets/{dataset_id}/neighbors"]["post"]
    assert {"200", "400", "404", "409", "422", "429"} <= set(op["responses"])
    body = op["requestBody"]["content"]["application/json"]["schema"]
    ref = body["$ref"].rsplit("/", 1)[1]
    props = spec["components"]["schemas"][ref]["properties"]
    assert {"queries", "k", "descriptor", "weights"} <= set(props)
    assert "RateLimit" in spec["info"]["description"]


def test_builtin_families_with_their_own_scale_maps(client, api_settings):
    """ShapeDNA (D = K, bands of eigenvalues as scales): explicit weights per band, exact against brute force."""
    from service import descriptors as desc
    from service.storage import repository as repo
    from service.storage.db import session_scope
    params = desc.DescriptorParams("ShapeDNA", api_settings.k, desc.SHAPEDNA_T)
    rng = np.random.default_rng(12)
    X = rng.random((40, params.n_dims))
    X[5] = X[6]
    with session_scope(api_settings) as session:
        dataset = repo.get_or_create_dataset(session, unique_name("nnfam"))
        dataset_id = dataset.id
    ids = add_shapes(api_settings, dataset_id, X, key=params.key)
    w = rng.uniform(0, 1, desc.SHAPEDNA_T)
    spec = ",".join(f"{x:.6f}" for x in w)
    wd = np.array([float(f"{x:.6f}") for x in w])[desc.scale_map(params)]
    for row in (5, 6, 0):
        got = client.get(f"/api/v1/meshes/{ids[row]}/neighbors", query_string={"descriptor": "ShapeDNA",
                                                                                "weights": spec, "k": 6})
        assert got.status_code == 200, got.get_data(as_text=True)
        rows, d = brute(X, np.arange(40), X[row], wd, 6, exclude=row)
        assert [n["id"] for n in got.get_json()["neighbors"]] == [ids[r] for r in rows]
        np.testing.assert_allclose([n["distance"] for n in got.get_json()["neighbors"]], d, rtol=1e-12, atol=1e-15)
        assert got.get_json()["parameters"] == params.key


def test_read_rate_reservations_never_admit_over_the_limit_across_processes(celery_settings):
    """Two limiters (two API processes) reserving slots for one identity: never more than the limit admitted in
    the window, at most ``reserve`` slots per process lost, and far fewer Redis round trips than reads."""
    from api.auth import RedisRateLimiter

    name = f"test-{uuid.uuid4().hex[:8]}"
    a, b = (RedisRateLimiter(celery_settings.broker_url, 300, name=name, reserve=3) for _ in range(2))
    calls = 0
    for limiter in (a, b):
        script = limiter._script

        def counted(*args, _script=script, **kw):
            nonlocal calls
            calls += 1
            return _script(*args, **kw)

        limiter._script = counted
    admitted = [(a, b)[i % 3 == 0].check("addr:x").allowed for i in range(400)]
    assert 300 - 2 * 3 <= sum(admitted) <= 300
    assert not any(admitted[310:]) and calls < 400 / 2
    assert b.check("addr:x").remaining == 0
