"""Keyset pagination, RFC 8288 Link headers and the name/sha256 filters of the API's lists (real PostgreSQL)."""

from __future__ import annotations

import re
from urllib.parse import parse_qs, urlparse

import pytest

from tests.helpers import new_dataset, sphere_obj, upload

pytestmark = pytest.mark.services

LINK = re.compile(r'<([^>]+)>; rel="([a-z]+)"')


def links(response) -> dict[str, str]:
    """``{rel: path?query}`` of the response's Link header."""
    found = {}
    for url, rel in LINK.findall(response.headers.get("Link", "")):
        parsed = urlparse(url)
        found[rel] = f"{parsed.path}?{parsed.query}"
    return found


@pytest.fixture()
def seven_meshes(client, auth):
    """A dataset of 7 distinct meshes (queued; listing needs no computation): (dataset id, [mesh docs])."""
    dataset_id = new_dataset(client, auth, "paging")
    files = [(f"m{i}.obj", sphere_obj(2) + f"# {i}\n".encode()) for i in range(7)]
    response = upload(client, auth, dataset_id, files, label="ball")
    assert response.status_code == 202, response.get_data(as_text=True)
    return dataset_id, response.get_json()["meshes"]


def test_keyset_pages_follow_link_headers_to_the_end(client, seven_meshes):
    dataset_id, meshes = seven_meshes
    url, seen, pages = f"/api/v1/datasets/{dataset_id}/meshes?limit=3&class=ball", [], 0
    while url:
        response = client.get(url)
        assert response.status_code == 200, response.get_data(as_text=True)
        body = response.get_json()
        assert "total" not in body  # keyset pages count nothing
        seen += [m["id"] for m in body["items"]]
        pages += 1
        url = links(response).get("next")
        assert (url is None) == (body["next_after"] is None)
        if url:
            assert parse_qs(urlparse(url).query)["class"] == ["ball"]  # filters carry over
    assert seen == [m["id"] for m in meshes]
    assert pages == 3


def test_keyset_after_skips_to_the_position(client, seven_meshes):
    dataset_id, meshes = seven_meshes
    first = client.get(f"/api/v1/datasets/{dataset_id}/meshes?limit=2").get_json()
    rest = client.get(f"/api/v1/datasets/{dataset_id}/meshes?after={first['next_after']}&limit=100").get_json()
    assert [m["id"] for m in first["items"] + rest["items"]] == [m["id"] for m in meshes]
    assert rest["next_after"] is None


def test_name_and_sha256_filters_select_one_mesh(client, seven_meshes):
    dataset_id, meshes = seven_meshes
    target = meshes[4]
    by_name = client.get(f"/api/v1/datasets/{dataset_id}/meshes?name={target['name']}").get_json()
    by_hash = client.get(f"/api/v1/datasets/{dataset_id}/meshes?sha256={target['sha256']}&limit=10").get_json()
    assert [m["id"] for m in by_name["items"]] == [target["id"]]
    assert by_name["total"] == 1
    assert [m["id"] for m in by_hash["items"]] == [target["id"]]
    bad = client.get(f"/api/v1/datasets/{dataset_id}/meshes?sha256=XYZ")
    assert bad.status_code == 400  # query arguments that fail validation, like every list's


def test_page_number_mode_keeps_its_fields_and_links(client, seven_meshes):
    dataset_id, meshes = seven_meshes
    response = client.get(f"/api/v1/datasets/{dataset_id}/meshes?page=2&per_page=3")
    body = response.get_json()
    assert (body["total"], body["page"], body["per_page"]) == (7, 2, 3)
    assert [m["id"] for m in body["items"]] == [m["id"] for m in meshes[3:6]]
    rels = links(response)
    assert set(rels) == {"first", "prev", "next", "last"}
    assert parse_qs(urlparse(rels["last"]).query)["page"] == ["3"]


def test_datasets_filter_by_name_and_keyset(client, auth, seven_meshes):
    dataset_id, _ = seven_meshes
    name = client.get(f"/api/v1/datasets/{dataset_id}").get_json()["name"]
    found = client.get(f"/api/v1/datasets?name={name}").get_json()["items"]
    assert [d["id"] for d in found] == [dataset_id]
    assert client.get("/api/v1/datasets?name=no-such-dataset-xyz").get_json()["items"] == []
    others = [new_dataset(client, auth, "paging-ds") for _ in range(3)]
    url, seen = f"/api/v1/datasets?after={dataset_id - 1}&limit=2", []
    while url:
        response = client.get(url)
        seen += [d["id"] for d in response.get_json()["items"]]
        url = links(response).get("next")
    assert seen[:4] == [dataset_id] + others
    assert seen == sorted(seen)
