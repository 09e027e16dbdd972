"""Roles, ownership and visibility over EVERY endpoint and dashboard page, one table generated from the app itself.

The operations come from ``/openapi.json`` (every path and method) and the pages from the app's URL map; the
first test fails when one of them is not in :data:`TABLE` or :data:`PAGES` (and when the table names one that
is gone), so a new endpoint cannot skip the rule. Each entry has a rule and a request builder; the second test
sends every request as each of seven callers against a dataset of each of three kinds and checks the outcome
against literal tables of who may read, write and manage what (written out here, not computed by
``service.access``):

- ``team``: owned by the writer ``owner``, visibility team; ``private``: the same, private; ``operator``:
  private with no owner (created through the CLI). Each is shared with the writer ``grantee`` and the reader
  ``reader_grantee``; ``stranger`` (writer), ``reader`` and ``admin`` have no grant; ``anonymous`` sends no key
  (reads are open).
- Any refused request (401, 403, 404) changes nothing (a fingerprint of every table before and after), and so
  does every read; a 404 of a private dataset has the same code as for an id that does not exist; the pages of
  a dataset the viewer may not read are 404 and no page shows the name of such a dataset.

Writes that destroy or alter (delete, relabel, visibility, grants) act on a fresh dataset, mesh or analysis made
for that one request, so that every caller meets the same world.
"""

from __future__ import annotations

import io
import re
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pytest
from sqlalchemy import text

from tests.helpers import ellipsoid_off, unique_name

pytestmark = pytest.mark.services

ACTORS = ("admin", "owner", "grantee", "stranger", "reader", "reader_grantee", "anonymous")
ROLES = {"admin": "admin", "owner": "writer", "grantee": "writer", "stranger": "writer", "reader": "reader",
         "reader_grantee": "reader"}
KINDS = ("team", "private", "operator")

# Who may do what, written out (the expected outcomes; service.access is what is tested).
MAY_READ = {"team": set(ACTORS), "private": {"admin", "owner", "grantee", "reader_grantee"},
            "operator": {"admin", "grantee", "reader_grantee"}}
MAY_WRITE = {"team": {"admin", "owner", "grantee"}, "private": {"admin", "owner", "grantee"},
             "operator": {"admin", "grantee"}}
MAY_MANAGE = {"team": {"admin", "owner"}, "private": {"admin", "owner"}, "operator": {"admin"}}
MAY_CREATE = {"admin", "owner", "grantee", "stranger"}

PNG = (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\x00\x00\x00\x01\x00\x00\x00\x01\x08\x06\x00\x00\x00\x1f\x15\xc4\x89"
       b"\x00\x00\x00\rIDATx\x9cc\xf8\xff\xff?\x03\x00\x08\xfc\x02\xfe\xa7\x9a\xa0\xa0\x00\x00\x00\x00IEND\xaeB`\x82")
D_IMPORT = 8


@dataclass
class Place:
    """One dataset of a kind and the things in it the requests address."""

    kind: str
    dataset_id: int
    name: str
    file_mesh_id: int  # a mesh with its file (queued: no spectrum)
    shape_id: int  # a descriptor-only shape of the imported set PERM
    analysis_id: int  # a finished analysis with a report and a figure


@dataclass
class World:
    settings: object
    keys: dict[str, tuple[str, str, int]]  # actor -> (key name, plaintext, key id)
    places: dict[str, Place] = field(default_factory=dict)
    compare_id: int = 0  # a second finished analysis of the team dataset: the other side of a comparison
    seq: list[int] = field(default_factory=lambda: [0])

    def headers(self, actor: str) -> dict[str, str]:
        return {} if actor == "anonymous" else {"Authorization": f"Bearer {self.keys[actor][1]}"}

    def next(self) -> int:
        self.seq[0] += 1
        return self.seq[0]


def _session(world: World):
    from service.storage.db import session_scope

    return session_scope(world.settings)


