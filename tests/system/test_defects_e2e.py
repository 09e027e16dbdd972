"""Every defect kind of bench/defectgen.py through the whole stack: `scalescope reproduce` in its three modes,
`ingest` + `compute` with changed options, and the API upload (with and without repair, dataset defaults) computed
by a real Celery worker. A small folder: 3 SHREC'11 classes x 3 clean meshes, plus 2 defective copies per kind.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from cli import cli
from tests.helpers import new_dataset, shrec_subset, unique_name, upload, wait_until

pytestmark = [pytest.mark.shared, pytest.mark.slow]

N_RANDOM, N_BOOT = 5, 10
PER_KIND = 2
REMEDY_WORDS = ("--repair", "--laplacian", "repair", "laplacian", "SCALESCOPE_")


def _defectgen():
    from bench import defectgen

    return defectgen


def _format_of(kind: str) -> str:
    """The file format defectgen writes this defect in (a point cloud: XYZ)."""
    return _defectgen().DEFECT_FORMATS[kind]


@pytest.fixture(scope="module")
def defect_folder(tmp_path_factory) -> tuple[Path, dict[str, str]]:
    """(folder with labels.csv, {mesh name: defect kind or "clean"})."""
    from service.mesh import load_mesh

    gen = _defectgen()
    clean = shrec_subset(3, 3)
    root = tmp_path_factory.mktemp("defects")
    (root / "meshes").mkdir()
    rows, kinds = [], {}
    for path, label in clean:
        name = f"meshes/clean-{path.name}"
        shutil.copyfile(path, root / name)  # a copy in tmp: a symlink out of the folder is named by its target
        rows.append((name, label))
        kinds[name] = "clean"
    rng = np.random.default_rng(24)
    for i, kind in enumerate(gen.DEFECT_KINDS):
        for j in range(PER_KIND):
            path, label = clean[(3 * (i + j) + j) % len(clean)]
            mesh = load_mesh(path)
            V, F = gen.apply_defect(np.asarray(mesh.vertices), np.asarray(mesh.faces), kind, rng)
            name = f"meshes/{kind}-{j}.{_format_of(kind)}"
            gen.write_mesh(root / name, V, F, _format_of(kind))
            rows.append((name, label))
            kinds[name] = kind
    with open(root / "labels.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["file", "class"])
        writer.writerows(rows)
    return root, kinds


def _rows(database_url: str, dataset: str) -> dict[str, dict]:
    """{mesh name: its row} of one dataset, read with SQL (JSON columns decoded)."""
    from sqlalchemy import create_engine, text

    engine = create_engine(database_url)
    with engine.connect() as conn:
        rows = conn.execute(text(
            "SELECT m.name, m.status, m.error_code, m.error, m.quality, m.repair, m.repair_log, m.laplacian, m.data, "
            "m.id FROM meshes m JOIN datasets d ON d.id = m.dataset_id WHERE d.name = :name"), {"name": dataset})
        out = {}
        for name, status, code, error, quality, repair, log, laplacian, data, mesh_id in rows:
            def decode(value):
                return json.loads(value) if isinstance(value, str) else value

            out[name] = {"status": status, "error_code": code, "error": error, "quality": decode(quality),
                         "repair": decode(repair), "repair_log": decode(log), "laplacian": laplacian,
                         "data": bytes(data), "id": mesh_id}
        spectra = conn.execute(text("SELECT mesh_id, laplacian FROM spectra")).all()
    engine.dispose()
    by_id = {row["id"]: name for name, row in out.items()}
    for mesh_id, laplacian in spectra:
        if mesh_id in by_id:
            out[by_id[mesh_id]].setdefault("spectra", set()).add(laplacian)
    return out


def _invoke(args: list[str], env: dict):
    return CliRunner().invoke(cli, args, env=env, catch_exceptions=False)


def _assert_never_internal(rows: dict[str, dict]) -> None:
    """No internal error, every refusal names what to do, every parseable file has its quality measured."""
    for name, row in rows.items():
        assert row["error_code"] != "internal_error", (name, row["error"])
        if row["status"] == "failed":
            assert any(word in row["error"] for word in REMEDY_WORDS), (name, row["error_code"], row["error"])
        assert row["quality"] is not None, name


def _assert_files_untouched(rows: dict[str, dict], root: Path) -> None:
    for name, row in rows.items():
        assert hashlib.sha256(row["data"]).digest() == hashlib.sha256((root / name).read_bytes()).digest(), name


def test_reproduce_every_defect_kind_default_repair_and_robust(defect_folder, tmp_path):
    root, kinds = defect_folder
    env = {"DATABASE_URL": f"sqlite:///{tmp_path / 'scalescope.db'}", "CELERY_BROKER_URL": "",
           "SCALESCOPE_WORKERS": "2"}
    base = ["reproduce", str(root), "--dataset", "defects", "--n-random", str(N_RANDOM), "--n-boot", str(N_BOOT),
            "--quiet"]

    # the paper's path: what cannot be computed is refused with a code and its remedy, the rest is analysed
    result = _invoke(base + ["--out", str(tmp_path / "default")], env)
    assert result.exit_code == 0, result.output
    rows = _rows(env["DATABASE_URL"], "defects")
    _assert_never_internal(rows)
    _assert_files_untouched(rows, root)
    assert all(rows[n]["status"] == "done" for n, k in kinds.items() if k == "clean")
    refused = {n for n, r in rows.items() if r["status"] == "failed"}
    assert all(rows[n]["error_code"] == "mesh_point_cloud" for n in refused if kinds[n] == "point_cloud")
    for code in {rows[n]["error_code"] for n in refused}:
        assert f"refused [{code}]" in result.output
    results = json.loads((tmp_path / "default" / "results.json").read_text())
    quality = results["quality"]
    assert quality["n_shapes"] == results["config"]["n_shapes"] == len(kinds) - len(refused)
    flagged = {n for n in quality["shapes"]}
    assert flagged and all(kinds[n] != "clean" for n in flagged)
    assert quality["n_flagged"] == len(flagged) == sum(1 for n in kinds if n not in refused and rows[n]["quality"]
                                                       ["flags"])
    assert quality["repaired"] == {} and quality["laplacian"] == {"cotan": quality["n_shapes"], "robust": 0}
    assert quality["retrieval"]["flagged"]["n"] + quality["retrieval"]["clean"]["n"] == quality["n_shapes"]
    assert results["config"]["laplacian"] == "cotan"

    # --repair: every kind but the point clouds (no faces: the robust Laplacian's) is computed on repaired geometry
    result = _invoke(base + ["--out", str(tmp_path / "repair"), "--repair"], env)
    assert result.exit_code == 0, result.output
    rows = _rows(env["DATABASE_URL"], "defects")
    _assert_never_internal(rows)
    _assert_files_untouched(rows, root)
    for name, kind in kinds.items():
        if kind != "point_cloud":
            assert rows[name]["status"] == "done", (name, rows[name]["error"])
        assert rows[name]["repair"] is not None and rows[name]["laplacian"] == "cotan"
    results = json.loads((tmp_path / "repair" / "results.json").read_text())
    repaired = results["quality"]["repaired"]
    assert repaired and all(kinds[n] != "clean" for n in repaired)
    assert all(any(step["changed"] for step in log["steps"]) for log in repaired.values())
    for kind in _defectgen().RESTORABLE:  # what repair undoes exactly, it did change
        assert any(kinds[n] == kind for n in repaired), kind

    # --repair --laplacian robust: everything, point clouds included; the analysis reads the robust descriptors
    result = _invoke(base + ["--out", str(tmp_path / "robust"), "--repair", "--laplacian", "robust"], env)
    assert result.exit_code == 0, result.output
    rows = _rows(env["DATABASE_URL"], "defects")
    _assert_never_internal(rows)
    assert all(row["status"] == "done" and "robust" in row["spectra"] for row in rows.values()), \
        {n: r["error"] for n, r in rows.items() if r["status"] != "done"}
    results = json.loads((tmp_path / "robust" / "results.json").read_text())
    assert results["config"]["laplacian"] == "robust" and results["config"]["n_shapes"] == len(kinds)
    assert results["quality"]["laplacian"] == {"cotan": 0, "robust": len(kinds)}


def test_ingest_then_compute_with_changed_options_recomputes(defect_folder, tmp_path):
    root, kinds = defect_folder
    env = {"DATABASE_URL": f"sqlite:///{tmp_path / 'scalescope.db'}", "CELERY_BROKER_URL": "",
           "SCALESCOPE_WORKERS": "1"}
    result = _invoke(["ingest", str(root), "--dataset", "d", "--repair", "--weld-tolerance", "1e-5",
                      "--laplacian", "robust"], env)
    assert result.exit_code == 0, result.output
    rows = _rows(env["DATABASE_URL"], "d")
    assert all(r["status"] == "queued" and r["quality"] is not None for r in rows.values())
    assert all(r["repair"]["weld_tolerance"] == 1e-5 and r["laplacian"] == "robust" for r in rows.values())
    result = _invoke(["compute", "--dataset", "d"], env)
    assert result.exit_code == 0, result.output
    rows = _rows(env["DATABASE_URL"], "d")
    _assert_never_internal(rows)
    assert all(r["status"] == "done" and r["spectra"] == {"robust"} for r in rows.values())

    # back to the paper's path: every mesh is computed again with cotan, its robust spectrum stays beside it
    result = _invoke(["compute", "--dataset", "d", "--no-repair", "--laplacian", "cotan"], env)
    assert result.exit_code == 0, result.output
    assert f"{len(kinds)} mesh(es) computed" in result.output
    rows = _rows(env["DATABASE_URL"], "d")
    _assert_never_internal(rows)
    for name, row in rows.items():
        assert row["repair"] is None and row["repair_log"] is None and row["laplacian"] == "cotan"
        if row["status"] == "done":
            assert row["spectra"] == {"cotan"}  # the repair changed: the old geometry's spectra are gone
        else:
            assert kinds[name] != "clean"
    # unchanged options: nothing to compute
    result = _invoke(["compute", "--dataset", "d", "--no-repair", "--laplacian", "cotan"], env)
    assert "0 mesh(es) computed" in result.output
    bad = CliRunner().invoke(cli, ["compute", "--dataset", "d", "--weld-tolerance", "1e-4"], env=env)
    assert bad.exit_code != 0 and "--repair" in (bad.output + str(bad.exception))


@pytest.mark.services
def test_api_upload_every_kind_with_and_without_repair_on_a_celery_worker(defect_folder, client, auth,
                                                                          start_worker):
    root, kinds = defect_folder
    start_worker(concurrency=1)
    files = {n: (root / n).read_bytes() for n in kinds}

    # without repair (the paper's path): stored, or refused at once with its code and remedy
    plain = new_dataset(client, auth, "defects-plain")
    accepted_plain = {}
    for name in kinds:
        response = upload(client, auth, plain, [(Path(name).name, files[name])], label="x")
        if response.status_code == 202:
            accepted_plain[name] = response.get_json()["id"]
        else:
            problem = response.get_json()
            assert response.status_code in (413, 415, 422), problem
            assert problem["code"] != "internal_error" and any(w in problem["detail"] for w in REMEDY_WORDS), problem
    assert all(kinds[n] != "point_cloud" for n in accepted_plain)

    # a dataset whose default is repair + robust: uploads without the fields take it; everything computes
    response = client.post("/api/v1/datasets", json={"name": unique_name("defects-fixed"), "repair": True,
                                                     "laplacian": "robust"}, headers=auth)
    assert response.status_code == 201, response.get_json()
    fixed = response.get_json()
    assert fixed["laplacian"] == "robust" and fixed["repair"]["min_component_share"] == 0.01
    ids = {}
    for name in kinds:
        response = upload(client, auth, fixed["id"], [(Path(name).name, files[name])], label=name.split("-")[0])
        assert response.status_code == 202, response.get_json()
        mesh = response.get_json()["meshes"][0]
        assert mesh["laplacian"] == "robust" and mesh["repair"] is not None and mesh["quality"] is not None
        ids[name] = mesh["id"]

    def finished():
        docs = {n: client.get(f"/api/v1/meshes/{i}").get_json() for n, i in {**ids, **{
            "plain:" + k: v for k, v in accepted_plain.items()}}.items()}
        return docs if all(d["status"] in ("done", "failed") for d in docs.values()) else None

    docs = wait_until(finished, 300, "the defect meshes to finish")
    for name, doc in docs.items():
        assert doc["error_code"] != "internal_error", (name, doc["error"])
        if not name.startswith("plain:"):
            assert doc["status"] == "done", (name, doc["error"])
            assert any(k.endswith("/L=robust") for k in doc["descriptors"])
        elif doc["status"] == "failed":
            assert any(w in doc["error"] for w in REMEDY_WORDS), doc["error"]
    repaired = [n for n in ids if docs[n]["repair_log"] and any(s["changed"] for s in docs[n]["repair_log"]["steps"])]
    assert repaired and all(kinds[n] != "clean" for n in repaired)

    summary = client.get(f"/api/v1/datasets/{fixed['id']}/quality").get_json()
    assert summary["n_meshes"] == summary["n_measured"] == len(kinds)
    assert summary["laplacian"] == {"cotan": 0, "robust": len(kinds)} and summary["repaired"] == len(repaired)
    flagged = sum(1 for n in kinds if docs[n]["quality"]["flags"])
    assert summary["n_flagged"] == flagged and summary["failed"] == {}
    some_flag = next(iter(summary["counts"]))
    page = client.get(f"/api/v1/datasets/{fixed['id']}/meshes", query_string={"flag": some_flag}).get_json()
    assert page["total"] == summary["counts"][some_flag]
    assert all(some_flag in m["quality"]["flags"] for m in page["items"])

    # the dataset's defaults change for later uploads; a bad policy is a 400/422 naming the field
    response = client.patch(f"/api/v1/datasets/{fixed['id']}/defaults", json={"repair": False, "laplacian": "cotan"},
                            headers=auth)
    assert response.status_code == 200 and response.get_json()["repair"] is None
    bad = client.patch(f"/api/v1/datasets/{fixed['id']}/defaults", json={"repair": {"weld_tolerance": -1}},
                       headers=auth)
    assert bad.status_code in (400, 422) and "repair" in json.dumps(bad.get_json())
    first = next(iter(kinds))  # a clean mesh, changed by one byte (a new sha256)
    later = upload(client, auth, fixed["id"], [("x" + Path(first).suffix, files[first] + b"\n")], label="x")
    assert later.status_code == 202, later.get_json()  # no fields: the new defaults
    assert later.get_json()["meshes"][0]["repair"] is None
    assert later.get_json()["meshes"][0]["laplacian"] == "cotan"
    bad = client.post(f"/api/v1/datasets/{fixed['id']}/meshes", headers=auth, content_type="multipart/form-data",
                      data={"file": [(io.BytesIO(b"OFF\n"), "y.off")], "repair": "yes please"})
    assert bad.status_code == 400 and "repair" in json.dumps(bad.get_json().get("errors")), bad.get_json()

    # the pages show the flags and the repair steps
    page = client.get(f"/datasets/{fixed['id']}", headers=auth).get_data(as_text=True)
    assert 'id="quality-flags"' in page and some_flag in page
    one = repaired[0]
    page = client.get(f"/meshes/{ids[one]}", headers=auth).get_data(as_text=True)
    assert 'id="repair-steps"' in page
    assert all(flag in page for flag in docs[one]["quality"]["flags"])
