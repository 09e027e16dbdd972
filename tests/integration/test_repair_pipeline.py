"""Repair through the whole mesh computation (compute_mesh: load, repair, spectrum, descriptors) on every defect kind,
stacked defects and SHREC'11 meshes: each ends in a result or a refusal naming its remedy, never an internal error;
restorable defects give back the clean mesh's descriptors."""

from __future__ import annotations

import numpy as np
import pytest

from bench.defectgen import DEFECT_FORMATS, DEFECT_KINDS, RESTORABLE, apply_defect, write_mesh
from bench.meshgen import icosphere, torus
from service import errors
from tests.helpers import shared_dataset

MODES = {"default": {}, "repair": {"repair": True}, "repair+robust": {"repair": True, "laplacian": "robust"},
         "robust": {"laplacian": "robust"}}
REMEDIES = ("--repair", "--laplacian robust", "--K", "triangulate", "simplify", "remove those points",
            "min_component_share", "check the file")


def _assert_computed_or_refused(data, fmt, mode, **extra):
    """compute_mesh either succeeds with finite descriptors or raises a MeshError that names a remedy."""
    from service.pipeline import compute_mesh

    try:
        k_max = extra.pop("k_max", 50)
        result = compute_mesh(data, fmt, k_max=k_max, hks_c="4pi2", grid=[(k_max, 16)], **MODES[mode])
    except errors.MeshError as exc:
        assert any(remedy in exc.detail for remedy in REMEDIES), (exc.code, exc.detail)
        return exc.code
    assert all(np.all(np.isfinite(v)) for v in result.descriptors.values())
    assert (result.repair_log is None) == ("repair" not in MODES[mode])
    return "computed"


@pytest.mark.parametrize("mode", list(MODES))
def test_no_defect_kind_ends_in_anything_but_a_result_or_a_remedy(tmp_path, mode):
    outcomes = {}
    for seed, (V, F) in enumerate([icosphere(3), torus(24, 12)]):
        for kind in DEFECT_KINDS:
            V2, F2 = apply_defect(V, F, kind, np.random.default_rng(100 * seed + DEFECT_KINDS.index(kind)))
            path = write_mesh(tmp_path / f"{kind}.{DEFECT_FORMATS[kind]}", V2, F2)
            outcomes[seed, kind] = _assert_computed_or_refused(path.read_bytes(), DEFECT_FORMATS[kind], mode)
    if "repair" in mode:  # repair computes every kind but the point cloud, which needs the robust Laplacian
        expected = {k: "computed" for k in DEFECT_KINDS}
        if "robust" not in mode:
            expected["point_cloud"] = "mesh_point_cloud"
        assert {k: v for (_, k), v in outcomes.items()} == expected


@pytest.mark.shared
def test_repair_restores_hks_and_wks_of_shrec_meshes(tmp_path):
    from service.pipeline import compute_mesh

    paths = sorted((shared_dataset("shrec11-simplified") / "meshes").glob("*.obj"))[::150]
    for i, path in enumerate(paths):
        clean = compute_mesh(path.read_bytes(), "obj", k_max=150, hks_c="4pi2", families=False)
        V, F = clean.mesh.vertices, clean.mesh.faces
        for kind in RESTORABLE:
            V2, F2 = apply_defect(V, F, kind, np.random.default_rng(i))
            data = write_mesh(tmp_path / f"d.{DEFECT_FORMATS[kind]}", V2, F2).read_bytes()
            fixed = compute_mesh(data, DEFECT_FORMATS[kind], k_max=150, hks_c="4pi2", repair=True, families=False)
            assert "flags" in fixed.quality and fixed.quality["flags"] and fixed.repair_log is not None
            for params, vector in clean.descriptors.items():
                # bit-identical but for the soup (its vertices permuted: rounding of the eigensolve only)
                np.testing.assert_allclose(fixed.descriptors[params], vector, rtol=0, atol=1e-8, err_msg=kind)


@pytest.mark.shared
def test_seeded_defects_over_many_shrec_meshes_never_fail_internally(tmp_path):
    paths = sorted((shared_dataset("shrec11-simplified") / "meshes").glob("*.obj"))[::40]
    rng = np.random.default_rng(24)
    from service.mesh import read_mesh_file

    for path in paths:
        V, F, _ = read_mesh_file(path)
        kind = DEFECT_KINDS[int(rng.integers(len(DEFECT_KINDS)))]
        V2, F2 = apply_defect(V, F, kind, rng)
        data = write_mesh(tmp_path / f"m.{DEFECT_FORMATS[kind]}", V2, F2).read_bytes()
        for mode in ("default", "repair+robust"):
            _assert_computed_or_refused(data, DEFECT_FORMATS[kind], mode)


def test_stacked_defects_on_small_meshes_never_fail_internally(tmp_path):
    """A careless user's file: one to three defects on top of each other (a seeded fuzz), in every mode."""
    from bench.meshgen import grid

    rng = np.random.default_rng(7)
    bases = [icosphere(2), torus(16, 8), grid(12, 12)]
    single = [k for k in DEFECT_KINDS if k != "point_cloud"]
    outcomes = set()
    for it in range(24):
        V, F = bases[it % 3]
        kinds = list(rng.choice(single, size=int(rng.integers(1, 4)))) + (["point_cloud"] if it % 8 == 7 else [])
        for kind in kinds:
            V, F = apply_defect(V, F, kind, rng)
        fmt = "xyz" if not len(F) else ("off", "ply", "obj")[it % 3]
        data = write_mesh(tmp_path / f"m.{fmt}", V, F).read_bytes()
        for mode in MODES:
            outcomes.add(_assert_computed_or_refused(data, fmt, mode, k_max=20))
    assert "computed" in outcomes and len(outcomes) > 2  # both paths were exercised