def fresh_dataset(world: World, kind: str, *, prefix: str = "perm") -> tuple[int, str]:
    """A dataset of ``kind`` (owner, visibility, the two grants), committed: ``(id, name)``."""
    from service.storage import repository as repo

    name = unique_name(f"{prefix}-{kind}")
    owner = None if kind == "operator" else world.keys["owner"][2]
    with _session(world) as session:
        dataset = repo.create_dataset(session, name, owner_key_id=owner,
                                      visibility="team" if kind == "team" else "private")
        session.flush()
        for actor in ("grantee", "reader_grantee"):
            repo.grant_dataset(session, dataset.id, world.keys[actor][2])
        return dataset.id, name


def fresh_mesh(world: World, dataset_id: int) -> int:
    from service.storage import repository as repo

    with _session(world) as session:
        dataset = repo.get_dataset_by_id(session, dataset_id)
        mesh = repo.add_mesh(session, dataset, ellipsoid_off(seed=10_000 + world.next()), name="m.off", fmt="off",
                             label="before")
        session.flush()
        return mesh.id


def fresh_analysis(world: World, dataset_id: int) -> int:
    """A finished analysis with results (saliency for the comparison figure), a report and one figure."""
    from service.storage import repository as repo
    from service.storage.models import utcnow
    from service.usecases import analysis_parameters

    with _session(world) as session:
        dataset = repo.get_dataset_by_id(session, dataset_id)
        analysis = repo.create_analysis(session, dataset, analysis_parameters(K=10, T=4))
        analysis.status, analysis.progress, analysis.finished_at = "done", 1.0, utcnow()
        analysis.results = {"saliency": {"HKS": [0.1, 0.3, 0.0, -0.1], "WKS": [0.2, 0.1, 0.0, 0.05]},
                            "retrieval": {}}
        analysis.report = "# Report\n\nA table.\n\n![saliency](figures/fig1.png)\n"
        repo.replace_figures(session, analysis.id, {"fig1.png": PNG})
        return analysis.id


def build_world(settings) -> World:
    from service.storage import repository as repo

    keys = {}
    with _session(World(settings, {})) as session:
        for actor, role in ROLES.items():
            row, plaintext = repo.create_api_key(session, unique_name(f"perm-{actor}"), role)
            keys[actor] = (row.name, plaintext, row.id)
    world = World(settings, keys)
    rng = np.random.default_rng(28)
    for kind in KINDS:
        dataset_id, name = fresh_dataset(world, kind, prefix="place")
        file_mesh = fresh_mesh(world, dataset_id)
        with _session(world) as session:
            dataset = repo.get_dataset_by_id(session, dataset_id)
            names = np.array([f"s{i}" for i in range(6)])
            repo.import_descriptor_set(session, dataset, "PERM", names, np.array(["a", "b"] * 3),
                                       rng.standard_normal((6, D_IMPORT)), np.arange(D_IMPORT) % 4, n_scales=4)
            shape = session.execute(text("SELECT id FROM meshes WHERE dataset_id = :d AND name = 's0'"),
                                    {"d": dataset_id}).scalar_one()
        world.places[kind] = Place(kind, dataset_id, name, file_mesh, shape, fresh_analysis(world, dataset_id))
    world.compare_id = fresh_analysis(world, world.places["team"].dataset_id)
    return world


# ---------------------------------------------------------------------------------------------- the table

Build = Callable[[World, Place], tuple[str, dict]]


def _upload(world: World, place: Place) -> tuple[str, dict]:
    data = {"file": [(io.BytesIO(ellipsoid_off(seed=20_000 + world.next())), "new.off")], "label": "x"}
    return f"/api/v1/datasets/{place.dataset_id}/meshes", {"data": data, "content_type": "multipart/form-data"}


def _import(world: World, place: Place) -> tuple[str, dict]:
    buffer = io.BytesIO()
    rng = np.random.default_rng(world.next())
    np.savez(buffer, names=np.array([f"s{i}" for i in range(6)]), labels=np.array(["a", "b"] * 3),
             X=rng.standard_normal((6, D_IMPORT)))
    return (f"/api/v1/datasets/{place.dataset_id}/descriptors",
            {"data": {"name": "OTHER", "file": (io.BytesIO(buffer.getvalue()), "d.npz")},
             "content_type": "multipart/form-data"})


