"""Every operation of the OpenAPI document, fuzzed: 0 responses with status 500 and 0 non-JSON error bodies.

- ``test_every_operation_survives_hostile_values`` (default run, deterministic): for every operation of
  ``/openapi.json``, each path parameter, query parameter and JSON member in turn gets each of a fixed list of
  hostile values (NUL and other control characters, 100,000-deep nesting, huge and fractional numbers, wrong
  types, long strings), with a valid key.
- ``test_schemathesis_fuzz`` (slow): schemathesis generates requests from the same document (its positive and
  negative phases, a seeded database of one dataset with meshes, descriptors and an analysis), with the same
  assertions.

Assertions for every response: status < 500; an error is ``application/problem+json`` whose body parses as
strict JSON (no NaN/Infinity); a JSON success body parses as strict JSON too.
"""

from __future__ import annotations

import io
import json
import re
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.errors import Unsatisfiable

from tests.helpers import sphere_obj

pytestmark = pytest.mark.services

HOSTILE_STRINGS = ["\x00", "a\x00b", "\x1f", "\x7f", "\u0085", "%00", "", " ", "x" * 5000, "../../etc/passwd",
                   "'; DROP TABLE meshes; --", "[text](https://example.org/x)", "<script>alert(1)</script>",
                   "\ud7ff\ue000", "NaN", "Infinity", "-1", "1e400", "true"]
HOSTILE_NUMBERS = [0, -1, 2**31, 2**63, 2**64 + 1, 1e308, 2.5, -0.0, True, None, "1", [], {}]


def _refuse_constant(name: str):
    raise ValueError(f"{name} is not JSON")


def check_response(response, what: str) -> None:
    """The assertions of this module for one response."""
    text = response.get_data(as_text=True)
    assert response.status_code < 500, (what, response.status_code, text[:500])
    content_type = response.headers.get("Content-Type", "")
    if response.status_code >= 400:
        assert content_type == "application/problem+json", (what, response.status_code, content_type, text[:300])
    if "json" in content_type and response.status_code not in (204, 304):
        json.loads(text, parse_constant=_refuse_constant)


def deep(depth: int = 100_000) -> str:
    return "[" * depth + "]" * depth


def operations(client) -> list[tuple[str, str, dict]]:
    spec = client.get("/openapi.json").get_json()
    return [(path, method, op) for path, methods in spec["paths"].items() for method, op in methods.items()
            if method in ("get", "post", "put", "patch", "delete")]


def _json_schema(spec: dict, op: dict) -> dict | None:
    content = (op.get("requestBody") or {}).get("content") or {}
    schema = (content.get("application/json") or {}).get("schema")
    if schema and "$ref" in schema:
        schema = spec["components"]["schemas"][schema["$ref"].rsplit("/", 1)[-1]]
    return schema


@pytest.fixture()
def seeded(client, auth, api_settings):
    """A dataset with one uploaded mesh (ids that exist, so that fuzzed values reach past the lookups)."""
    name = f"fuzz-{time.time_ns()}"
    dataset_id = client.post("/api/v1/datasets", json={"name": name}, headers=auth).get_json()["id"]
    upload = client.post(f"/api/v1/datasets/{dataset_id}/meshes", headers=auth,
                         data={"file": (io.BytesIO(sphere_obj(2)), "s.obj"), "label": "ball"})
    mesh_id = upload.get_json()["id"]
    return {"dataset_id": dataset_id, "mesh_id": mesh_id, "analysis_id": 1, "other_id": mesh_id, "name": "fig"}


def _fill(path: str, values: dict, override: tuple[str, str] | None = None) -> str:
    def value(match: re.Match) -> str:
        key = match.group(1)
        if override and override[0] == key:
            return override[1]
        return str(values.get(key, 1))

    return re.sub(r"\{(\w+)\}", value, path)


def test_every_operation_survives_hostile_values(client, auth, seeded):
    from urllib.parse import quote

    spec = client.get("/openapi.json").get_json()
    calls = 0
    for path, method, op in operations(client):
        call = getattr(client, method)
        params = op.get("parameters") or []
        for p in params:
            for bad in HOSTILE_STRINGS[:8] + ["99999999999999999999", "2.5", "-5"]:
                if p["in"] == "path":
                    url = _fill(path, seeded, (p["name"], quote(bad, safe="")))
                elif p["in"] == "query":
                    url = _fill(path, seeded) + f"?{p['name']}={quote(bad, safe='')}"
                else:
                    continue
                check_response(call(url, headers=auth), f"{method.upper()} {url}")
                calls += 1
        schema = _json_schema(spec, op)
        if schema is not None:
            url = _fill(path, seeded)
            for raw in (deep(), '{"a":' * 30_000 + "1" + "}" * 30_000, "{", '"\\u0000"', "NaN", "[]", "null",
                        '{"name": "\\u0000"}', b"\xff\xfe".decode("latin-1")):
                check_response(call(url, data=raw, content_type="application/json", headers=auth),
                               f"{method.upper()} {url} {raw[:20]!r}")
                calls += 1
            for member in (schema.get("properties") or {"x": {}}):
                for bad in HOSTILE_STRINGS + HOSTILE_NUMBERS + [deep(50)]:
                    body = {member: json.loads(bad) if bad == deep(50) else bad}
                    check_response(call(url, json=body, headers=auth), f"{method.upper()} {url} {member}={bad!r:.40}")
                    calls += 1
    assert calls > 500


@pytest.fixture()
def fuzz_schema(app):
    import schemathesis

    return schemathesis.openapi.from_wsgi("/openapi.json", app)


def _check_case(case, response) -> None:
    status = response.status_code
    text = response.content.decode("utf-8", errors="replace")  # binary bodies (PNG, geometry) too
    assert status < 500, (case.method, case.formatted_path, case.query, case.body, status, text[:500])
    content_type = (response.headers.get("content-type") or [""])[0]  # lowercase names, lists of values
    if status >= 400:
        assert content_type == "application/problem+json", (case.method, case.formatted_path, content_type)
    if "json" in content_type and status not in (204, 304):  # no body at all
        try:
            json.loads(text, parse_constant=_refuse_constant)
        except ValueError as exc:
            raise AssertionError((case.method, case.formatted_path, status, content_type, text[:300])) from exc


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["positive", "negative"])
def test_schemathesis_fuzz(fuzz_schema, auth, seeded, mode):
    """schemathesis' own generation over every operation (pytest 9 cannot run its lazy ``from_fixture``
    parametrisation, so each operation's strategy is drawn here with Hypothesis directly); ids of the seeded
    dataset and mesh are used for the path half of the time."""
    from schemathesis.generation.modes import GenerationMode

    generation = GenerationMode(mode)
    operations = [result.ok() for result in fuzz_schema.get_all_operations()]
    assert len(operations) > 15
    for operation in operations:
        names = [p.name for p in operation.path_parameters]
        known = {name: seeded[name] for name in names if name in seeded}
        strategy = st.one_of(operation.as_strategy(generation),
                             operation.as_strategy(generation, path_parameters=known) if known else st.nothing())

        @given(case=strategy)
        @settings(max_examples=30, deadline=None, derandomize=True, database=None,
                  suppress_health_check=list(HealthCheck))
        def run(case):
            _check_case(case, case.call(headers=auth))

        try:
            run()
        except Unsatisfiable:  # negative mode of an operation without anything to break (GET /healthz)
            assert generation is GenerationMode.NEGATIVE and not operation.query and not names
