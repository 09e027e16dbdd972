"""``scalescope upload`` / ``scalescope remote`` against the real API (gunicorn on loopback, real PostgreSQL and
Redis). No worker consumes this test's queue, so uploaded meshes stay ``queued``: the client is what is tested here
(the full path to ``done`` is in tests/system/test_deploy.py)."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import time
import uuid
from pathlib import Path

import pytest
import requests
from click.testing import CliRunner

from cli import cli
from tests.system.test_deploy import (
    BIN,
    REDIS_HOST,
    REDIS_PORT,
    REPO,
    _free_port,
    _reachable,
    redis_database,
    running,
    throwaway_database,
)

pytestmark = pytest.mark.services
KEY = "ss_upload-client-test-" + uuid.uuid4().hex


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """A gunicorn API with an environment key, its access log path, on a fresh database."""
    if not (_reachable("127.0.0.1", 5432) and _reachable(REDIS_HOST, REDIS_PORT)):
        pytest.skip("the local PostgreSQL (5432) and Redis (6379) are not running")
    tmp = tmp_path_factory.mktemp("api")
    port = _free_port()
    access_log = tmp / "access.log"
    with throwaway_database() as database_url, redis_database() as redis_db:
        env = {k: v for k, v in os.environ.items() if not k.startswith(("SCALESCOPE_", "CELERY_", "DATABASE_"))}
        env.update(
            DATABASE_URL=database_url,
            CELERY_BROKER_URL=f"redis://{REDIS_HOST}:{REDIS_PORT}/{redis_db}",
            SCALESCOPE_CELERY_QUEUE=f"upload-client-{uuid.uuid4().hex[:8]}",
            SCALESCOPE_API_KEYS=KEY,
            OPENBLAS_NUM_THREADS="1",
            PATH=f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}",
            GUNICORN_CMD_ARGS=f"--bind=127.0.0.1:{port} --workers=1 --access-logfile={access_log}",
        )
        migrated = subprocess.run(["alembic", "upgrade", "head"], cwd=REPO, env=env, capture_output=True, text=True,
                                  timeout=120)
        assert migrated.returncode == 0, migrated.stderr
        with running(["gunicorn", "api.wsgi:app"], env, tmp / "api.log") as proc:
            url = f"http://127.0.0.1:{port}"
            deadline = time.monotonic() + 60
            while True:
                try:
                    if requests.get(url + "/healthz", timeout=2).status_code == 200:
                        break
                except requests.RequestException:
                    pass
                assert proc.poll() is None, (tmp / "api.log").read_text()[-3000:]
                assert time.monotonic() < deadline, "the API did not start"
                time.sleep(0.3)
            yield {"url": url, "access_log": access_log}


@pytest.fixture(scope="module")
def mesh_files(tmp_path_factory) -> list[Path]:
    """Four distinct valid meshes (642 vertices; the API needs more than K_max + 1 = 151)."""
    import numpy as np
    import trimesh

    folder = tmp_path_factory.mktemp("pool")
    rng = np.random.default_rng(0)
    sphere = trimesh.creation.icosphere(subdivisions=3)
    paths = []
    for i in range(4):
        vertices = sphere.vertices * (1.0, 1.0 + 0.2 * i, 1.0) + rng.normal(scale=1e-3, size=sphere.vertices.shape)
        path = folder / f"m{i}.off"
        trimesh.Trimesh(vertices, sphere.faces, process=False).export(path)
        paths.append(path)
    return paths


def make_folder(root: Path, files: list[Path], labels: list[str] | None) -> Path:
    folder = root / f"ds-{uuid.uuid4().hex[:6]}"
    (folder / "meshes").mkdir(parents=True)
    for path in files:
        shutil.copy(path, folder / "meshes" / path.name)
    if labels is not None:
        rows = [f"meshes/{p.name},{label}" for p, label in zip(files, labels, strict=False)]
        (folder / "labels.csv").write_text("file,class\n" + "\n".join(rows) + "\n")
    return folder


def invoke(*args: str):
    return CliRunner().invoke(cli, list(args), catch_exceptions=False)


def server_meshes(url: str, dataset: str) -> list[dict]:
    (found,) = [d for d in requests.get(url + "/api/v1/datasets", timeout=10).json()["items"] if d["name"] == dataset]
    return requests.get(f"{url}/api/v1/datasets/{found['id']}/meshes", timeout=10).json()["items"]


def upload_posts(access_log: Path) -> int:
    return len(re.findall(r'"POST /api/v1/datasets/\d+/meshes', access_log.read_text()))


def test_upload_then_rerun_uploads_nothing(server, mesh_files, tmp_path):
    url, name = server["url"], f"twice-{uuid.uuid4().hex[:6]}"
    folder = make_folder(tmp_path, mesh_files[:3], ["a", "b", "a"])
    # --jobs 1: the whole dataset in file order (with more jobs only each class's order is kept:
    # tests/system/test_client.py)
    first = invoke("upload", str(folder), "--url", url, "--key", KEY, "--dataset", name, "--quiet", "--jobs", "1")
    assert first.exit_code == 0, first.output
    assert "3 uploaded, 0 already on the server, 0 failed" in first.output
    stored = server_meshes(url, name)
    assert [(m["name"], m["label"]) for m in stored] == [("m0.off", "a"), ("m1.off", "b"), ("m2.off", "a")]
    assert [m["position"] for m in stored] == sorted(m["position"] for m in stored)  # labels.csv order

    posts_before = upload_posts(server["access_log"])
    second = invoke("upload", str(folder), "--url", url, "--key", KEY, "--dataset", name, "--quiet")
    assert second.exit_code == 0, second.output
    assert "0 uploaded, 3 already on the server, 0 failed" in second.output
    assert upload_posts(server["access_log"]) == posts_before  # not one file was sent again
    assert [m["id"] for m in server_meshes(url, name)] == [m["id"] for m in stored]


def test_interrupted_upload_resumes(server, mesh_files, tmp_path):
    url, name = server["url"], f"resume-{uuid.uuid4().hex[:6]}"
    folder = make_folder(tmp_path, mesh_files, ["a", "a", "b", "b"])
    partial = tmp_path / "first-two.csv"
    partial.write_text("\n".join((folder / "labels.csv").read_text().splitlines()[:3]) + "\n")
    assert invoke("upload", str(folder), "--url", url, "--key", KEY, "--dataset", name, "--labels", str(partial),
                  "--quiet").exit_code == 0
    resumed = invoke("upload", str(folder), "--url", url, "--key", KEY, "--dataset", name, "--quiet")
    assert resumed.exit_code == 0, resumed.output
    assert "2 uploaded, 2 already on the server, 0 failed" in resumed.output
    assert [m["name"] for m in server_meshes(url, name)] == ["m0.off", "m1.off", "m2.off", "m3.off"]


def test_duplicate_in_one_folder_counts_as_done(server, mesh_files, tmp_path):
    """The second copy is answered 409 by the server (its sha256 was not listed yet): done, not failed."""
    url, name = server["url"], f"dup-{uuid.uuid4().hex[:6]}"
    folder = make_folder(tmp_path, mesh_files[:1], labels=None)
    shutil.copy(mesh_files[0], folder / "meshes" / "copy.off")
    result = invoke("upload", str(folder), "--url", url, "--key", KEY, "--dataset", name, "--quiet")
    assert result.exit_code == 0, result.output
    assert "1 uploaded, 1 already on the server, 0 failed" in result.output
    (stored,) = server_meshes(url, name)
    assert stored["label"] is None  # no labels.csv: unlabelled


def test_bad_mesh_is_reported_and_the_rest_uploaded(server, mesh_files, tmp_path):
    url, name = server["url"], f"bad-{uuid.uuid4().hex[:6]}"
    folder = make_folder(tmp_path, mesh_files[:2], labels=None)
    (folder / "meshes" / "broken.obj").write_bytes(b"this is not a mesh\x00\xff\n")
    result = CliRunner().invoke(
        cli, ["upload", str(folder), "--url", url, "--key", KEY, "--dataset", name, "--quiet"]
    )
    assert result.exit_code == 1
    assert "2 uploaded, 0 already on the server, 1 failed" in result.stdout
    assert re.search(r"failed: .*broken\.obj: POST .*HTTP 4(22|15)", result.stderr), result.stderr
    assert sorted(m["name"] for m in server_meshes(url, name)) == ["m0.off", "m1.off"]


def test_wrong_key_is_a_clear_error(server, mesh_files, tmp_path):
    folder = make_folder(tmp_path, mesh_files[:1], ["a"])
    result = invoke("upload", str(folder), "--url", server["url"], "--key", "ss_wrong", "--quiet")
    assert result.exit_code == 1
    assert "HTTP 401" in result.output and "check --key" in result.output


def test_unreachable_server_is_a_clear_error(mesh_files, tmp_path):
    folder = make_folder(tmp_path, mesh_files[:1], ["a"])
    result = invoke("upload", str(folder), "--url", f"http://127.0.0.1:{_free_port()}", "--key", KEY, "--quiet")
    assert result.exit_code == 1
    assert "cannot reach the server" in result.output


def test_labels_naming_a_missing_file_sends_nothing(server, mesh_files, tmp_path):
    name = f"missing-{uuid.uuid4().hex[:6]}"
    folder = make_folder(tmp_path, mesh_files[:1], ["a"])
    with (folder / "labels.csv").open("a") as handle:
        handle.write("meshes/nope.off,b\n")
    result = invoke("upload", str(folder), "--url", server["url"], "--key", KEY, "--dataset", name, "--quiet")
    assert result.exit_code == 1
    assert "1 mesh file(s) not found" in result.output and "meshes/nope.off" in result.output
    names = [d["name"] for d in requests.get(server["url"] + "/api/v1/datasets", timeout=10).json()["items"]]
    assert name not in names  # checked before anything is created


def test_remote_commands_report_server_errors(server):
    missing = invoke("remote", "analyze", f"absent-{uuid.uuid4().hex[:6]}", "--url", server["url"], "--key", KEY)
    assert missing.exit_code == 1 and "no dataset named" in missing.output
    report = invoke("remote", "report", "999999", "--url", server["url"])
    assert report.exit_code == 1 and "HTTP 404" in report.output