def _search(world: World, place: Place) -> tuple[str, dict]:
    return (f"/api/v1/search?dataset={place.dataset_id}&k=3",
            {"data": {"file": (io.BytesIO(ellipsoid_off(seed=30_000 + world.next())), "q.off")},
             "content_type": "multipart/form-data"})


def _fresh_dataset_url(world: World, place: Place, tail: str = "") -> str:
    return f"/api/v1/datasets/{fresh_dataset(world, place.kind)[0]}{tail}"


TABLE: dict[tuple[str, str], tuple[str, Build]] = {
    ("GET", "/healthz"): ("open", lambda w, p: ("/healthz", {})),
    ("GET", "/readyz"): ("open", lambda w, p: ("/readyz", {})),
    ("GET", "/api/v1/datasets"): ("list", lambda w, p: ("/api/v1/datasets", {})),
    ("POST", "/api/v1/datasets"): ("create", lambda w, p: ("/api/v1/datasets",
                                                           {"json": {"name": unique_name("perm-new")}})),
    ("GET", "/api/v1/datasets/{dataset_id}"): ("read", lambda w, p: (f"/api/v1/datasets/{p.dataset_id}", {})),
    ("PATCH", "/api/v1/datasets/{dataset_id}"): ("manage", lambda w, p: (
        _fresh_dataset_url(w, p), {"json": {"visibility": "private" if p.kind == "team" else "team"}})),
    ("DELETE", "/api/v1/datasets/{dataset_id}"): ("manage", lambda w, p: (_fresh_dataset_url(w, p), {})),
    ("PATCH", "/api/v1/datasets/{dataset_id}/defaults"): ("write", lambda w, p: (
        _fresh_dataset_url(w, p, "/defaults"), {"json": {"laplacian": "robust"}})),
    ("GET", "/api/v1/datasets/{dataset_id}/quality"): ("read", lambda w, p: (
        f"/api/v1/datasets/{p.dataset_id}/quality", {})),
    ("GET", "/api/v1/datasets/{dataset_id}/grants"): ("manage", lambda w, p: (
        f"/api/v1/datasets/{p.dataset_id}/grants", {})),
    ("PUT", "/api/v1/datasets/{dataset_id}/grants/{key_name}"): ("manage", lambda w, p: (
        _fresh_dataset_url(w, p, f"/grants/{w.keys['stranger'][0]}"), {})),
    ("DELETE", "/api/v1/datasets/{dataset_id}/grants/{key_name}"): ("manage", lambda w, p: (
        _fresh_dataset_url(w, p, f"/grants/{w.keys['reader_grantee'][0]}"), {})),
    ("POST", "/api/v1/datasets/{dataset_id}/meshes"): ("write", _upload),
    ("GET", "/api/v1/datasets/{dataset_id}/meshes"): ("read", lambda w, p: (
        f"/api/v1/datasets/{p.dataset_id}/meshes", {})),
    ("POST", "/api/v1/datasets/{dataset_id}/descriptors"): ("write", _import),
    ("GET", "/api/v1/datasets/{dataset_id}/descriptors"): ("read", lambda w, p: (
        f"/api/v1/datasets/{p.dataset_id}/descriptors", {})),
    ("POST", "/api/v1/datasets/{dataset_id}/neighbors"): ("read", lambda w, p: (
        f"/api/v1/datasets/{p.dataset_id}/neighbors",
        {"json": {"queries": [{"id": p.shape_id}], "k": 3, "descriptor": "PERM"}})),
    ("POST", "/api/v1/datasets/{dataset_id}/analyses"): ("write", lambda w, p: (
        f"/api/v1/datasets/{p.dataset_id}/analyses", {"json": {}})),
    ("GET", "/api/v1/meshes/{mesh_id}"): ("read", lambda w, p: (f"/api/v1/meshes/{p.file_mesh_id}", {})),
    ("DELETE", "/api/v1/meshes/{mesh_id}"): ("write", lambda w, p: (
        f"/api/v1/meshes/{fresh_mesh(w, p.dataset_id)}", {})),
    ("PATCH", "/api/v1/meshes/{mesh_id}"): ("write", lambda w, p: (
        f"/api/v1/meshes/{fresh_mesh(w, p.dataset_id)}", {"json": {"label": "after"}})),
    ("GET", "/api/v1/meshes/{mesh_id}/file"): ("read", lambda w, p: (f"/api/v1/meshes/{p.file_mesh_id}/file", {})),
    ("GET", "/api/v1/meshes/{mesh_id}/neighbors"): ("read", lambda w, p: (
        f"/api/v1/meshes/{p.shape_id}/neighbors?k=3&descriptor=PERM", {})),
    ("GET", "/api/v1/meshes/{mesh_id}/signature"): ("read", lambda w, p: (
        f"/api/v1/meshes/{p.file_mesh_id}/signature?descriptor=HKS&scale=0", {})),
    ("GET", "/api/v1/meshes/{mesh_id}/geometry"): ("read", lambda w, p: (
        f"/api/v1/meshes/{p.file_mesh_id}/geometry", {})),
    ("GET", "/api/v1/meshes/{mesh_id}/thumbnail.png"): ("read", lambda w, p: (
        f"/api/v1/meshes/{p.file_mesh_id}/thumbnail.png", {})),
    ("GET", "/api/v1/analyses/{analysis_id}"): ("read", lambda w, p: (f"/api/v1/analyses/{p.analysis_id}", {})),
    ("DELETE", "/api/v1/analyses/{analysis_id}"): ("write", lambda w, p: (
        f"/api/v1/analyses/{fresh_analysis(w, p.dataset_id)}", {})),
    ("GET", "/api/v1/analyses/{analysis_id}/results"): ("read", lambda w, p: (
        f"/api/v1/analyses/{p.analysis_id}/results", {})),
    ("GET", "/api/v1/analyses/{analysis_id}/report"): ("read", lambda w, p: (
        f"/api/v1/analyses/{p.analysis_id}/report", {})),
    ("GET", "/api/v1/analyses/{analysis_id}/figures/{name}.png"): ("read", lambda w, p: (
        f"/api/v1/analyses/{p.analysis_id}/figures/fig1.png", {})),
    ("GET", "/api/v1/analyses/{analysis_id}/files"): ("read", lambda w, p: (
        f"/api/v1/analyses/{p.analysis_id}/files", {})),
    ("GET", "/api/v1/analyses/{analysis_id}/files/{path}"): ("read", lambda w, p: (
        f"/api/v1/analyses/{p.analysis_id}/files/figures/fig1.png", {})),
    ("POST", "/api/v1/search"): ("keyed_read", _search),
}

