"""The storage and analysis side of mesh quality (issue 24): results["quality"] (service/analysis/quality.py), the
repository's compute options, quality summary and flag filter, and the use cases' repair documents."""

from __future__ import annotations

import numpy as np
import pytest

from service.analysis.quality import quality_section, retrieval_split


def test_retrieval_split_means_and_a_bootstrap_interval_around_the_difference():
    rng = np.random.default_rng(0)
    codes = np.repeat(np.arange(4), 10)
    flagged = np.zeros(40, dtype=bool)
    flagged[::4] = True
    ap = np.where(flagged, 0.3, 0.7) + rng.normal(0, 0.05, 40)
    ap[1] = np.nan  # an unscored query belongs to neither group
    out = retrieval_split(ap, flagged, codes, seed=3, n_boot=200)
    assert out["flagged"] == {"mAP": pytest.approx(np.nanmean(ap[flagged])), "n": 10}
    assert out["clean"] == {"mAP": pytest.approx(np.nanmean(ap[~flagged])), "n": 29}
    diff = out["difference"]
    assert diff["estimate"] == pytest.approx(out["flagged"]["mAP"] - out["clean"]["mAP"])
    assert diff["lo"] < diff["estimate"] < diff["hi"] < 0  # clearly worse, and the interval says so
    assert retrieval_split(ap, flagged, codes, seed=3, n_boot=200) == out  # seeded
    assert retrieval_split(ap, flagged, codes, seed=4, n_boot=200)["difference"]["lo"] != diff["lo"]


def test_retrieval_split_without_flagged_shapes_or_bootstrap_has_no_interval():
    codes = np.repeat(np.arange(2), 5)
    none = retrieval_split(np.linspace(0, 1, 10), np.zeros(10, dtype=bool), codes, seed=0, n_boot=100)
    assert none["flagged"] == {"mAP": None, "n": 0}
    assert none["difference"] == {"estimate": None, "lo": None, "hi": None}
    flagged = np.arange(10) < 3
    no_boot = retrieval_split(np.linspace(0, 1, 10), flagged, codes, seed=0, n_boot=0)
    assert no_boot["difference"]["estimate"] is not None and no_boot["difference"]["lo"] is None


def test_quality_section_keys_counts_and_listed_shapes():
    names = ["a", "b", "c", "d"]
    quality = [{"flags": ["boundary", "soup"]}, {"flags": []}, None, {"flags": ["boundary"]}]
    logs = [{"steps": [{"step": "weld_exact", "changed": 3}]}, None, None, None]
    doc = quality_section(names, quality, logs, ["cotan"] * 4, primary="WKS", ap=np.array([0.1, 0.9, 0.8, 0.2]),
                          codes=np.array([0, 0, 1, 1]), seed=0, n_boot=50)
    assert set(doc) == {"n_shapes", "n_flagged", "counts", "shapes", "repaired", "laplacian", "retrieval"}
    assert (doc["n_shapes"], doc["n_flagged"]) == (4, 2)
    assert doc["counts"] == {"boundary": 2, "soup": 1}
    assert doc["shapes"] == {"a": ["boundary", "soup"], "d": ["boundary"]}
    assert doc["repaired"] == {"a": logs[0]} and doc["laplacian"] == {"cotan": 4, "robust": 0}
    assert doc["retrieval"]["descriptor"] == "WKS"
    assert doc["retrieval"]["flagged"] == {"mAP": pytest.approx(0.15), "n": 2}
    assert set(doc["retrieval"]["difference"]) == {"estimate", "lo", "hi"}


@pytest.fixture()
def sqlite_settings(tmp_path):
    from service.config import Settings
    from service.storage.db import ensure_schema

    settings = Settings(database_url=f"sqlite:///{tmp_path / 'q.db'}", broker_url="")
    ensure_schema(settings)
    return settings


def _spectrum(n: int = 5, k: int = 3):
    from service.spectrum import Spectrum

    return Spectrum(np.arange(1.0, k + 1), np.ones((n, k)), np.ones(n), "dense", 0.0)


