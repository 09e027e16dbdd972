"""The deployment shape: a real gunicorn (2 workers) on a free loopback port, driven over HTTP from this process,
plus the load client of bench/api_load.py for a couple of seconds (no timing is asserted)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import requests

from tests.helpers import create_key, sphere_obj

pytestmark = pytest.mark.services
REPO = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture()
def gunicorn(celery_env, api_settings, tmp_path):
    port = free_port()
    log_path = tmp_path / "gunicorn.log"
    env = {**celery_env.env, "SCALESCOPE_LOG_LEVEL": "INFO"}
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "gunicorn", "-w", "2", "--threads", "2", "-b", f"127.0.0.1:{port}",
             "api.wsgi:app"], cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                if requests.get(f"{base}/readyz", timeout=5).status_code == 200:
                    break
            except requests.RequestException:  # not listening yet, or still importing
                pass
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"gunicorn did not become ready:\n{log_path.read_text()[-3000:]}")
            time.sleep(0.2)
        yield base, log_path
    finally:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()


def test_gunicorn_serves_the_api_over_http(gunicorn, api_settings):
    from service import retrieval
    from service.descriptors import DescriptorParams
    from service.storage import repository as repo
    from service.storage.db import session_scope

    base, log_path = gunicorn
    _, key = create_key(api_settings)
    auth = {"Authorization": f"Bearer {key}"}
    created = requests.post(f"{base}/api/v1/datasets", json={"name": f"gunicorn-{time.time_ns()}"}, headers=auth)
    assert created.status_code == 201 and created.headers["Location"].endswith(str(created.json()["id"]))
    dataset_id = created.json()["id"]
    files = [("file", (f"s{s}.obj", sphere_obj(s), "application/octet-stream")) for s in (2, 3, 4)]
    uploaded = requests.post(f"{base}/api/v1/datasets/{dataset_id}/meshes", files=files, data={"label": "ball"},
                             headers={**auth, "X-Request-ID": "upload-1"})
    assert uploaded.status_code == 202, uploaded.text
    assert uploaded.headers["X-Request-ID"] == "upload-1"
    ids = [m["id"] for m in uploaded.json()["meshes"]]
    refused = requests.post(f"{base}/api/v1/datasets/{dataset_id}/meshes", files=files[:1])
    assert refused.status_code == 401 and refused.headers["Content-Type"] == "application/problem+json"

    # descriptors stored as a worker would: both gunicorn workers answer from the same database
    rng = np.random.default_rng(1)
    X = rng.random((3, 64))
    X /= np.linalg.norm(X, axis=1, keepdims=True)
    with session_scope(api_settings) as session:
        for mesh_id, vector in zip(ids, X, strict=False):
            repo.save_descriptors(session, mesh_id, {DescriptorParams("WKS"): vector})
            repo.set_mesh_status(session, mesh_id, "done")
    for _ in range(4):  # several requests: both workers build their own cache
        body = requests.get(f"{base}/api/v1/meshes/{ids[2]}/neighbors", params={"k": 2}).json()
        expected = np.argsort(retrieval.squared_distances(X)[2], kind="stable")
        assert [n["id"] for n in body["neighbors"]] == [ids[i] for i in expected if i != 2]
    assert requests.get(f"{base}/api/v1/meshes/{ids[0]}/file").content == sphere_obj(2)

    # the load client of bench/api_load.py, in a second process, against this server
    dataset_name = created.json()["name"]
    out = subprocess.run([sys.executable, str(REPO / "bench" / "api_load.py"), "run", "--url", base,
                          "--dataset", dataset_name, "--threads", "2", "--seconds", "1.5", "--k", "2"],
                         capture_output=True, text=True, timeout=60, cwd=REPO, env={**os.environ})
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["requests"] > 0 and report["errors"] == 0 and report["collection"] == 3

    # JSON access lines with the request id
    lines = [json.loads(line) for line in log_path.read_text().splitlines() if line.startswith("{")]
    upload_line = next(line for line in lines if line.get("request_id") == "upload-1")
    assert upload_line["status"] == 202 and upload_line["method"] == "POST" and upload_line["caller"]
