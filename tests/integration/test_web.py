"""The dashboard's server side on the real PostgreSQL: pages, escaping, CSP, the signature/geometry/thumbnail
endpoints, validators (ETag, 304) and report.html. The browser drives the same pages in tests/system/test_browser.py."""

from __future__ import annotations

import html
import re
from dataclasses import replace

import numpy as np
import pytest
from markupsafe import escape

from tests.helpers import create_key
from tests.web_helpers import HOSTILE_LABEL, HOSTILE_NAME, WebData, build_web_data

pytestmark = [pytest.mark.services, pytest.mark.shared]
INLINE_SCRIPT = re.compile(r"<script(?![^>]*\bsrc=)[^>]*>", re.I)


@pytest.fixture(scope="module")
def web_data(pg_settings) -> WebData:
    return build_web_data(pg_settings)


@pytest.fixture(scope="module")
def web_settings(pg_settings):
    return replace(pg_settings, log_level="WARNING")


@pytest.fixture(scope="module")
def client(web_settings):
    from api import create_app

    return create_app(web_settings).test_client()


def page(client, path: str, status: int = 200) -> str:
    response = client.get(path)
    assert response.status_code == status, (path, response.get_data(as_text=True)[:500])
    csp = response.headers["Content-Security-Policy"]
    assert "script-src 'self'" in csp and "unsafe-inline" not in csp.split("script-src")[1].split(";")[0]
    text = response.get_data(as_text=True)
    assert not INLINE_SCRIPT.search(text), f"{path} has an inline script"
    return text


def test_every_page_renders_and_shows_untrusted_text_as_text(client, web_data):
    paths = ["/", f"/datasets/{web_data.dataset_id}", f"/datasets/{web_data.dataset_id}?status=done&page=1",
             f"/analyses/{web_data.analysis_id}", *(f"/meshes/{m}" for m in web_data.mesh_ids[:2])]
    for path in paths:
        text = page(client, path)
        assert HOSTILE_LABEL not in text and HOSTILE_NAME not in text
        assert "onerror=" not in text.replace("onerror=&", "")  # only ever as escaped text
    index = page(client, "/")
    assert html.escape(web_data.dataset_name) in index and f"/analyses/{web_data.analysis_id}" in index
    dataset = page(client, f"/datasets/{web_data.dataset_id}")
    assert str(escape(HOSTILE_NAME)) in dataset and str(escape(HOSTILE_LABEL)) in dataset
    assert dataset.count("data-mesh-id=") == len(web_data.mesh_ids)
    only = client.get(f"/datasets/{web_data.dataset_id}", query_string={"class": HOSTILE_LABEL}).get_data(as_text=True)
    assert only.count("data-mesh-id=") == 4
    report = page(client, f"/analyses/{web_data.analysis_id}")
    assert "<table" in report and f"/api/v1/analyses/{web_data.analysis_id}/figures/" in report
    assert "verdict verdict-" in report and 'class="align-right"' in report
    assert " style=" not in report  # inline CSS would be refused by the CSP
    assert client.get("/datasets/999999").status_code == 404
    assert client.get("/meshes/2147483647").status_code == 404


def test_markdown_report_converts_every_table_and_figure(client, web_data):
    md = client.get(f"/api/v1/analyses/{web_data.analysis_id}/report").get_data(as_text=True)
    body = page(client, f"/analyses/{web_data.analysis_id}")
    n_tables = len(re.findall(r"^\|( ?:?-{3,}:? ?\|)+$", md, flags=re.M))
    assert n_tables > 5 and body.count("<table") == n_tables
    n_figures = len(re.findall(r"^!\[", md, flags=re.M))
    report = body.split('id="report"', 1)[1]
    assert report.count("<img") == n_figures > 0


def test_report_html_is_self_contained(client, web_data, web_settings, tmp_path):
    from service.usecases import export_analysis

    response = client.get(f"/analyses/{web_data.analysis_id}/report.html")
    assert response.status_code == 200 and response.mimetype == "text/html"
    text = response.get_data(as_text=True)
    export_analysis(web_data.analysis_id, tmp_path, settings=web_settings)
    written = (tmp_path / "report.html").read_text()
    assert written == text  # one code path: the page's download and the CLI's file
    sources = re.findall(r'<img[^>]*\ssrc="([^"]*)"', text)
    assert sources and all(s.startswith("data:image/png;base64,") for s in sources)
    assert "<script" not in text and "http://" not in text.replace("http://www.w3.org", "")
    assert HOSTILE_LABEL not in text and html.escape(HOSTILE_LABEL) in text
    assert len(sources) == len(list((tmp_path / "figures").glob("*.png")))


