"""Mesh quality (service.quality): every defect kind of bench/defectgen raises its flag, clean meshes none, the
counts are exact on hand-built meshes, and the record is JSON-ready."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bench.defectgen import DEFECT_KINDS, apply_defect, write_mesh
from bench.meshgen import grid, icosphere, two_spheres
from service import errors
from service.quality import QUALITY_FLAGS, measure_quality

# the flags each kind must raise (others may come with it: a fin's edge also has a boundary)
EXPECTED = {
    "debris": {"components"}, "soup": {"soup", "coincident_vertices"}, "point_cloud": {"point_cloud"},
    "zero_area_sliver": {"zero_area_faces"}, "unreferenced_vertex": {"unreferenced_vertices"},
    "crack": {"coincident_vertices", "boundary"}, "fin": {"non_manifold_edges"},
    "duplicated_face": {"duplicate_faces"}, "hole": {"boundary"}, "flipped_faces": {"inconsistent_orientation"},
    "vertex_noise": set(), "remesh": set(),
}
KEYS = {"n_vertices", "n_faces", "components", "largest_component_area_share", "boundary_edges", "boundary_loops",
        "non_manifold_edges", "non_manifold_vertices", "duplicate_faces", "zero_area_faces", "unreferenced_vertices",
        "coincident_vertices", "self_contact_vertices", "soup", "inconsistent_orientation", "point_cloud", "flags"}


def test_every_kind_has_an_expectation():
    assert set(EXPECTED) == set(DEFECT_KINDS)
    assert all(flags <= set(QUALITY_FLAGS) for flags in EXPECTED.values())


@pytest.mark.parametrize("kind", DEFECT_KINDS)
@pytest.mark.parametrize("seed", range(4))
def test_each_defect_raises_its_flag(kind, seed):
    V, F = icosphere(3)
    V2, F2 = apply_defect(V, F, kind, np.random.default_rng(seed))
    record = measure_quality(V2, F2)
    assert EXPECTED[kind] <= set(record["flags"]), (kind, record["flags"])
    if not EXPECTED[kind]:  # noise and remeshing keep a closed manifold: nothing to flag
        assert record["flags"] == []
    json.dumps(record)  # JSON-ready
    assert set(record) == KEYS and record["flags"] == sorted(record["flags"])


def test_clean_closed_manifold_meshes_raise_nothing():
    for V, F in (icosphere(2), two_spheres(1)):
        record = measure_quality(V, F)
        assert record["boundary_edges"] == record["non_manifold_edges"] == record["duplicate_faces"] == 0
    assert measure_quality(*icosphere(2))["flags"] == []
    assert measure_quality(*icosphere(2))["largest_component_area_share"] == 1.0
    record = measure_quality(*two_spheres(1))
    assert record["flags"] == ["components"] and record["components"] == 2
    assert record["largest_component_area_share"] == pytest.approx(0.5)


def test_exact_counts_on_hand_built_meshes():
    V, F = grid(4, 3)  # open square: 2 * 3 * 2 = 12 faces, boundary of 2 (3 + 2) = 10 edges, one loop
    record = measure_quality(V, F)
    assert (record["boundary_edges"], record["boundary_loops"], record["flags"]) == (10, 1, ["boundary"])
    # a bowtie: two triangles touching at vertex 0 only
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]], float)
    record = measure_quality(V, np.array([[0, 1, 2], [0, 3, 4]]))
    assert record["non_manifold_vertices"] == 1 and record["non_manifold_edges"] == 0
    # three triangles on one edge: one non-manifold edge, its ends not counted again as vertices
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1]], float)
    record = measure_quality(V, np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]]))
    assert (record["non_manifold_edges"], record["non_manifold_vertices"]) == (1, 0)
    # one face listed twice (reversed): a duplicate, and its edges have two faces each
    record = measure_quality(V, np.array([[0, 1, 2], [0, 2, 1]]))
    assert record["duplicate_faces"] == 1 and record["inconsistent_orientation"] == 0
    # two faces traversing their shared edge the same way
    record = measure_quality(V, np.array([[0, 1, 2], [0, 1, 3]]))
    assert record["inconsistent_orientation"] == 1 and "inconsistent_orientation" in record["flags"]
    # a repeated index is a zero-area face; an unused vertex is unreferenced
    record = measure_quality(V, np.array([[0, 1, 2], [1, 1, 2]]))
    assert (record["zero_area_faces"], record["unreferenced_vertices"]) == (1, 2)


def test_point_cloud_and_interior_coincidences():
    V, _ = icosphere(2)
    record = measure_quality(V, np.empty((0, 3), int))
    assert record["point_cloud"] and record["flags"] == ["point_cloud"]
    assert record["components"] == 0 and record["largest_component_area_share"] is None
    record = measure_quality(np.vstack([V, V[:3]]), np.empty((0, 3), int))
    assert record["coincident_vertices"] == 6  # three points given twice
    # two closed spheres touching at one point (each keeps its own vertex): a self-contact, not a weld candidate
    a, fa = icosphere(1)
    b = a.copy()
    b[:, 0] += 2.0
    top = int(np.argmax(a[:, 0]))
    b[int(np.argmin(a[:, 0]))] = a[top]
    record = measure_quality(np.vstack([a, b]), np.vstack([fa, fa + len(a)]))
    assert record["self_contact_vertices"] == 2 and record["coincident_vertices"] == 0
    assert "coincident_vertices" not in record["flags"]


def test_bad_indices_are_a_parse_error():
    V, F = icosphere(1)
    with pytest.raises(errors.MeshParseError, match="references vertex"):
        measure_quality(V, np.vstack([F, [[0, 1, len(V)]]]))


def test_file_quality_is_measured_as_stored(tmp_path):
    from service.pipeline import measure_file_quality

    V, F = icosphere(2)
    V2, F2 = apply_defect(V, F, "zero_area_sliver", np.random.default_rng(0))
    path = write_mesh(tmp_path / "s.off", V2, F2)
    record = measure_file_quality(path.read_bytes(), "off")  # refused by load_mesh, measured here
    assert "zero_area_faces" in record["flags"] and record["n_vertices"] == len(V) + 1
    cloud = write_mesh(tmp_path / "c.xyz", V, np.empty((0, 3), int))
    assert measure_file_quality(cloud.read_bytes(), "xyz")["flags"] == ["point_cloud"]
    with pytest.raises(errors.EmptyFileError):
        measure_file_quality(b"", "off")
