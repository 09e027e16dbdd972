"""The whole API path on real services: SHREC'11 uploads -> a real Celery worker -> analysis -> neighbours.

The neighbours of every kind of weights must equal the ranking of the core retrieval code
(``service.retrieval.squared_distances`` + a stable sort, self excluded) on the same stored descriptors.
"""

from __future__ import annotations

import numpy as np
import pytest

from tests.helpers import new_dataset, shrec_subset, upload, wait_until

pytestmark = [pytest.mark.services, pytest.mark.shared]

N_CLASSES, PER_CLASS = 4, 4
API_TASK_TIME_LIMIT = 300


def core_ranking(X: np.ndarray, row: int, weights) -> tuple[np.ndarray, np.ndarray]:
    """Indices (self excluded) and distances of the core's leave-one-out ranking of query ``row``."""
    from service import retrieval

    D = retrieval.squared_distances(X, weights=weights)[row]
    order = np.argsort(D, kind="stable")
    order = order[order != row]
    return order, D[order]


@pytest.fixture()
def api_worker(celery_env, tmp_path):
    """A real Celery worker (2 processes) on this session's queue, with a task time limit that tolerates a
    loaded machine (conftest's 8 s is tuned for its crash test; other suites may share the 2 cores)."""
    from dataclasses import replace

    from tests.helpers import WorkerProcess
    from workers.celery_app import app, configure

    # Both sides: the producer (this process) sends its time limits with each task message. A soft limit that
    # fires during a first task's heavy imports leaves half-imported modules behind in the worker process.
    configure(app, replace(celery_env.settings, task_time_limit=API_TASK_TIME_LIMIT))
    env = replace(celery_env, env={**celery_env.env, "SCALESCOPE_TASK_TIME_LIMIT": str(API_TASK_TIME_LIMIT)})
    worker = WorkerProcess(env, tmp_path / "api-worker.log", concurrency=2)
    try:
        worker.wait_ready()
        yield worker
    finally:
        worker.stop()
        configure(app, celery_env.settings)


@pytest.fixture()
def computed_dataset(client, auth, api_worker, api_settings):
    """16 SHREC'11 meshes (4 classes x 4) uploaded through the API and computed by a real Celery worker."""
    dataset_id = new_dataset(client, auth, "flow")
    files = shrec_subset(N_CLASSES, PER_CLASS)
    for label in sorted({c for _, c in files}):
        batch = [(p.name, p.read_bytes()) for p, c in files if c == label]
        response = upload(client, auth, dataset_id, batch, label=label)
        assert response.status_code == 202, response.get_data(as_text=True)

    def finished():
        counts = client.get(f"/api/v1/datasets/{dataset_id}").get_json()["counts"]
        return counts if counts["done"] + counts["failed"] == len(files) else None

    counts = wait_until(finished, timeout=240, what="meshes computed")
    assert counts["done"] == len(files), counts
    return dataset_id, files


