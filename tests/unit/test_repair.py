"""Mesh repair (service.repair): the policy's strict parsing, a clean mesh back as the very same arrays, every
exactly-restorable defect back to the clean mesh (and its HKS/WKS), every defect kind in every mode computed or
refused with a remedy, never an internal error."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bench.defectgen import DEFECT_FORMATS, DEFECT_KINDS, RESTORABLE, apply_defect, write_mesh
from bench.meshgen import icosphere, torus
from service import errors
from service.repair import DEFAULT_REPAIR, REPAIR_STEPS, RepairPolicy, repair_mesh_arrays
from tests.helpers import shared_dataset

MODES = {"default": {}, "repair": {"repair": True}, "repair+robust": {"repair": True, "laplacian": "robust"},
         "robust": {"laplacian": "robust"}}
REMEDIES = ("--repair", "--laplacian robust", "--K", "triangulate", "simplify", "remove those points",
            "min_component_share", "check the file")


def test_policy_round_trips_and_refuses_bad_input():
    policy = RepairPolicy(weld_tolerance=1e-4, min_component_share=0.0, split_non_manifold=False)
    assert RepairPolicy.from_dict(policy.to_dict()) == policy
    assert RepairPolicy.from_dict({}) == DEFAULT_REPAIR
    assert json.loads(json.dumps(DEFAULT_REPAIR.to_dict())) == {
        "weld_tolerance": 1e-6, "min_component_share": 0.01, "split_non_manifold": True}
    for bad in ({"weld": 1}, {"weld_tolerance": -1}, {"weld_tolerance": float("nan")}, {"weld_tolerance": 0.5},
                {"min_component_share": 1.0}, {"min_component_share": "0.1"}, {"split_non_manifold": "yes"},
                {"weld_tolerance": True}, [1, 2], None):
        with pytest.raises(errors.RepairPolicyError) as info:
            RepairPolicy.from_dict(bad)
        assert info.value.code == "repair_invalid" and info.value.http_status == 422


@pytest.mark.parametrize("mesh", [icosphere(3), torus(20, 10)])
def test_a_clean_mesh_comes_back_as_the_same_arrays(mesh):
    V, F = mesh
    V2, F2, log = repair_mesh_arrays(V, F)
    assert V2 is V and F2 is F
    assert [s["step"] for s in log["steps"]] == list(REPAIR_STEPS)
    assert all(s["changed"] == 0 for s in log["steps"])
    assert log["n_vertices"] == [len(V)] * 2 and log["n_faces"] == [len(F)] * 2
    diagonal = np.linalg.norm(V.max(axis=0) - V.min(axis=0))
    assert log["policy"] == DEFAULT_REPAIR.to_dict() and log["tolerance"] == pytest.approx(1e-6 * diagonal)
    json.dumps(log)


@pytest.mark.parametrize("kind", RESTORABLE)
@pytest.mark.parametrize("seed", range(5))
def test_restorable_defects_give_back_the_clean_mesh(kind, seed):
    V, F = icosphere(3)
    V2, F2, log = repair_mesh_arrays(*apply_defect(V, F, kind, np.random.default_rng(seed)))
    if kind == "soup":  # welded in first-use order: the same mesh up to a permutation of its vertices
        order = np.unique(F.ravel(), return_index=True)[1]
        first_use = F.ravel()[np.sort(order)]
        assert np.array_equal(V2, V[first_use])
        inverse = np.empty(len(V), int)
        inverse[first_use] = np.arange(len(V))
        assert np.array_equal(F2, inverse[F])
    else:
        assert np.array_equal(V2, V) and np.array_equal(F2, F)
    assert sum(s["changed"] for s in log["steps"]) > 0


def test_steps_log_what_they_changed():
    V, F = icosphere(2)
    steps = lambda kind: {s["step"]: s["changed"] for s in  # noqa: E731
                          repair_mesh_arrays(*apply_defect(V, F, kind, np.random.default_rng(1)))[2]["steps"]}
    assert steps("crack")["weld_exact"] == 1
    assert steps("soup")["weld_exact"] == 3 * len(F) - len(V)
    assert steps("zero_area_sliver")["drop_zero_area_faces"] == 1
    assert steps("duplicated_face")["drop_duplicate_faces"] == 1
    fin = steps("fin")
    assert fin["split_non_manifold_edges"] == 2 and fin["drop_small_components"] == 1
    assert fin["drop_unreferenced_vertices"] == 3
    assert steps("debris")["drop_small_components"] == 1
    assert steps("unreferenced_vertex")["drop_unreferenced_vertices"] == 1


def test_tolerance_welding_and_the_policy_switches():
    V, F = icosphere(2)
    V2, F2 = apply_defect(V, F, "crack", np.random.default_rng(3))
    V2 = V2.copy()
    V2[-1] += 1e-9  # the split copy moved off its twin: exact welding misses it, tolerance welding does not
    steps = {s["step"]: s["changed"] for s in repair_mesh_arrays(V2, F2)[2]["steps"]}
    assert (steps["weld_exact"], steps["weld_tolerance"]) == (0, 1)
    assert repair_mesh_arrays(V2, F2, RepairPolicy(weld_tolerance=0.0))[0].shape[0] == len(V2)
    Vd, Fd = apply_defect(V, F, "debris", np.random.default_rng(3))
    assert len(repair_mesh_arrays(Vd, Fd, RepairPolicy(min_component_share=0.0))[1]) == len(Fd)  # keep all
    Vf, Ff = apply_defect(V, F, "fin", np.random.default_rng(3))
    kept = repair_mesh_arrays(Vf, Ff, RepairPolicy(split_non_manifold=False))
    assert len(kept[1]) == len(Ff)  # the fin stays attached when splitting is off


def test_bowtie_is_split_and_bad_input_is_a_mesh_error():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]], float)
    V2, F2, log = repair_mesh_arrays(V, np.array([[0, 1, 2], [0, 3, 4]]), RepairPolicy(min_component_share=0))
    assert len(V2) == 6 and np.array_equal(V2[5], V2[0]) and F2.tolist() == [[0, 1, 2], [5, 3, 4]]
    with pytest.raises(errors.MeshParseError):
        repair_mesh_arrays(V, np.array([[0, 1, 9]]))
    with pytest.raises(errors.RepairEmptiedMeshError, match="dropped all"):
        from service.mesh import prepare_mesh

        prepare_mesh(V, np.array([[0, 0, 1], [1, 2, 2]]), repair=True)


def test_load_mesh_repair_routes_to_the_policy(tmp_path):
    from service.mesh import load_mesh

    V, F = icosphere(2)
    V2, F2 = apply_defect(V, F, "fin", np.random.default_rng(0))
    path = write_mesh(tmp_path / "fin.off", V2, F2)
    repaired = load_mesh(path, repair=True)
    assert np.array_equal(repaired.vertices, V) and np.array_equal(repaired.faces, F)
    policy = RepairPolicy(split_non_manifold=False)
    assert load_mesh(path, repair=policy).n_faces == len(F2)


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
