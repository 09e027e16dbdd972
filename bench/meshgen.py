"""Small deterministic test meshes and writers, shared by every test module (keep the signatures stable).

- ``icosphere(subdivisions)``: unit sphere, 10 * 4**s + 2 vertices (s=2: 162, s=3: 642).
- ``torus(n_major, n_minor, R=1.0, r=0.4)``: closed genus-1 grid surface, n_major * n_minor vertices.
- ``grid(nx, ny)``: flat open unit square (with boundary), nx * ny vertices.
- ``two_spheres(subdivisions)``: two disjoint unit spheres (2 connected components).
- ``write_mesh(path, vertices, faces)``: any of OFF/OBJ/PLY/STL/GLB by the path's extension, via trimesh.
- ``write_off_polygons(path, vertices, polygons)`` / ``write_obj_polygons``: raw writers that keep quads.
- ``shared_datasets()``: the ``shared/datasets`` folder beside the repo (or ``$SCALESCOPE_SHARED``), or None.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np


def icosphere(subdivisions: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere: vertices (n, 3) float64 on the unit sphere, faces (m, 3) int64, outward orientation."""
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    vertices = np.asarray(sphere.vertices, dtype=np.float64)
    vertices /= np.linalg.norm(vertices, axis=1, keepdims=True)  # exactly on the sphere
    return vertices, np.asarray(sphere.faces, dtype=np.int64)


def torus(n_major: int = 24, n_minor: int = 12, R: float = 1.0, r: float = 0.4) -> tuple[np.ndarray, np.ndarray]:
    """Torus with radii R > r: vertices (n_major * n_minor, 3), faces (2 * n_major * n_minor, 3)."""
    u = 2 * np.pi * np.arange(n_major) / n_major
    v = 2 * np.pi * np.arange(n_minor) / n_minor
    uu, vv = np.meshgrid(u, v, indexing="ij")
    vertices = np.stack(
        [(R + r * np.cos(vv)) * np.cos(uu), (R + r * np.cos(vv)) * np.sin(uu), r * np.sin(vv)], axis=-1
    ).reshape(-1, 3)
    return vertices, _grid_faces(n_major, n_minor, wrap=True)


def grid(nx: int = 10, ny: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Flat unit square in z=0 with an nx x ny vertex grid (an open mesh with a boundary)."""
    xx, yy = np.meshgrid(np.linspace(0, 1, nx), np.linspace(0, 1, ny), indexing="ij")
    vertices = np.stack([xx, yy, np.zeros_like(xx)], axis=-1).reshape(-1, 3)
    return vertices, _grid_faces(nx, ny, wrap=False)


def _grid_faces(na: int, nb: int, *, wrap: bool) -> np.ndarray:
    """Two triangles per grid cell of an na x nb vertex grid (row-major), periodic in both axes if wrap."""
    ia, ib = np.meshgrid(np.arange(na if wrap else na - 1), np.arange(nb if wrap else nb - 1), indexing="ij")
    ia, ib = ia.ravel(), ib.ravel()
    a1, b1 = (ia + 1) % na, (ib + 1) % nb
    v00, v10, v01, v11 = ia * nb + ib, a1 * nb + ib, ia * nb + b1, a1 * nb + b1
    return np.concatenate([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)]).astype(np.int64)


def two_spheres(subdivisions: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Two unit spheres centred 3 apart on x: a mesh with two connected components."""
    v, f = icosphere(subdivisions)
    return np.concatenate([v, v + [3.0, 0.0, 0.0]]), np.concatenate([f, f + len(v)])


def quad_cube() -> tuple[np.ndarray, list[list[int]]]:
    """Unit cube with one quad per side (8 vertices, 6 quads): for non-triangular face tests."""
    vertices = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=np.float64)
    quads = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]]
    return vertices, quads


def write_mesh(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray) -> Path:
    """Write a triangle mesh in the format of ``path``'s extension (off/obj/ply/stl/glb) with trimesh."""
    import trimesh

    path = Path(path)
    mesh = trimesh.Trimesh(np.asarray(vertices), np.asarray(faces), process=False)
    data = mesh.export(file_type=path.suffix.lstrip(".").lower())
    path.write_bytes(data if isinstance(data, bytes) else data.encode())
    return path


def write_off_polygons(path: str | os.PathLike, vertices: np.ndarray, polygons: list[list[int]]) -> Path:
    """ASCII OFF with arbitrary polygons, written by hand because trimesh exports triangles only."""
    lines = ["OFF", f"{len(vertices)} {len(polygons)} 0"]
    lines += [" ".join(repr(float(c)) for c in v) for v in vertices]
    lines += [" ".join(str(i) for i in [len(p), *p]) for p in polygons]
    path = Path(path)
    path.write_text("\n".join(lines) + "\n")
    return path


def write_obj_polygons(path: str | os.PathLike, vertices: np.ndarray, polygons: list[list[int]]) -> Path:
    """Wavefront OBJ with arbitrary polygons (1-based indices)."""
    lines = [f"v {v[0]!r} {v[1]!r} {v[2]!r}" for v in np.asarray(vertices, dtype=float).tolist()]
    lines += ["f " + " ".join(str(i + 1) for i in p) for p in polygons]
    path = Path(path)
    path.write_text("\n".join(lines) + "\n")
    return path


def write_ply_polygons(path: str | os.PathLike, vertices: np.ndarray, polygons: list[list[int]]) -> Path:
    """ASCII PLY with arbitrary polygons."""
    header = [
        "ply", "format ascii 1.0", f"element vertex {len(vertices)}",
        "property float x", "property float y", "property float z",
        f"element face {len(polygons)}", "property list uchar int vertex_indices", "end_header",
    ]  # fmt: skip
    lines = header + [" ".join(repr(float(c)) for c in v) for v in vertices]
    lines += [" ".join(str(i) for i in [len(p), *p]) for p in polygons]
    path = Path(path)
    path.write_text("\n".join(lines) + "\n")
    return path


def shared_datasets() -> Path | None:
    """``$SCALESCOPE_SHARED/datasets`` or ``<repo>/../shared/datasets`` if it exists, else None."""
    env = os.environ.get("SCALESCOPE_SHARED")
    candidates = [Path(env) / "datasets", Path(env)] if env else []
    candidates.append(Path(__file__).resolve().parents[2] / "shared" / "datasets")
    for candidate in candidates:
        if candidate.is_dir() and any(candidate.iterdir()):
            return candidate
    return None
