"""Fixtures and helpers of the API tests (the storage fixtures of conftest.py underneath).

Every API test runs the real app against the real PostgreSQL test database with the Redis broker configured
(``celery_settings``): uploads enqueue real Celery tasks; tests that need them computed start a real worker.
"""

from __future__ import annotations

import csv
import io
import time
import uuid
from dataclasses import replace
from pathlib import Path

import pytest

from tests.conftest import shared_dataset, unique_name


@pytest.fixture()
def api_settings(celery_settings, tmp_path_factory):
    """Settings of the app under test: PostgreSQL + Redis broker, generous rate limits, quiet logs, the
    neighbour index files of this test session in its own folder."""
    return replace(celery_settings, log_level="WARNING", upload_rate_per_minute=10_000, read_rate_per_minute=100_000,
                   neighbors_cache_dir=str(tmp_path_factory.getbasetemp() / "neighbors"))


@pytest.fixture()
def make_app(api_settings):
    """Factory: ``make_app(**overrides) -> Flask app`` (overrides replace Settings fields)."""
    from api import create_app

    def make(**overrides):
        return create_app(replace(api_settings, **overrides))

    return make


@pytest.fixture()
def app(make_app):
    return make_app()


@pytest.fixture()
def client(app):
    return app.test_client()


def create_key(settings, name: str | None = None) -> tuple[str, str]:
    """A committed API key: ``(name, plaintext)``."""
    from service.storage import repository as repo
    from service.storage.db import session_scope

    name = name or f"test-{uuid.uuid4().hex[:10]}"
    with session_scope(settings) as session:
        _, plaintext = repo.create_api_key(session, name)
    return name, plaintext


@pytest.fixture()
def api_key(api_settings) -> str:
    return create_key(api_settings)[1]


@pytest.fixture()
def auth(api_key) -> dict[str, str]:
    return {"Authorization": f"Bearer {api_key}"}


def new_dataset(client, auth, prefix: str = "api") -> int:
    response = client.post("/api/v1/datasets", json={"name": unique_name(prefix)}, headers=auth)
    assert response.status_code == 201, response.get_data(as_text=True)
    return response.get_json()["id"]


def upload(client, auth, dataset_id: int, files: list[tuple[str, bytes]], label: str | None = None):
    """POST the files as repeated multipart ``file`` parts (and the optional label)."""
    data: dict = {"file": [(io.BytesIO(content), name) for name, content in files]}
    if label is not None:
        data["label"] = label
    return client.post(f"/api/v1/datasets/{dataset_id}/meshes", data=data, headers=auth,
                       content_type="multipart/form-data")


def shrec_subset(n_classes: int, per_class: int) -> list[tuple[Path, str]]:
    """The first ``per_class`` meshes of the first ``n_classes`` classes (alphabetical) of SHREC'11 simplified."""
    root = shared_dataset("shrec11-simplified")
    with open(root / "labels.csv", newline="") as handle:
        rows = [(root / r["file"], r["class"]) for r in csv.DictReader(handle)]
    classes = sorted({label for _, label in rows})[:n_classes]
    picked = []
    for label in classes:
        picked += [(path, c) for path, c in rows if c == label][:per_class]
    return picked


def sphere_obj(subdivisions: int = 3) -> bytes:
    """A valid closed mesh (642 vertices at s=3) as OBJ bytes."""
    from tests.meshgen import icosphere

    import numpy as np

    vertices, faces = icosphere(subdivisions)
    buffer = io.StringIO()
    np.savetxt(buffer, vertices, fmt="v %.9f %.9f %.9f")
    np.savetxt(buffer, faces + 1, fmt="f %d %d %d")
    return buffer.getvalue().encode()


def wait_until(predicate, timeout: float, what: str, interval: float = 0.25):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")