def test_signature_is_the_per_vertex_descriptor_of_the_stored_spectrum(client, web_data, web_settings):
    from service import descriptors
    from service.descriptors import DescriptorParams
    from service.storage import repository as repo
    from service.storage.db import session_scope

    mesh_id = web_data.mesh_ids[2]
    with session_scope(web_settings) as session:
        spectrum = repo.load_spectrum(session, mesh_id)
    for kind in descriptors.KINDS:
        params = DescriptorParams(kind, web_settings.k, web_settings.t)
        expected = descriptors.per_vertex(spectrum, params)
        for scale in (0, 13, params.T - 1):
            doc = client.get(f"/api/v1/meshes/{mesh_id}/signature?descriptor={kind}&scale={scale}").get_json()
            assert doc["n_vertices"] == spectrum.n_vertices and doc["parameters"] == params.key
            np.testing.assert_allclose(doc["values"], expected[:, scale], rtol=1e-6, atol=1e-30)
            binary = client.get(f"/api/v1/meshes/{mesh_id}/signature?descriptor={kind}&scale={scale}",
                                headers={"Accept": "application/octet-stream"})
            assert binary.mimetype == "application/octet-stream"
            assert np.array_equal(np.frombuffer(binary.data, "<f4"), np.asarray(doc["values"], dtype=np.float32))
            assert int(binary.headers["X-Vertex-Count"]) == spectrum.n_vertices
        assert doc["scale_value"] is not None
    bad = client.get(f"/api/v1/meshes/{mesh_id}/signature?scale={web_settings.t}")
    assert bad.status_code == 400 and bad.get_json()["code"] == "invalid_scale"
    assert client.get(f"/api/v1/meshes/{mesh_id}/signature?descriptor=XYZ&scale=1").status_code == 400
    assert client.get("/api/v1/meshes/2147483647/signature?scale=1").status_code == 404


def test_signature_of_a_mesh_without_spectrum_is_409(client, web_settings, web_data):
    from service.storage import repository as repo
    from service.storage.db import session_scope
    from tests.helpers import ellipsoid_off

    with session_scope(web_settings) as session:
        dataset = session.get(repo.Dataset, web_data.dataset_id)
        mesh = repo.add_mesh(session, dataset, ellipsoid_off(seed=99, subdivisions=3), name="q.off", fmt="off")
        session.flush()
        mesh_id = mesh.id
    try:
        response = client.get(f"/api/v1/meshes/{mesh_id}/signature?scale=1")
        assert response.status_code == 409 and response.get_json()["code"] == "spectrum_missing"
        assert client.get(f"/api/v1/meshes/{mesh_id}/geometry").status_code == 200  # geometry needs no spectrum
        assert "no signature yet" not in page(client, f"/meshes/{mesh_id}")  # the script says it, not the HTML
    finally:
        with session_scope(web_settings) as session:
            repo.delete_mesh(session, mesh_id)


def test_geometry_is_the_parsed_file_in_spectrum_order(client, web_data, web_settings):
    from service.mesh import load_mesh
    from service.storage import repository as repo
    from service.storage.db import session_scope

    mesh_id = web_data.mesh_ids[0]
    body = client.get(f"/api/v1/meshes/{mesh_id}/geometry").data
    n, m = np.frombuffer(body[:8], "<u4")
    vertices = np.frombuffer(body[8:8 + 12 * n], "<f4").reshape(n, 3)
    faces = np.frombuffer(body[8 + 12 * n:], "<u4").reshape(m, 3)
    with session_scope(web_settings) as session:
        data, fmt, _ = repo.mesh_bytes(session, mesh_id)
        spectrum = repo.load_spectrum(session, mesh_id)
    mesh = load_mesh(data, fmt=fmt)
    assert n == spectrum.n_vertices == mesh.n_vertices
    np.testing.assert_allclose(vertices, mesh.vertices, rtol=1e-6)
    assert np.array_equal(faces, mesh.faces)