# Dashboard pages (plain Flask routes, outside the OpenAPI document), each read as GET with or without a key.
PAGES: dict[str, tuple[str, Callable[[World, Place], str]]] = {
    "/": ("list", lambda w, p: "/"),
    "/datasets/<id:dataset_id>": ("read", lambda w, p: f"/datasets/{p.dataset_id}"),
    "/analyses/<id:analysis_id>": ("read", lambda w, p: f"/analyses/{p.analysis_id}?compare={w.compare_id}"),
    "/analyses/<id:analysis_id>/compare/<id:other_id>/saliency.png": ("read", lambda w, p: (
        f"/analyses/{p.analysis_id}/compare/{w.compare_id}/saliency.png")),
    "/analyses/<id:analysis_id>/report.html": ("read", lambda w, p: f"/analyses/{p.analysis_id}/report.html"),
    "/meshes/<id:mesh_id>": ("read", lambda w, p: f"/meshes/{p.file_mesh_id}"),
    "/analyses": ("list", lambda w, p: "/analyses"),
    "/analyses/compare": ("read", lambda w, p: f"/analyses/compare?ids={p.analysis_id},{w.compare_id}"),
}
UNRESTRICTED_ROUTES = {"/openapi.json", "/assets/<path:filename>", "/static/<path:filename>"}  # document, static
READ_METHODS = {"GET", "HEAD", "OPTIONS"}


