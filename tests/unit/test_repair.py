"""Mesh repair (service.repair): the policy's strict parsing, a clean mesh back as the very same arrays, every
exactly-restorable defect back to the clean mesh. Repair through the whole mesh computation (every defect kind in
every mode, SHREC'11 meshes) is in tests/integration/test_repair_pipeline.py."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bench.defectgen import RESTORABLE, apply_defect, write_mesh
from bench.meshgen import icosphere, torus
from service import errors
from service.repair import DEFAULT_REPAIR, REPAIR_STEPS, RepairPolicy, repair_mesh_arrays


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


