"""The suite on any descriptor (issue 11, "The suite on any descriptor"): imported matrices with their own scale
maps through ``scalescope descriptors import`` + ``scalescope analyze --descriptor ... --primary ...``, masking by
an arbitrary scale map against an independent computation, and the per_query vectors behind every mean."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
from click.testing import CliRunner

from cli import cli
from service.analysis.suite import run_suite
from service.retrieval import evaluate
from tests.unit.test_analysis_data import make_collection

N_CLASSES, PER_CLASS = 6, 8


def _imported(seed: int, D: int, S: int, scales: np.ndarray | None):
    rng = np.random.default_rng(seed)
    codes = np.repeat(np.arange(N_CLASSES), PER_CLASS)
    X = np.abs(rng.normal(size=(N_CLASSES, D))[codes] + 0.9 * rng.normal(size=(codes.size, D)))
    return X, np.array([f"class{c}" for c in codes]), scales


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("descriptors")
    rng = np.random.default_rng(3)
    scales = rng.permutation(np.arange(18) % 6)  # 18 dims, 6 scales, an arbitrary (not pooled) map
    X1, labels, _ = _imported(1, 18, 6, scales)
    X2, _, _ = _imported(2, 10, 5, None)  # pooled layout: dimension d -> scale d mod 5
    names = np.array([f"shape{i:02d}" for i in range(labels.size)])
    paths = {}
    for name, X, sc in (("MINE", X1, scales), ("OTHER", X2, None)):
        arrays = {"names": names, "labels": labels, "X": X}
        if sc is not None:
            arrays["scales"] = sc
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        paths[name] = root / f"{name}.npz"
        paths[name].write_bytes(buf.getvalue())
    return paths, {"MINE": (X1, scales), "OTHER": (X2, np.arange(10) % 5)}, labels


def test_analyze_imported_descriptors_with_a_primary(files, tmp_path):
    paths, truth, labels = files
    env = {"DATABASE_URL": f"sqlite:///{tmp_path / 'db.sqlite'}", "CELERY_BROKER_URL": "", "SCALESCOPE_WORKERS": "2"}
    runner = CliRunner()
    for name, path in paths.items():
        res = runner.invoke(cli, ["descriptors", "import", "audit", str(path), "--name", name], env=env,
                            catch_exceptions=False)
        assert res.exit_code == 0, res.output
    out = tmp_path / "out"
    res = runner.invoke(cli, ["analyze", "audit", "--descriptor", "MINE", "--descriptor", "OTHER", "--primary", "MINE",
                              "--out", str(out)], env=env, catch_exceptions=False)
    assert res.exit_code == 0, res.output
    doc = json.loads((out / "results.json").read_text())
    assert doc["descriptors"] == {"analysed": ["MINE", "OTHER"], "primary": "MINE",
                                  "n_scales": {"MINE": 6, "OTHER": 5}}
    for name, S in (("MINE", 6), ("OTHER", 5)):
        assert set(doc["retrieval"][name]) == {"mAP", "P@5", "Top-1"}
        assert len(doc["saliency"][name]) == S
        assert set(doc["scale_groups"][name]) == {"short", "mid", "long", "full"}
        assert name in doc["pr_curves"]
    assert set(doc["retrieval"]) == {"MINE", "OTHER", "MINE saliency-weighted"}
    assert set(doc["fingerprints"]) == {"MINE"} and set(doc["interactions"]) == {"MINE"}
    assert set(doc["shapley"]) == {"MINE"} and len(doc["shapley"]["MINE"]["values"]) == 6
    assert set(doc["per_class"]["class0"]) == {"MINE", "OTHER", "MINE-weighted"}
    assert doc["sensitivity"] == [] and any("sensitivity" in n for n in doc["notes"])
    # Masking scale s zeroes every dimension mapped to s: an independent computation from the file's matrix.
    for name, (X, scales) in truth.items():
        full = evaluate(X, labels)
        assert doc["retrieval"][name]["mAP"] == pytest.approx(full.mAP, abs=1e-12)
        for s, value in enumerate(doc["saliency"][name]):
            Z = X.copy()
            Z[:, scales == s] = 0.0
            assert value == pytest.approx(full.mAP - evaluate(Z, labels).mAP, abs=1e-12), (name, s)
    report = (out / "report.md").read_text()
    assert "**Primary:** MINE" in report and "| MINE" in report and "| OTHER" in report


def test_unknown_descriptor_and_primary_are_refused(files, tmp_path):
    paths, _, _ = files
    env = {"DATABASE_URL": f"sqlite:///{tmp_path / 'db.sqlite'}", "CELERY_BROKER_URL": ""}
    runner = CliRunner()
    runner.invoke(cli, ["descriptors", "import", "audit", str(paths["MINE"]), "--name", "MINE"], env=env,
                  catch_exceptions=False)
    res = runner.invoke(cli, ["analyze", "audit", "--descriptor", "NOPE"], env=env)
    assert res.exit_code != 0 and "no descriptor 'NOPE'" in res.output + str(res.exception)
    res = runner.invoke(cli, ["analyze", "audit", "--descriptor", "MINE", "--primary", "OTHER"], env=env)
    # the request's own wording, the same from the CLI and the API (service.analysis.request)
    assert res.exit_code != 0
    assert "primary 'OTHER' is not among the descriptors (MINE)" in res.output + str(res.exception)


def test_every_reported_mean_is_the_nanmean_of_its_per_query_vector():
    coll = make_collection(n_classes=6, per_class=7, T=6, seed=5, noise=0.8, grid=((100, None), (50, 16)))
    suite = run_suite(coll, T=6, n_random=4, n_shapley=6, block_rows=9)
    doc, pq = suite.doc, suite.per_query
    near = lambda a, b: abs(a - b) <= 1e-12  # noqa: E731
    for name, m in doc["retrieval"].items():
        for metric, key in (("mAP", "AP"), ("P@5", "P@5"), ("Top-1", "Top-1")):
            assert near(m[metric], np.nanmean(pq[f"retrieval/{name}/{key}"])), (name, metric)
    for name, sal in doc["saliency"].items():
        full = np.nanmean(pq[f"retrieval/{name}/AP"])
        for i, s in enumerate(sal):
            assert near(s, full - np.nanmean(pq[f"masked/{name}/{i}"]))
        for g in ("short", "mid", "long"):
            assert near(doc["scale_groups"][name][g]["mAP"], np.nanmean(pq[f"group/{name}/{g}"]))
    maps = [np.nanmean(pq[f"random/{j}"]) for j in range(4)]
    assert near(doc["robustness"]["random"]["mAP_mean"], np.mean(maps))
    assert near(doc["robustness"]["cross_fold"]["mAP"], np.nanmean(pq["cross_fold"]))
    assert near(doc["robustness"]["held_out"]["mAP"], np.nanmean(pq["held_out"]))
    base = np.nanmean(pq["sensitivity/WKS/K100/T6"]) if "sensitivity/WKS/K100/T6" in pq else None
    for row in doc["sensitivity"]:
        key = f"sensitivity/WKS/K{row['K']}/T{row['T']}"
        if row["WKS_delta"] is not None and base is not None:
            assert near(row["WKS_delta"], np.nanmean(pq[key]) - base)
    assert all(v.shape == (len(coll),) and v.dtype == np.float64 for v in pq.values())
    assert suite.codes.shape == (len(coll),)


@pytest.mark.services
def test_analyses_endpoint_takes_descriptors_and_primary(files, client, auth, start_worker):
    from bench.faultkit import wait_until
    from tests.helpers import new_dataset

    paths, truth, labels = files
    dataset_id = new_dataset(client, auth, "desc")
    form = {"file": (io.BytesIO(paths["MINE"].read_bytes()), "MINE.npz"), "name": "MINE"}
    assert client.post(f"/api/v1/datasets/{dataset_id}/descriptors", data=form, headers=auth,
                       content_type="multipart/form-data").status_code == 201
    url = f"/api/v1/datasets/{dataset_id}/analyses"
    bad = client.post(url, json={"descriptors": ["MINE", "NOPE"]}, headers=auth)
    assert bad.status_code == 422 and bad.get_json()["code"] == "descriptor_not_found"
    assert "NOPE" in bad.get_json()["detail"]
    bad = client.post(url, json={"descriptors": ["MINE"], "primary": "WKS"}, headers=auth)
    assert bad.status_code == 422 and bad.get_json()["code"] == "invalid_parameters"
    response = client.post(url, json={"descriptors": ["MINE"], "primary": "MINE", "n_random": 3}, headers=auth)
    assert response.status_code == 202
    location = response.headers["Location"]
    start_worker(concurrency=1)
    seen = []

    def ended():
        doc = client.get(location).get_json()
        seen.append((doc["stage"], doc["progress"]))
        return doc if doc["status"] in ("done", "failed") else None

    analysis = wait_until(ended, timeout=240, what="analysis", interval=0.2)
    assert analysis["status"] == "done", analysis["error"]
    assert analysis["parameters"]["descriptors"] == ["MINE"] and analysis["parameters"]["primary"] == "MINE"
    results = client.get(f"{location}/results").get_json()
    X, scales = truth["MINE"]
    assert results["retrieval"]["MINE"]["mAP"] == pytest.approx(evaluate(X, labels).mAP, abs=1e-12)
    assert len(results["saliency"]["MINE"]) == 6 and results["descriptors"]["primary"] == "MINE"
    assert set(results["fingerprints"]) == {"MINE"} and results["estimates"] == {}
