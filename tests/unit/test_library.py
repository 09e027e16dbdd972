"""``import scalescope``: the library face (numpy in, numpy out) over the core, and the packaging that installs it
as the only top-level name.

Every computation is compared with the core function it fronts (one code path: equal arrays, not close ones);
``audit`` with the suite the server's analysis job runs. The audit's rendered report is in
tests/integration/test_library_report.py, the wheel actually built and installed in tests/system/test_wheel.py.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

import scalescope as ss
from service.errors import AnalysisError

REPO = Path(__file__).resolve().parents[2]
HEAVY = ("flask", "celery", "sqlalchemy", "kombu", "psycopg", "werkzeug", "redis", "matplotlib")


def _fresh(code: str, *args: str, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args, "-c", code], capture_output=True, text=True, timeout=120,
                          **kwargs)


def test_import_loads_no_web_queue_or_database_module():
    code = ("import sys, scalescope as ss\n"
            "first = sorted(m for m in sys.modules if m.split('.')[0] in {h!r})\n"
            "ss.hks, ss.wks, ss.spectrum, ss.audit, ss.Client  # the public names resolve...\n"
            "later = sorted(m for m in sys.modules if m.split('.')[0] in {h!r})\n"
            "print(first, later)").replace("{h!r}", repr(set(HEAVY)))
    done = _fresh(code, cwd="/")
    assert done.returncode == 0, done.stderr
    first, later = done.stdout.strip().split("] [")
    assert first == "[", first  # nothing heavy on import
    assert later.strip("[]") == "", later  # ... nor when the numerics, audit and client are reached


def test_public_names_are_documented():
    for name in ss.__all__:
        value = getattr(ss, name)
        assert value.__doc__ and len(value.__doc__) > 30, name
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        ss.nope  # noqa: B018
    assert set(ss.__all__) <= set(dir(ss))


@pytest.fixture(scope="module")
def sphere():
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=3)
    rng = np.random.default_rng(3)
    V = mesh.vertices * (1.0, 1.3, 0.8) + rng.normal(scale=1e-3, size=mesh.vertices.shape)
    return V, np.asarray(mesh.faces, dtype=np.int64)


def test_spectrum_and_descriptors_are_the_core_functions(sphere, tmp_path):
    from service import descriptors as core
    from service.mesh import Mesh
    from service.spectrum import compute_spectrum

    V, F = sphere
    path = tmp_path / "s.off"
    import trimesh

    trimesh.Trimesh(V, F, process=False).export(path)
    V2, F2 = ss.load_mesh(path)
    assert V2.shape == (642, 3) and F2.shape == (1280, 3) and F2.dtype == np.int64
    sp = ss.spectrum(V, F, k=30)
    evals, evecs, mass = sp  # unpacks
    ref = compute_spectrum(Mesh(V, F), 30)
    np.testing.assert_array_equal(evals, ref.eigenvalues)
    np.testing.assert_array_equal(evecs, ref.eigenvectors)
    assert evals.shape == (30,) and evecs.shape == (642, 30) and mass.shape == (642,)
    np.testing.assert_array_equal(ss.hks(evals, evecs, T=16), core.hks(evals, evecs, 16, "4pi2"))
    np.testing.assert_array_equal(ss.wks(evals, evecs, T=16, sigma="pyfm"), core.wks(evals, evecs, 16, "pyfm"))
    np.testing.assert_array_equal(ss.sihks(evals, evecs, mass=mass),
                                  core.sihks(evals, evecs, 16, zero_mode=core.zero_mode(ref)))
    np.testing.assert_array_equal(ss.shapedna(evals, mass), core.shapedna(evals, core.surface_area(ref)))
    for kind, T in (("HKS", 8), ("WKS", 12), ("SIHKS", None), ("ShapeDNA", None)):
        got = ss.global_descriptor(sp, kind, T=T)
        want = core.global_descriptor(ref, core.DescriptorParams(kind, 30, T or core.stored_T(kind, 30)))
        np.testing.assert_array_equal(got, want)
    assert ss.global_descriptor(sp, "WKS", T=12).shape == (24,)
    np.testing.assert_array_equal(ss.pool(ss.hks(evals, evecs, T=8)), ss.global_descriptor(sp, "HKS", T=8))


def test_bad_input_is_a_clear_error(sphere, tmp_path):
    from service.errors import MeshError

    V, F = sphere
    with pytest.raises(ValueError, match="area"):
        ss.shapedna(np.ones(3))
    with pytest.raises(ValueError, match="mass"):
        ss.sihks(np.ones(3), np.ones((4, 3)))
    with pytest.raises(ValueError, match="kind"):
        ss.global_descriptor(ss.spectrum(V, F, k=10), "XKS")
    bad = tmp_path / "bad.off"
    bad.write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n")
    with pytest.raises(MeshError):
        ss.load_mesh(bad)


def _arrays(seed: int = 0, classes: int = 4, per_class: int = 6):
    """Pooled-looking (N, 2T) matrices whose class signal sits in a few scales (T = 8) and an own (N, 10) one."""
    rng = np.random.default_rng(seed)
    labels = np.repeat([f"c{i}" for i in range(classes)], per_class)
    centres = rng.normal(size=(classes, 16))
    codes = np.repeat(np.arange(classes), per_class)
    X = np.abs(centres[codes] + 0.6 * rng.normal(size=(codes.size, 16)))
    Y = np.abs(centres[codes, :10] + rng.normal(size=(codes.size, 10)))
    return X, Y, labels


def test_audit_is_the_servers_suite():
    from service.analysis import Collection, descriptor_key, run_analysis

    X, Y, labels = _arrays()
    result = ss.audit({"HKS": X, "WKS": X[:, ::-1], "mine": Y}, labels, n_boot=50, n_shapley=10, n_random=5)
    doc = result.to_dict()
    assert doc["config"]["T"] == 8 and doc["config"]["n_shapes"] == 24 and doc["config"]["n_classes"] == 4
    collection = Collection([f"shape{i:04d}" for i in range(24)], labels,
                            {descriptor_key("HKS", 100, 8): X, descriptor_key("WKS", 100, 8): X[:, ::-1], "mine": Y})
    ref = run_analysis(collection, K=100, T=8, n_boot=50, n_shapley=10, n_random=5,
                       descriptors=["HKS", "WKS", "mine"])
    assert set(doc) == set(ref) | {"config"}
    for key in ("retrieval", "saliency", "confidence", "claims"):
        assert json.dumps(doc[key], sort_keys=True) == json.dumps(ref[key], sort_keys=True), key
    assert "HKS+WKS" in result.mAP and set(result.mAP) >= {"HKS", "WKS", "mine"}
    assert result.claims and all({"id", "verdict"} <= set(c) for c in result.claims)
    doc["retrieval"].clear()  # to_dict is a copy
    assert result.doc["retrieval"]
    assert result.per_query["retrieval/mine/AP"].shape == (24,)


def test_audit_scales_and_primary():
    X, Y, labels = _arrays(1)
    scales = np.repeat(np.arange(5), 2)  # (10,) column -> scale
    seen = []
    result = ss.audit({"mine": Y, "other": X}, labels, scales={"mine": scales}, primary="mine", n_boot=0,
                      n_shapley=0, n_random=3, progress=lambda stage, fraction: seen.append((stage, fraction)))
    assert len(result.doc["saliency"]["mine"]) == 5  # one Delta mAP per scale of the map
    assert result.claims == [] or all(c["verdict"] == "NOT EVALUATED" for c in result.claims)
    assert seen and all(0.0 <= f <= 1.0 for _, f in seen)
    assert result.doc["config"]["descriptors"] == ["mine", "other"]


@pytest.mark.parametrize("bad, match", [
    (lambda X, Y: ({"HKS": X[:, :15]}, {}), "pooled"),
    (lambda X, Y: ({"HKS": X, "WKS": X[:, :12]}, {}), "share T"),
    (lambda X, Y: ({"mine": Y}, {"other": np.arange(10)}), "not among"),
    (lambda X, Y: ({"mine": Y}, {"mine": np.arange(9)}), "one entry per column"),
    (lambda X, Y: ({"mine": Y[0]}, {}), "2-D"),
    (lambda X, Y: ({}, {}), "non-empty"),
    (lambda X, Y: ({"mine": Y[:5]}, {}), r"\(24, D\)"),
])
def test_audit_refuses_bad_input_clearly(bad, match):
    X, Y, labels = _arrays()
    descriptors, scales = bad(X, Y)
    with pytest.raises(AnalysisError, match=match):
        ss.audit(descriptors, labels, scales=scales or None, n_boot=0, n_shapley=0, n_random=2)


# ---------------------------------------------------------------- packaging: one top-level name


def test_every_core_package_is_in_the_wheel_mapping():
    tool = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    mapped = tool["package-dir"]
    listed = set(tool["packages"])
    for prefix, folder in mapped.items():
        for init in sorted((REPO / folder).rglob("__init__.py")):
            sub = init.parent.relative_to(REPO / folder).parts
            assert ".".join((prefix, *sub)) in listed, f"{init.parent} is not listed in [tool.setuptools] packages"
    assert {f"scalescope._core.{n}" for n in ("service", "api", "cli", "workers", "migrations")} <= set(mapped)
