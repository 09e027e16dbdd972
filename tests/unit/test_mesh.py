"""Mesh loading and validation: five formats, exact-as-stored loading, opt-in repair, one error per defect."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from bench.meshgen import (
    icosphere,
    quad_cube,
    shared_datasets,
    two_spheres,
    write_mesh,
    write_obj_polygons,
    write_off_polygons,
    write_ply_polygons,
)
from service import errors
from service.mesh import MESH_FORMATS, Mesh, load_mesh, repair_mesh, validate_mesh


@pytest.fixture(scope="module")
def sphere():
    return icosphere(1)  # 42 vertices, 80 faces


@pytest.mark.parametrize("fmt", MESH_FORMATS)
def test_every_format_loads_the_same_mesh(tmp_path, sphere, fmt):
    vertices, faces = sphere
    path = write_mesh(tmp_path / f"s.{fmt}", vertices, faces)
    mesh = load_mesh(path)
    assert mesh.name == "s"
    assert (mesh.n_vertices, mesh.n_faces) == (42, 80)
    # STL stores float32 coordinates; everything else round-trips to float64 text/binary precision
    atol = 1e-6 if fmt == "stl" else 1e-12
    if fmt == "stl":  # vertex order is first occurrence in the triangle soup: compare triangle by triangle
        assert np.allclose(np.sort(mesh.vertices[mesh.faces].reshape(-1, 9), axis=0),
                           np.sort(vertices[faces].reshape(-1, 9), axis=0), atol=atol)
    else:
        assert np.allclose(mesh.vertices, vertices, atol=atol)
        assert np.array_equal(mesh.faces, faces)
    assert mesh.area == pytest.approx(np.pi * 4, rel=0.1)


def test_bytes_need_a_format_and_load_like_files(tmp_path, sphere):
    path = write_mesh(tmp_path / "s.off", *sphere)
    mesh = load_mesh(path.read_bytes(), fmt="OFF", name="from-bytes")
    assert mesh.name == "from-bytes" and mesh.n_vertices == 42
    with pytest.raises(errors.UnsupportedFormatError, match="fmt is required"):
        load_mesh(path.read_bytes())


def test_glb_scene_with_two_meshes_is_concatenated(tmp_path):
    import trimesh

    v, f = icosphere(1)
    scene = trimesh.Scene()
    scene.add_geometry(trimesh.Trimesh(v, f, process=False), node_name="a")
    scene.add_geometry(trimesh.Trimesh(v, f, process=False), node_name="b",
                       transform=trimesh.transformations.translation_matrix([5.0, 0, 0]))
    (tmp_path / "two.glb").write_bytes(scene.export(file_type="glb"))
    mesh = load_mesh(tmp_path / "two.glb")
    assert (mesh.n_vertices, mesh.n_faces, mesh.n_components) == (84, 160, 2)
    assert mesh.vertices[:, 0].max() == pytest.approx(6.0)  # the node transform was applied


def test_no_merging_unless_repair(tmp_path):
    # two triangles sharing an edge, stored with the shared vertices duplicated (an OBJ "soup")
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    f = np.array([[0, 1, 2], [3, 4, 5]])
    path = write_obj_polygons(tmp_path / "soup.obj", v, f.tolist())
    with pytest.raises(errors.TriangleSoupError, match="--repair"):  # faces sharing no vertex: refused as stored
        load_mesh(path)
    repaired = load_mesh(path, repair=True)
    assert repaired.n_vertices == 4 and repaired.n_components == 1
    assert np.array_equal(repaired.vertices, v[[0, 1, 2, 4]])  # first-occurrence order kept


def test_repair_drops_degenerate_faces_and_unreferenced_vertices():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0], [9, 9, 9]], float)
    f = np.array([[0, 1, 2], [0, 1, 3], [1, 1, 2]])  # face 1 collinear, face 2 repeats an index
    rv, rf = repair_mesh(v, f)
    assert rv.shape == (3, 3) and rf.tolist() == [[0, 1, 2]]
    validate_mesh(rv, rf)


def test_mesh_is_immutable(sphere):
    mesh = Mesh(*sphere)
    with pytest.raises(ValueError):
        mesh.vertices[0, 0] = 5.0
    assert mesh.faces.dtype == np.int64 and mesh.vertices.dtype == np.float64


def test_disconnected_meshes_are_allowed_and_counted():
    mesh = Mesh(*two_spheres(1))
    validate_mesh(mesh.vertices, mesh.faces)
    assert mesh.n_components == 2


# ---- bad input: each defect gets its own error class -------------------------------------------------------

def test_empty_file(tmp_path):
    (tmp_path / "e.off").write_bytes(b"")
    with pytest.raises(errors.EmptyFileError, match="empty"):
        load_mesh(tmp_path / "e.off")
    with pytest.raises(errors.EmptyFileError, match="whitespace"):
        load_mesh(b"  \n\n", fmt="obj")


@pytest.mark.parametrize("fmt", MESH_FORMATS)
def test_garbage_bytes(fmt):
    garbage = bytes(np.random.default_rng(0).integers(0, 256, 300, dtype=np.uint8))
    with pytest.raises(errors.MeshParseError):
        load_mesh(garbage, fmt=fmt)


def test_text_without_geometry_is_a_parse_error_not_an_empty_mesh():
    with pytest.raises(errors.MeshParseError, match="no triangle geometry|no faces|no vertices"):
        load_mesh(b"hello world\n", fmt="obj")
    with pytest.raises(errors.MeshParseError):
        load_mesh(b"solid x\nendsolid x\n", fmt="stl")


def test_unsupported_extension(tmp_path):
    (tmp_path / "m.pts").write_text("1 2 3\n")
    with pytest.raises(errors.UnsupportedFormatError, match="'pts'"):
        load_mesh(tmp_path / "m.pts")


@pytest.mark.parametrize("writer", [write_off_polygons, write_obj_polygons, write_ply_polygons])
def test_quads_are_rejected_not_triangulated(tmp_path, writer):
    v, quads = quad_cube()
    ext = {"write_off_polygons": "off", "write_obj_polygons": "obj", "write_ply_polygons": "ply"}[writer.__name__]
    path = writer(tmp_path / f"cube.{ext}", v, quads)
    with pytest.raises(errors.NonTriangularFacesError, match="6 faces but they make 12 triangles"):
        load_mesh(path)


def test_binary_ply_quad_is_rejected():
    header = (b"ply\nformat binary_little_endian 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
              b"property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n")
    body = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], "<f4").tobytes() + struct.pack("<B4i", 4, 0, 1, 2, 3)
    with pytest.raises(errors.NonTriangularFacesError):
        load_mesh(header + body, fmt="ply")


def test_faces_array_with_four_columns():
    with pytest.raises(errors.NonTriangularFacesError):
        validate_mesh(np.zeros((4, 3)), np.array([[0, 1, 2, 3]]))


def test_nan_and_inf_coordinates(tmp_path, sphere):
    v, f = sphere
    for bad in (np.nan, np.inf):
        v2 = v.copy()
        v2[7, 1] = bad
        path = write_off_polygons(tmp_path / "nan.off", v2, f.tolist())
        with pytest.raises(errors.NonFiniteCoordinatesError, match="vertex 7"):
            load_mesh(path)


def test_zero_area_face(tmp_path, sphere):
    v, f = sphere
    v2 = v.copy()
    a, b, c = f[3]
    v2[c] = 0.5 * (v2[a] + v2[b])  # collinear corners: the cotangent is infinite
    path = write_off_polygons(tmp_path / "flat.off", v2, f.tolist())
    with pytest.raises(errors.DegenerateFacesError, match="zero area"):
        load_mesh(path)


def test_face_repeating_a_vertex(tmp_path, sphere):
    v, f = sphere
    f2 = f.copy()
    f2[5] = [f2[5, 0], f2[5, 0], f2[5, 1]]
    with pytest.raises(errors.DegenerateFacesError, match="repeat a vertex"):
        load_mesh(write_off_polygons(tmp_path / "rep.off", v, f2.tolist()))


def test_thin_but_valid_triangles_pass():
    # a 0.01-degree sliver is legal (SHREC'11 simplified goes down to 0.2 degrees)
    v = np.array([[0, 0, 0], [1, 0, 0], [0.5, np.tan(np.radians(0.01)) * 0.5, 0]])
    validate_mesh(v, np.array([[0, 1, 2]]))


@pytest.mark.parametrize("fmt", ["off", "obj", "ply"])
def test_unreferenced_vertex(tmp_path, sphere, fmt):
    v, f = sphere
    v2 = np.vstack([v, [[5.0, 5.0, 5.0]]])
    path = write_mesh(tmp_path / f"u.{fmt}", v2, f)
    with pytest.raises(errors.UnreferencedVerticesError, match="vertex 42"):
        load_mesh(path)
    assert load_mesh(path, repair=True).n_vertices == 42


def test_unreferenced_vertex_in_obj_with_texture_indices():
    # trimesh re-indexes OBJ files with texture coordinates and silently drops unused vertices
    data = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nv 9 9 9\nvt 0 0\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\n"
    with pytest.raises(errors.UnreferencedVerticesError, match="4 vertices but only 3"):
        load_mesh(data, fmt="obj")


def test_face_index_out_of_range(tmp_path):
    data = b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n"
    with pytest.raises(errors.MeshParseError, match="3 vertices"):
        load_mesh(data, fmt="off")


def test_vertex_and_size_limits(tmp_path, sphere):
    path = write_mesh(tmp_path / "s.ply", *sphere)
    with pytest.raises(errors.TooFewVerticesError, match="at least 101"):
        load_mesh(path, min_vertices=101)
    with pytest.raises(errors.TooManyVerticesError, match="limit is 41"):
        load_mesh(path, max_vertices=41)
    with pytest.raises(errors.FileTooLargeError, match="limit of 100"):
        load_mesh(path, max_bytes=100)
    with pytest.raises(errors.FileTooLargeError):
        load_mesh(path.read_bytes(), fmt="ply", max_bytes=100)
    assert load_mesh(path, min_vertices=42, max_vertices=42, max_bytes=path.stat().st_size).n_vertices == 42


def test_error_codes_are_distinct():
    classes = [errors.EmptyFileError, errors.MeshParseError, errors.UnsupportedFormatError,
               errors.NonTriangularFacesError, errors.NonFiniteCoordinatesError, errors.DegenerateFacesError,
               errors.UnreferencedVerticesError, errors.TooFewVerticesError, errors.TooManyVerticesError,
               errors.FileTooLargeError]
    assert len({c.code for c in classes}) == len(classes)


@pytest.mark.shared
def test_every_shared_mesh_loads_unchanged():
    root = shared_datasets()
    if root is None or not (root / "shrec11-simplified").is_dir():
        pytest.skip("shared SHREC'11 dataset not found beside the repo (set SCALESCOPE_SHARED)")
    paths = sorted((root / "shrec11-simplified" / "meshes").glob("*.obj"))[:60]
    paths += sorted((root / "faust-5k" / "meshes").glob("*.off"))[:3]
    for path in paths:
        mesh = load_mesh(path)
        assert mesh.n_faces > 0 and 250 <= mesh.n_vertices <= 5100, path


def test_plain_off_is_read_by_numpy_exactly_as_trimesh_reads_it(tmp_path):
    import io

    import trimesh

    from service.mesh import _parse_plain_off

    rng = np.random.default_rng(3)
    vertices, faces = icosphere(2)
    vertices = vertices * (1.0 + 0.01 * rng.standard_normal(vertices.shape)) * 1e-5  # 17 significant digits
    body = "".join(f"{float(x)!r} {float(y)!r} {float(z)!r}\n" for x, y, z in vertices)
    body += "".join(f"3 {a} {b} {c} \n" for a, b, c in faces)
    plain = f"OFF\n{len(vertices)} {len(faces)} 0\n{body}".encode()
    for data in (plain, plain.replace(b"\n", b"\r\n")):
        fast = _parse_plain_off(data)
        ref = trimesh.load(io.BytesIO(data), file_type="off", process=False, maintain_order=True)
        assert fast is not None
        assert np.array_equal(fast[0], ref.vertices) and np.array_equal(fast[1], ref.faces)
        assert np.array_equal(load_mesh(data, fmt="off").vertices, ref.vertices)
    # anything but the plainest layout goes to trimesh: a comment, a colour column, a blank line, a quad
    head = f"OFF\n{len(vertices)} {len(faces)} 0\n"
    for other in (b"# made by hand\n" + plain, plain.replace(b"\n3 ", b"\n3 0 ", 1),
                  plain.replace(b" 0\n", b" 0\n\n", 1), (head + body.replace(f"3 {faces[0][0]} ", "4 0 ", 1)).encode()):
        assert _parse_plain_off(other) is None
    with pytest.raises(errors.NonTriangularFacesError):
        load_mesh(write_off_polygons(tmp_path / "q.off", vertices[:4], [[0, 1, 2, 3]]))
