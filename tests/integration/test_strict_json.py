"""Every JSON body the API writes is strict JSON (issue 28): no NaN, Infinity or -Infinity, whatever the input.

The serialisation point is ``api.serialize.StrictJSONProvider`` (the app's ``app.json``). The test over every
endpoint seeds a dataset whose imported descriptors lie near the float64 limit (squared distances between them
overflow to infinity) and calls every operation of the OpenAPI document with its ids, then the neighbour queries
that overflow (a stored shape of that set, and a raw query vector of 1e200): each answer must parse with a
parser that refuses the non-standard constants.
"""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest

from tests.helpers import unique_name


def strict(text: str):
    def refuse(name: str):
        raise AssertionError(f"{name} in a response body: not JSON")

    return json.loads(text, parse_constant=refuse)


def test_the_provider_writes_null_for_non_finite_numbers(make_app):
    app = make_app()
    with app.app_context():
        from flask import json as flask_json

        text = flask_json.dumps({"a": float("inf"), "b": [1.0, float("nan"), {"c": -float("inf")}], "d": (2.5,)})
        assert strict(text) == {"a": None, "b": [1.0, None, {"c": None}], "d": [2.5]}
        assert strict(flask_json.dumps({"x": 1e308})) == {"x": 1e308}  # finite extremes are kept as they are
        response = app.json.response({"distance": math.inf})
        assert strict(response.get_data(as_text=True)) == {"distance": None}


def huge_set(settings, rng, n=12, D=8):
    """An imported set of values ~1e300: every squared difference overflows float64."""
    from sqlalchemy import select

    from service.storage import repository as repo
    from service.storage.db import session_scope
    from service.storage.models import Mesh

    X = rng.choice([-1.0, 1.0], size=(n, D)) * 10.0 ** rng.uniform(299, 307, size=(n, D))
    names = [f"h{i}" for i in range(n)]
    with session_scope(settings) as session:
        dataset = repo.get_or_create_dataset(session, unique_name("strict"))
        repo.import_descriptor_set(session, dataset, "HUGE", names, [f"c{i % 3}" for i in range(n)], X)
        dataset_id = dataset.id
    with session_scope(settings) as session:
        ids = [row[0] for row in session.execute(select(Mesh.id).where(Mesh.dataset_id == dataset_id))]
    return dataset_id, sorted(ids), X


@pytest.mark.services
def test_every_endpoint_answers_strict_json_even_when_distances_overflow(client, auth, api_settings):
    dataset_id, ids, X = huge_set(api_settings, np.random.default_rng(28))
    values = {"dataset_id": dataset_id, "mesh_id": ids[0], "other_id": ids[1], "analysis_id": 1, "name": "x"}
    spec = client.get("/openapi.json").get_json()
    checked = 0
    for path, methods in spec["paths"].items():
        if "get" not in methods:
            continue
        url = re.sub(r"\{(\w+)\}", lambda m: str(values.get(m.group(1), 1)), path)
        for query in ("", "?descriptor=HUGE", "?descriptor=HUGE&weights=" + ",".join(["1e300"] * 4)):
            response = client.get(url + query, headers=auth)
            assert response.status_code < 500, (url + query, response.get_data(as_text=True)[:300])
            if "json" in response.headers.get("Content-Type", "") and response.status_code != 304:
                strict(response.get_data(as_text=True))
                checked += 1
    assert checked >= 2 * len(spec["paths"])
    # the overflowing neighbour answers, one stored shape and raw vectors
    for k in (1, 5, 11):
        response = client.get(f"/api/v1/meshes/{ids[0]}/neighbors?descriptor=HUGE&k={k}", headers=auth)
        assert response.status_code < 500
        strict(response.get_data(as_text=True))
    body = {"descriptor": "HUGE", "k": 5, "queries": [{"vector": [1e200] * X.shape[1]}, {"id": ids[2]},
                                                      {"vector": [-1.7e308] * X.shape[1]}]}
    response = client.post(f"/api/v1/datasets/{dataset_id}/neighbors", json=body, headers=auth)
    assert response.status_code < 500, response.get_data(as_text=True)[:300]
    doc = strict(response.get_data(as_text=True))
    if response.status_code == 200:
        for result in doc["results"]:
            for neighbour in result["neighbors"]:
                assert neighbour["distance"] is None or math.isfinite(neighbour["distance"])