def test_immutable_things_have_validators_and_answer_304(client, web_data):
    from api.signature import _EXTENSION

    a, mesh_id = web_data.analysis_id, web_data.mesh_ids[3]
    figure = client.get(f"/api/v1/analyses/{a}").get_json()["figures"][0]
    paths = [f"/api/v1/analyses/{a}/results", f"/api/v1/analyses/{a}/report",
             f"/api/v1/analyses/{a}/figures/{figure}.png",
             f"/api/v1/meshes/{mesh_id}/file", f"/api/v1/meshes/{mesh_id}/thumbnail.png",
             f"/api/v1/meshes/{mesh_id}/geometry", f"/api/v1/meshes/{mesh_id}/signature?scale=4",
             f"/analyses/{a}/report.html"]
    for path in paths:
        first = client.get(path)
        assert first.status_code == 200 and first.data, path
        etag = first.headers["ETag"]
        assert etag.startswith('"') and "max-age=" in first.headers["Cache-Control"], path
        again = client.get(path, headers={"If-None-Match": etag})
        assert again.status_code == 304 and again.data == b"", path
        other = client.get(path, headers={"If-None-Match": '"something-else"'})
        assert other.status_code == 200 and other.data == first.data, path
    thumbnail = client.get(f"/api/v1/meshes/{mesh_id}/thumbnail.png")
    assert thumbnail.mimetype == "image/png" and thumbnail.data[:8] == b"\x89PNG\r\n\x1a\n"
    cache = client.application.extensions[_EXTENSION]["thumbnail"]
    before = len(cache)
    client.get(f"/api/v1/meshes/{mesh_id}/thumbnail.png")
    assert len(cache) == before  # rendered once, served from the cache after


def test_compare_two_analyses(client, web_data, web_settings):
    from service.storage import repository as repo
    from service.storage.db import session_scope
    from workers.tasks import analysis_parameters, run_analysis_job

    with session_scope(web_settings) as session:
        params = analysis_parameters(K=web_settings.k, T=web_settings.t, seed=1, n_random=3)
        other = repo.create_analysis(session, repo.get_dataset(session, web_data.dataset_name), params).id
    run_analysis_job(other, settings=web_settings)
    text = page(client, f"/analyses/{web_data.analysis_id}?compare={other}")
    assert 'id="compare-table"' in text and f"/analyses/{web_data.analysis_id}/compare/{other}/saliency.png" in text
    table = text.split('id="compare-table"')[1].split("</table>")[0]
    assert table.count("<tr>") >= 4  # HKS, WKS, HKS+WKS, weighted
    png = client.get(f"/analyses/{web_data.analysis_id}/compare/{other}/saliency.png")
    assert png.status_code == 200 and png.data[:4] == b"\x89PNG"


def test_openapi_documents_the_new_endpoints(client):
    spec = client.get("/openapi.json").get_json()
    signature = spec["paths"]["/api/v1/meshes/{mesh_id}/signature"]["get"]
    names = {p["name"] for p in signature["parameters"]}
    assert {"descriptor", "scale", "format", "K", "T"} <= names
    content = signature["responses"]["200"]["content"]
    assert "application/json" in content and "application/octet-stream" in content
    assert {"/api/v1/meshes/{mesh_id}/thumbnail.png", "/api/v1/meshes/{mesh_id}/geometry"} <= set(spec["paths"])
    assert not any(path.startswith(("/datasets", "/meshes", "/analyses")) for path in spec["paths"])


def test_pages_follow_keyed_reads(web_settings, web_data):
    from api import create_app

    keyed = replace(web_settings, read_requires_key=True)
    client = create_app(keyed).test_client()
    _, key = create_key(keyed)
    locked = client.get(f"/datasets/{web_data.dataset_id}")
    assert locked.status_code == 401 and b"needs an API key" in locked.data
    assert web_data.dataset_name.encode() not in locked.data
    assert client.get("/assets/common.js").status_code == 200  # static files need no key
    wrong = client.get("/", headers={"Authorization": "Bearer nope"})
    assert wrong.status_code == 401 and wrong.mimetype == "application/problem+json"
    opened = client.get(f"/datasets/{web_data.dataset_id}", headers={"Authorization": f"Bearer {key}"})
    assert opened.status_code == 200 and html.escape(web_data.dataset_name).encode() in opened.data