def test_upload_compute_analyse_and_neighbours(client, auth, computed_dataset, api_settings, app):
    from api.state import EXTENSION
    from service.storage import repository as repo
    from service.storage.db import session_scope

    dataset_id, files = computed_dataset
    page = client.get(f"/api/v1/datasets/{dataset_id}/meshes?per_page=500").get_json()
    assert page["total"] == len(files)
    meshes = page["items"]
    assert [m["name"] for m in meshes] == [p.name for p, _ in files]  # upload order
    first = client.get(f"/api/v1/meshes/{meshes[0]['id']}").get_json()
    assert first["status"] == "done" and first["eigenvalues"]["count"] == first["eigenvalues"]["k_max"]
    assert first["eigenvalues"]["min"] > 0 and "WKS/K100/T32/sigma=paper" in first["descriptors"]
    from service.spectrum import ORTHONORMALITY_BOUND, RESIDUAL_BOUND

    assert 0 <= first["eigenvalues"]["residual"] <= RESIDUAL_BOUND  # the solve's certificate, as stored
    assert 0 <= first["eigenvalues"]["orthonormality"] <= ORTHONORMALITY_BOUND
    only_class = client.get(f"/api/v1/datasets/{dataset_id}/meshes?class={files[0][1]}").get_json()
    assert only_class["total"] == PER_CLASS

    # ---- analysis through the worker
    response = client.post(f"/api/v1/datasets/{dataset_id}/analyses", json={"n_random": 5}, headers=auth)
    assert response.status_code == 202
    location = response.headers["Location"]

    def ended():
        doc = client.get(location).get_json()
        return doc if doc["status"] in ("done", "failed") else None

    analysis = wait_until(ended, timeout=240, what="analysis")
    assert analysis["status"] == "done", analysis["error"]
    assert analysis["progress"] == 1.0 and analysis["figures"]
    results = client.get(f"{location}/results").get_json()
    assert len(results["saliency"]["WKS"]) == 32
    report = client.get(f"{location}/report")
    assert report.mimetype == "text/markdown" and report.data.startswith(b"#")
    figure = client.get(f"{location}/figures/{analysis['figures'][0]}.png")
    assert figure.mimetype == "image/png" and figure.data[:8] == b"\x89PNG\r\n\x1a\n"

    # ---- neighbours with each kind of weights equal the core ranking on the stored descriptors
    saliency = np.asarray(results["saliency"]["WKS"])
    expected_w = np.maximum(saliency, 0) / np.maximum(saliency, 0).sum()
    explicit = np.linspace(1.0, 0.0, 32) ** 2
    with session_scope(api_settings) as session:
        ids, X = repo.load_descriptor_matrix(session, dataset_id, "WKS/K100/T32/sigma=paper")
    cases = [("uniform", None, "uniform"), (f"saliency:{analysis['id']}", expected_w, "saliency"),
             (",".join(f"{w:.17g}" for w in explicit), explicit, "explicit")]
    for spec, w, kind in cases:
        for row in (0, 5, len(ids) - 1):
            got = client.get(f"/api/v1/meshes/{ids[row]}/neighbors?k=7&weights={spec}").get_json()
            order, dist = core_ranking(X, row, w)
            assert [n["id"] for n in got["neighbors"]] == [ids[i] for i in order[:7]], spec
            np.testing.assert_allclose([n["distance"] for n in got["neighbors"]], dist[:7], rtol=1e-9, atol=1e-14)
            assert [n["rank"] for n in got["neighbors"]] == list(range(1, 8))
            assert got["collection_size"] == len(ids) and got["weights"]["kind"] == kind
        if w is not None:
            np.testing.assert_allclose(got["weights"]["values"], w, rtol=1e-12)
    hks = client.get(f"/api/v1/meshes/{ids[0]}/neighbors?descriptor=HKS&k=100").get_json()
    assert len(hks["neighbors"]) == len(ids) - 1 and hks["parameters"] == "HKS/K100/T32/c=4pi2"

    # ---- search with a stored file: that mesh comes first at distance ~0, and nothing is stored
    path = files[5][0]
    found = client.post(f"/api/v1/search?dataset={dataset_id}&k=3", data={"file": (path.open("rb"), path.name)},
                        content_type="multipart/form-data", headers=auth)
    assert found.status_code == 200, found.get_data(as_text=True)
    top = found.get_json()["neighbors"][0]
    assert top["id"] == ids[5] and top["distance"] < 1e-8
    for family, key in (("SIHKS", "SIHKS/K100/T16"), ("ShapeDNA", "ShapeDNA/K100/T20")):  # the stored T by default
        found = client.post(f"/api/v1/search?dataset={dataset_id}&k=3&descriptor={family}",
                            data={"file": (path.open("rb"), path.name)}, content_type="multipart/form-data",
                            headers=auth)
        assert found.status_code == 200, found.get_data(as_text=True)
        assert found.get_json()["parameters"] == key and found.get_json()["neighbors"][0]["id"] == ids[5]
    assert client.get(f"/api/v1/datasets/{dataset_id}").get_json()["counts"]["total"] == len(files)

    # ---- the shared index: a repeat reads nothing new; a deleted mesh disappears without a rebuild
    index = app.extensions[EXTENSION].index
    builds, appended = index.builds, index.appended
    client.get(f"/api/v1/meshes/{ids[0]}/neighbors")
    assert (index.builds, index.appended) == (builds, appended)
    assert client.delete(f"/api/v1/meshes/{ids[1]}", headers=auth).status_code == 204
    after = client.get(f"/api/v1/meshes/{ids[0]}/neighbors?k=100").get_json()
    assert (index.builds, index.appended, index.rebuilds) == (builds, appended, 0)
    assert after["collection_size"] == len(ids) - 1 and ids[1] not in [n["id"] for n in after["neighbors"]]
    assert client.get(f"/api/v1/meshes/{ids[1]}").status_code == 404
