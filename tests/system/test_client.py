"""``scalescope.Client`` against the real API (gunicorn on loopback, PostgreSQL, Redis; no worker consumes the
queue, so meshes stay queued): concurrent batched uploads keep each class's order, a refused batch is resent file
by file, a descriptor typo is refused with a suggestion before any analysis row exists."""

from __future__ import annotations

import uuid

import pytest
import requests

import scalescope as ss
from scalescope.client import local_meshes, plan_lanes
from tests.system.test_upload_client import KEY, make_folder, mesh_files, server  # noqa: F401  (fixtures)

pytestmark = pytest.mark.services


def _stored(url: str, name: str) -> list[dict]:
    client = ss.Client(url, KEY)
    return client.meshes(client.require_dataset(name)["id"])


@pytest.fixture()
def eight(mesh_files, tmp_path_factory):  # noqa: F811
    """8 distinct meshes (the 4 of the module, each also scaled) labelled a, b, a, b, ..."""
    import trimesh

    folder = tmp_path_factory.mktemp("eight")
    paths = []
    for i, path in enumerate(mesh_files):
        mesh = trimesh.load(path, process=False)
        for j, scale in enumerate((1.0, 1.5)):
            out = folder / f"m{i}{j}.off"
            trimesh.Trimesh(mesh.vertices * scale, mesh.faces, process=False).export(out)
            paths.append(out)
    return paths


def test_concurrent_batches_keep_the_order_within_each_class(server, eight, tmp_path):  # noqa: F811
    labels = ["a", "b"] * 4
    folder = make_folder(tmp_path, eight, labels)
    name = f"lanes-{uuid.uuid4().hex[:6]}"
    client = ss.Client(server["url"], KEY)
    summary = client.upload(name, folder, jobs=4, batch=2)
    assert (summary.uploaded, summary.already_present, summary.failed) == (8, 0, [])
    stored = _stored(server["url"], name)
    assert len(stored) == 8
    for label in "ab":
        in_order = [m["name"] for m in sorted(stored, key=lambda m: m["position"]) if m["label"] == label]
        assert in_order == [p.name for p, lab in zip(eight, labels, strict=True) if lab == label]
    again = client.upload(name, folder, jobs=4, batch=2)
    assert (again.uploaded, again.already_present) == (0, 8)


def test_a_refused_batch_is_sent_again_file_by_file(server, mesh_files, tmp_path):  # noqa: F811
    folder = make_folder(tmp_path, mesh_files[:3], labels=None)
    (folder / "meshes" / "m1b.obj").write_bytes(b"not a mesh\n")  # sorted between m1 and m2: one batch of 4
    name = f"refused-{uuid.uuid4().hex[:6]}"
    summary = ss.Client(server["url"], KEY).upload(name, folder, jobs=1, batch=10)
    assert summary.uploaded == 3 and [f.rsplit("/", 1)[-1] for f, _ in summary.failed] == ["m1b.obj"]
    assert "HTTP 4" in summary.failed[0][1]
    assert sorted(m["name"] for m in _stored(server["url"], name)) == ["m0.off", "m1.off", "m2.off"]


def test_plan_lanes_by_class_and_size(mesh_files, tmp_path):  # noqa: F811
    folder = make_folder(tmp_path, mesh_files, ["a", "a", "b", "a"])
    files = local_meshes(folder, folder / "labels.csv")
    lanes = plan_lanes(files, jobs=4, batch=2, max_bytes=10**9)
    assert [[[f.path.name for f in batch] for batch in lane] for lane in lanes] == [
        [["m0.off", "m1.off"], ["m3.off"]], [["m2.off"]]]
    one = plan_lanes(files, jobs=1, batch=10, max_bytes=10**9)  # file order, batches break where the label does
    assert [[f.path.name for f in batch] for batch in one[0]] == [["m0.off", "m1.off"], ["m2.off"], ["m3.off"]]
    tiny = plan_lanes(files, jobs=1, batch=10, max_bytes=1)
    assert all(len(batch) == 1 for batch in tiny[0])


def test_a_descriptor_typo_gets_a_suggestion_and_no_analysis_row(server, mesh_files, tmp_path):  # noqa: F811
    name = f"typo-{uuid.uuid4().hex[:6]}"
    client = ss.Client(server["url"], KEY)
    client.upload(name, make_folder(tmp_path, mesh_files[:2], ["a", "b"]))
    first = client.analyze(name, use_finished=True)
    with pytest.raises(ss.ClientError) as refused:
        client.analyze(name, descriptors=["HKS", "WSK"], use_finished=True)
    assert refused.value.status == 422 and refused.value.code == "descriptor_not_found"
    assert "did you mean 'WKS'?" in refused.value.message
    with pytest.raises(ss.ClientError, match="unknown analysis option"):
        client.analyze(name, descriptor="WKS")  # the old single field is not an option here
    second = client.analyze(name, descriptors=["SIHKS/K100/T16"], use_finished=True)  # a full key is a name
    assert second["id"] == first["id"] + 1  # the refused request stored nothing (not even a rolled-back row)
    assert client.analysis(second["id"])["parameters"]["descriptors"] == ["SIHKS/K100/T16"]


def test_errors_are_one_readable_line(server):  # noqa: F811
    client = ss.Client(server["url"], "ss_wrong")
    with pytest.raises(ss.ClientError) as denied:
        client.ensure_dataset("x")
    assert denied.value.status == 401 and "check --key" in denied.value.message
    with pytest.raises(ss.ClientError, match="no dataset named"):
        ss.Client(server["url"], KEY).analyze(f"absent-{uuid.uuid4().hex[:6]}")
    down = ss.Client("http://127.0.0.1:9", KEY, retries=0)
    with pytest.raises(ss.ClientError) as refused:
        down.datasets()
    assert "connection refused" in refused.value.message and refused.value.status is None
    assert requests.get(server["url"] + "/healthz", timeout=5).status_code == 200