def expected(rule: str, actor: str, kind: str) -> int | str:
    """``ok`` or the refusal status (401, 403, 404) of ``actor`` under ``rule`` on a dataset of ``kind``."""
    if rule == "open":
        return "ok"
    if rule == "create":
        return 401 if actor == "anonymous" else ("ok" if actor in MAY_CREATE else 403)
    if actor == "anonymous" and rule in ("write", "manage", "keyed_read"):
        return 401
    if actor not in MAY_READ[kind]:
        return 404
    if rule in ("read", "keyed_read"):
        return "ok"
    return "ok" if actor in (MAY_WRITE if rule == "write" else MAY_MANAGE)[kind] else 403


# Every row of this world (datasets from its first one on, keys from its first one on) and what hangs off them;
# a dataset made by a request (a POST) has a larger id and shows up too.
FINGERPRINT_SQL = [
    "SELECT id, name, version, visibility, owner_key_id, laplacian FROM datasets WHERE id >= :d ORDER BY id",
    "SELECT dataset_id, key_id FROM dataset_grants WHERE dataset_id >= :d ORDER BY dataset_id, key_id",
    "SELECT id, dataset_id, label, status FROM meshes WHERE dataset_id >= :d ORDER BY id",
    "SELECT id, dataset_id, status FROM analyses WHERE dataset_id >= :d ORDER BY id",
    "SELECT count(*) FROM figures f JOIN analyses a ON a.id = f.analysis_id WHERE a.dataset_id >= :d",
    "SELECT count(*), coalesce(max(x.id), 0) FROM descriptors x JOIN meshes m ON m.id = x.mesh_id "
    "WHERE m.dataset_id >= :d",
    "SELECT id, dataset_id, name, updated_at FROM descriptor_sets WHERE dataset_id >= :d ORDER BY id",
    "SELECT id, role, revoked_at FROM api_keys WHERE id >= :k ORDER BY id",
]


# one round trip: each statement's rows as JSON, side by side
_FINGERPRINT = text("SELECT " + ", ".join(f"(SELECT coalesce(json_agg(q), '[]')::text FROM ({sql}) q)"
                                          for sql in FINGERPRINT_SQL))


def fingerprint(engine, world: World) -> tuple:
    bounds = {"d": min(p.dataset_id for p in world.places.values()), "k": min(k[2] for k in world.keys.values())}
    with engine.connect() as conn:
        return tuple(conn.execute(_FINGERPRINT, bounds).one())


def openapi_operations(client) -> set[tuple[str, str]]:
    spec = client.get("/openapi.json").get_json()
    return {(method.upper(), path) for path, operations in spec["paths"].items()
            for method in operations if method != "parameters"}


def uncovered_routes(app) -> set[str]:
    """Routes outside /api/ and the OpenAPI document that neither PAGES nor UNRESTRICTED_ROUTES classify."""
    documented = {"/healthz", "/readyz"}
    return {rule.rule for rule in app.url_map.iter_rules()
            if not rule.rule.startswith("/api/") and rule.rule not in documented
            and rule.rule not in PAGES and rule.rule not in UNRESTRICTED_ROUTES}


def test_the_table_classifies_every_operation_and_page(app, client):
    """A new endpoint or page fails here until it is given a rule (and a request) in the table."""
    operations = openapi_operations(client)
    assert operations - set(TABLE) == set(), "endpoints without a rule in TABLE"
    assert set(TABLE) - operations == set(), "TABLE names endpoints that are gone"
    assert uncovered_routes(app) == set(), "pages without a rule in PAGES"
    # every write of the URL map is in the document (so the table above sees it)
    api_writes = {(m, re.sub(r"<(?:\w+:)?(\w+)>", r"{\1}", r.rule)) for r in app.url_map.iter_rules()
                  if r.rule.startswith("/api/") for m in r.methods - READ_METHODS}
    assert api_writes <= operations