def test_compute_options_requeue_and_drop_the_old_geometry_only_when_the_policy_changes(sqlite_settings):
    from service.descriptors import DescriptorParams
    from service.storage import repository as repo
    from service.storage.db import session_scope

    with session_scope(sqlite_settings) as session:
        ds = repo.get_or_create_dataset(session, "q")
        mesh = repo.add_mesh(session, ds, b"OFF\n", name="m.off", fmt="off", quality={"flags": ["soup"]})
        repo.save_spectrum(session, mesh.id, _spectrum(), k_max=3)
        repo.save_spectrum(session, mesh.id, _spectrum(), k_max=3, laplacian="robust")
        repo.save_descriptors(session, mesh.id, {DescriptorParams("HKS", 3, 2): np.ones(4)})
        repo.set_mesh_status(session, mesh.id, "done")
        mesh_id = mesh.id
    with session_scope(sqlite_settings) as session:
        assert repo.has_spectrum(session, mesh_id, 3) and repo.has_spectrum(session, mesh_id, 3, "robust")
        assert repo.set_compute_options(session, [mesh_id]) == []
        assert repo.set_compute_options(session, [mesh_id], repair=None, laplacian="cotan") == []  # as stored
        assert repo.set_compute_options(session, [mesh_id], laplacian="robust") == [mesh_id]
    with session_scope(sqlite_settings) as session:
        row = repo.require_mesh(session, mesh_id)
        assert (row.status, row.laplacian) == ("queued", "robust")
        assert repo.spectrum_count(session, mesh_id) == 2 and repo.descriptor_keys(session, mesh_id)
        assert repo.set_compute_options(session, [mesh_id], repair={"weld_tolerance": 1e-6}) == [mesh_id]
    with session_scope(sqlite_settings) as session:
        row = repo.require_mesh(session, mesh_id)
        assert row.repair == {"weld_tolerance": 1e-6} and row.laplacian == "robust"
        assert repo.spectrum_count(session, mesh_id) == 0 and not repo.descriptor_keys(session, mesh_id)
        assert row.quality == {"flags": ["soup"]}  # the file's measurement does not depend on the options


def test_quality_summary_failures_and_the_flag_filter(sqlite_settings):
    from service.storage import repository as repo
    from service.storage.db import session_scope

    with session_scope(sqlite_settings) as session:
        ds = repo.get_or_create_dataset(session, "s")
        a = repo.add_mesh(session, ds, b"a", name="a.off", fmt="off", quality={"flags": ["boundary", "soup"]},
                          repair={"weld_tolerance": 1e-6})
        b = repo.add_mesh(session, ds, b"b", name="b.off", fmt="off", quality={"flags": ["boundary"]},
                          laplacian="robust")
        repo.add_mesh(session, ds, b"c", name="c.off", fmt="off", quality={"flags": [], "components": 1})
        repo.add_mesh(session, ds, b"d", name="d.off", fmt="off")  # not parseable: no quality
        repo.set_mesh_repair_log(session, a.id, {"steps": [{"step": "weld_exact", "changed": 2}]})
        repo.set_mesh_status(session, b.id, "failed", error="b.off: a point cloud; use --laplacian robust",
                             error_code="mesh_point_cloud")
        dataset_id = ds.id
    with session_scope(sqlite_settings) as session:
        summary = repo.quality_summary(session, dataset_id)
        assert summary == {"n_meshes": 4, "n_measured": 3, "n_flagged": 2, "counts": {"boundary": 2, "soup": 1},
                           "repair_requested": 1, "repaired": 1, "laplacian": {"cotan": 3, "robust": 1},
                           "failed": {"mesh_point_cloud": 1}}
        assert repo.failures_by_code(session, [dataset_id]) == {
            "mesh_point_cloud": (1, "b.off: a point cloud; use --laplacian robust")}
        page, total = repo.list_meshes(session, dataset_id=dataset_id, flag="boundary")
        assert total == 2 and [m.name for m in page] == ["a.off", "b.off"]
        assert [m.name for m in repo.list_meshes_after(session, dataset_id, flag="soup")] == ["a.off"]
        assert repo.list_meshes(session, dataset_id=dataset_id, flag="components")[1] == 0  # a key, not a flag


def test_repair_documents_from_every_shell_spelling():
    from service.errors import ScaleScopeError
    from service.repair import DEFAULT_REPAIR
    from service.usecases import check_laplacian, laplacian_keys, repair_document

    assert repair_document(None) is None and repair_document(False) is None
    assert repair_document(True) == DEFAULT_REPAIR.to_dict()
    assert repair_document({"weld_tolerance": 1e-4})["weld_tolerance"] == 1e-4  # the rest: the default policy
    assert repair_document(True, min_component_share=0.0)["min_component_share"] == 0.0
    for bad in ({"weld_tolerance": -1.0}, {"no_such_step": 1}, "yes"):
        with pytest.raises(ScaleScopeError):
            repair_document(bad)
    with pytest.raises(ScaleScopeError, match="--repair"):
        repair_document(None, weld_tolerance=1e-3)
    with pytest.raises(ScaleScopeError, match="--laplacian robust"):
        check_laplacian("graph")
    assert laplacian_keys(["HKS/K100/T32/c=4pi2"], "robust") == ["HKS/K100/T32/c=4pi2/L=robust"]
    assert laplacian_keys(["HKS/K100/T32/c=4pi2"], "cotan") == ["HKS/K100/T32/c=4pi2"]
