"""``scalescope reproduce`` through the database: embedded (SQLite + local pool) and PostgreSQL + a real Celery
worker, both equal to the in-memory path (pipeline -> Collection -> run_analysis) on a small SHREC'11 subset.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from cli import cli
from tests.helpers import shared_dataset, unique_name

N_CLASSES, PER_CLASS = 4, 5  # 20 meshes of ~250 vertices: seconds, not minutes
N_RANDOM = 5


@pytest.fixture(scope="module")
def shrec_subset(tmp_path_factory) -> Path:
    """A labels.csv over the first PER_CLASS meshes of N_CLASSES classes (symlinks: nothing copied)."""
    source = shared_dataset("shrec11-simplified")
    with open(source / "labels.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    classes = sorted({r["class"] for r in rows})[:N_CLASSES]
    chosen = [r for c in classes for r in [r for r in rows if r["class"] == c][:PER_CLASS]]
    root = tmp_path_factory.mktemp("shrec-subset")
    (root / "meshes").mkdir()
    for r in chosen:
        (root / r["file"]).symlink_to(source / r["file"])
    with open(root / "labels.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["file", "class"])
        writer.writerows((r["file"], r["class"]) for r in chosen)
    return root


@pytest.fixture(scope="module")
def in_memory_retrieval(shrec_subset) -> dict:
    """The retrieval table computed with no database at all."""
    from service.analysis import Collection, run_analysis
    from service.config import Settings
    from service.datasets.labels import read_labels
    from service.pipeline import compute_mesh, descriptor_grid, required_k_max

    settings = Settings()
    grid = descriptor_grid(100, 32)
    entries = read_labels(shrec_subset)
    per_mesh = [compute_mesh(Path(e.path).read_bytes(), "obj", k_max=required_k_max(grid, settings),
                             hks_c="4pi2", grid=grid).descriptors for e in entries]
    keys = {p.key: p for p in per_mesh[0]}
    descriptors = {key: np.stack([d[p] for d in per_mesh]) for key, p in keys.items()}
    collection = Collection(names=[Path(e.path).name for e in entries], labels=[e.label for e in entries],
                            descriptors=descriptors, order=np.arange(len(entries)))
    return run_analysis(collection, K=100, T=32, hks_c="4pi2", seed=0, n_random=N_RANDOM)["retrieval"]


def _reproduce(dataset_dir: Path, out: Path, env: dict, name: str):
    result = CliRunner().invoke(
        cli, ["reproduce", str(dataset_dir), "--out", str(out), "--dataset", name, "--n-random", str(N_RANDOM),
              "--quiet"], env=env, catch_exceptions=False,
    )
    assert result.exit_code == 0, result.output
    return json.loads((out / "results.json").read_text())


def _assert_retrieval_equal(measured: dict, expected: dict) -> None:
    assert set(measured) == set(expected)
    for method, scores in expected.items():
        for metric, value in scores.items():
            assert measured[method][metric] == pytest.approx(value, abs=1e-12), (method, metric)


def test_embedded_reproduce_equals_in_memory_and_computes_nothing_twice(shrec_subset, in_memory_retrieval, tmp_path):
    env = {"DATABASE_URL": f"sqlite:///{tmp_path / 'scalescope.db'}", "CELERY_BROKER_URL": "",
           "SCALESCOPE_WORKERS": "2"}
    first = _reproduce(shrec_subset, tmp_path / "r1", env, "subset")
    config = first["config"]
    assert (config["K"], config["T"], config["hks_c"]) == (100, 32, "4pi2")
    assert (config["database"], config["broker"], config["dataset"]) == ("sqlite", "local", "subset")
    assert (config["n_shapes"], config["n_classes"]) == (N_CLASSES * PER_CLASS, N_CLASSES)
    assert sum(config["solver"].values()) == N_CLASSES * PER_CLASS and config["versions"]["numpy"]
    assert set(first["retrieval"]) >= {"HKS", "WKS", "HKS+WKS"}
    assert all(set(v) >= {"mAP", "P@5", "Top-1"} for v in first["retrieval"].values())
    _assert_retrieval_equal(first["retrieval"], in_memory_retrieval)
    assert first["timings"]["meshes_computed"] == N_CLASSES * PER_CLASS
    report = (tmp_path / "r1" / "report.md").read_text()
    assert "subset" in report and list((tmp_path / "r1" / "figures").glob("*.png"))
    page = (tmp_path / "r1" / "report.html").read_text()  # the same report, figures embedded, opens offline
    assert page.count("data:image/png;base64,") == len(list((tmp_path / "r1" / "figures").glob("*.png")))

    second = _reproduce(shrec_subset, tmp_path / "r2", env, "subset")
    assert second["timings"]["meshes_computed"] == 0
    _assert_retrieval_equal(second["retrieval"], first["retrieval"])

    from sqlalchemy import create_engine, text

    engine = create_engine(env["DATABASE_URL"])
    with engine.connect() as conn:
        assert conn.execute(text("SELECT count(*) FROM meshes")).scalar() == N_CLASSES * PER_CLASS
        assert conn.execute(text("SELECT count(*) FROM spectra")).scalar() == N_CLASSES * PER_CLASS
    engine.dispose()


@pytest.mark.services
def test_reproduce_on_postgres_and_celery_equals_in_memory(shrec_subset, in_memory_retrieval, celery_env,
                                                            start_worker, tmp_path):
    start_worker(concurrency=2)
    env = {key: celery_env.env[key] for key in ("DATABASE_URL", "CELERY_BROKER_URL", "SCALESCOPE_CELERY_QUEUE",
                                                "SCALESCOPE_TASK_TIME_LIMIT")}
    name = unique_name("shrec")
    results = _reproduce(shrec_subset, tmp_path / "out", env, name)
    assert (results["config"]["database"], results["config"]["broker"]) == ("postgresql", "celery")
    _assert_retrieval_equal(results["retrieval"], in_memory_retrieval)

    # ingest again: every file is a duplicate of a stored mesh
    again = CliRunner().invoke(cli, ["ingest", str(shrec_subset), "--dataset", name], env=env, catch_exceptions=False)
    assert again.exit_code == 0 and f"0 mesh(es) added, {N_CLASSES * PER_CLASS} already stored" in again.output


def test_analyze_refuses_while_meshes_are_queued_unless_use_finished(shrec_subset, tmp_path):
    from service.config import Settings
    from service.errors import AnalysisError
    from service.storage import repository as repo
    from service.storage.db import session_scope
    from workers.tasks import compute_mesh_job

    url = f"sqlite:///{tmp_path / 'q.db'}"
    env = {"DATABASE_URL": url, "CELERY_BROKER_URL": ""}
    runner = CliRunner()
    assert runner.invoke(cli, ["ingest", str(shrec_subset), "--dataset", "q"], env=env).exit_code == 0
    with pytest.raises(AnalysisError, match="queued or computing"):
        runner.invoke(cli, ["analyze", "q"], env=env, catch_exceptions=False)

    settings = Settings(database_url=url)
    with session_scope(settings) as session:  # finish 3 meshes of each class, leave the rest queued
        meshes, _ = repo.list_meshes(session, dataset_id=repo.require_dataset(session, "q").id, limit=None)
        chosen = [ids for label in sorted({m.label for m in meshes})
                  for ids in [m.id for m in meshes if m.label == label][:3]]
    for mesh_id in chosen:
        assert compute_mesh_job(mesh_id, settings=settings) == "done"
    result = runner.invoke(cli, ["analyze", "q", "--use-finished", "--n-random", "3", "--out", str(tmp_path / "o")],
                           env=env, catch_exceptions=False)
    assert result.exit_code == 0, result.output
    results = json.loads((tmp_path / "o" / "results.json").read_text())
    assert results["config"]["n_shapes"] == 3 * N_CLASSES
    with session_scope(settings) as session:
        done = repo.list_analyses(session, status="done")[-1]
        assert (done.stage, done.progress, done.results["config"]["n_shapes"]) == ("done", 1.0, 3 * N_CLASSES)
        written = [p.name for p in (tmp_path / "o" / "figures").iterdir()]
        written += [f"tables/{p.name}" for p in (tmp_path / "o" / "tables").iterdir()]
        assert repo.figure_names(session, done.id) == sorted(written)  # every stored report file, as exported
        refused = repo.list_analyses(session, status="failed")
        assert len(refused) == 1 and "queued or computing" in refused[0].error


def test_reproduce_fails_only_when_nothing_can_be_analysed(tmp_path):
    """A folder of point clouds on the paper's path: every mesh is refused (mesh_point_cloud, with its remedy) and
    the analysis has nothing to run on, so reproduce fails, naming both."""
    from click.testing import CliRunner

    from bench.defectgen import apply_defect, write_mesh
    from bench.meshgen import icosphere
    from cli import cli

    V, F = icosphere(3)
    rng = np.random.default_rng(0)
    (tmp_path / "d").mkdir()
    rows = ["file,class"]
    for i in range(4):
        P, G = apply_defect(V * (1.0 + 0.1 * i), F, "point_cloud", rng)
        write_mesh(tmp_path / "d" / f"c{i}.xyz", P, G, "xyz")
        rows.append(f"c{i}.xyz,{'ab'[i % 2]}")
    (tmp_path / "d" / "labels.csv").write_text("\n".join(rows) + "\n")
    env = {"DATABASE_URL": f"sqlite:///{tmp_path / 'r.db'}", "CELERY_BROKER_URL": "", "SCALESCOPE_WORKERS": "1"}
    result = CliRunner().invoke(cli, ["reproduce", str(tmp_path / "d"), "--out", str(tmp_path / "out"), "--quiet",
                                      "--n-random", "2", "--n-boot", "0"], env=env)
    assert result.exit_code != 0
    assert "4 mesh(es) refused [mesh_point_cloud]" in result.output and "--laplacian robust" in result.output
    assert "no finished shape" in str(result.exception) + result.output
    assert not (tmp_path / "out" / "results.json").exists()