def _resource_kind(path: str) -> str:
    """The kind a refused request's 404 names: the path's first resource (search addresses a dataset)."""
    return {"datasets": "dataset", "search": "dataset", "meshes": "mesh", "analyses": "analysis"}[path.split("/")[3]]


def _check_api(world, client, engine, method, path, rule, build, failures):
    for kind, place in world.places.items():
        for actor in ACTORS:
            url, kwargs = build(world, place)
            before = fingerprint(engine, world)
            response = client.open(url, method=method, headers=world.headers(actor), **kwargs)
            want = expected(rule, actor, kind)
            where = f"{method} {path} as {actor} on {kind}: {response.status_code} {response.get_data()[:160]!r}"
            status = response.status_code
            if rule == "list":
                shown = {d["id"] for d in response.get_json()["items"]}
                visible = {k for k, p in world.places.items() if p.dataset_id in shown}
                if visible != {k for k in KINDS if actor in MAY_READ[k]}:
                    failures.append(f"{where}: lists {sorted(visible)}")
            elif want == "ok":
                bad = status >= 500 or status in (401, 403, 404) or (rule not in ("read", "keyed_read", "open")
                                                                     and status >= 400)
                if bad:
                    failures.append(f"{where}: expected success")
            elif status != want:
                failures.append(f"{where}: expected {want}")
            elif want == 404 and response.get_json().get("code") != f"{_resource_kind(path)}_not_found":
                failures.append(f"{where}: a 404 unlike that of an id that does not exist")
            changed = fingerprint(engine, world) != before
            if changed and (want != "ok" or rule in ("read", "keyed_read", "list", "open") or method == "GET"):
                failures.append(f"{where}: changed the database")
            elif want == "ok" and method != "GET" and rule not in ("read", "keyed_read") and not changed:
                failures.append(f"{where}: an allowed write the fingerprint does not see (it could miss a refused one)")


@pytest.mark.slow  # ~30 s of CPU: 36 operations x 7 callers x 3 datasets
def test_every_endpoint_follows_the_rules_for_every_caller(app, client, api_settings, pg_engine):
    world = build_world(api_settings)
    failures: list[str] = []
    for (method, path), (rule, build) in sorted(TABLE.items()):
        _check_api(world, client, pg_engine, method, path, rule, build, failures)
    assert not failures, f"{len(failures)} failures:\n" + "\n".join(failures[:40])


@pytest.mark.slow
def test_every_page_shows_only_what_its_viewer_may_read(client, api_settings):
    """Pages are read without a key (reads are open: anonymous) or with the viewer's key in Authorization."""
    world = build_world(api_settings)
    failures: list[str] = []
    for route, (rule, build) in sorted(PAGES.items()):
        for kind, place in world.places.items():
            for actor in ACTORS:
                response = client.get(build(world, place), headers=world.headers(actor))
                body = response.get_data(as_text=True) if response.mimetype.startswith("text/") else ""
                where = f"page {route} as {actor} on {kind}: {response.status_code}"
                hidden = [p.name for k, p in world.places.items() if actor not in MAY_READ[k]]
                if any(name in body for name in hidden):
                    failures.append(f"{where}: shows the name of a dataset it may not read")
                if rule == "list":
                    shown = {k for k, p in world.places.items() if p.name in body}
                    if shown != {k for k in KINDS if actor in MAY_READ[k]}:
                        failures.append(f"{where}: lists {sorted(shown)}")
                    continue
                want = 200 if actor in MAY_READ[kind] else 404
                if response.status_code != want:
                    failures.append(f"{where}: expected {want}")
    assert not failures, f"{len(failures)} failures:\n" + "\n".join(failures[:40])
