"""Mesh quality: the defects of a triangle mesh as stored, measured in one vectorised pass (no repair, no solve).

:func:`measure_quality` returns a JSON-ready dict (the ``meshes.quality`` column, the API's mesh JSON, the
report): counts of every defect kind and ``flags``, the sorted names of :data:`QUALITY_FLAGS` that apply. A clean
closed manifold mesh (every SHREC'11-simplified and FAUST-5k mesh) has ``flags == []``.

Definitions (``vertices`` (n, 3), ``faces`` (m, 3); edges are the unordered vertex pairs of the faces' sides):

- ``components``: connected components of the faces (joined by shared vertices); vertices of no face are not
  counted (they are ``unreferenced_vertices``). ``largest_component_area_share``: area of the largest one over
  the total (faces' counts when the total area is zero); None for a point cloud.
- ``boundary_edges``: edges of exactly one face; ``boundary_loops``: connected components of those edges.
- ``non_manifold_edges``: edges of three or more faces. ``non_manifold_vertices``: vertices on no non-manifold
  edge whose faces form more than one fan around them (a bowtie: two sheets touching at one vertex); the ends of a
  non-manifold edge are that edge's defect, not counted again.
- ``duplicate_faces``: faces with the same three vertices as an earlier face (any order or orientation).
- ``zero_area_faces``: a repeated vertex index or zero area relative to the size (:mod:`service.geometry`).
- ``unreferenced_vertices``: vertices of no face (0 for a point cloud, which has no faces to reference them).
- ``coincident_vertices``: vertices on a boundary edge whose coordinates are bitwise equal to another boundary
  vertex's (every vertex of a point cloud counts): the copies of an unwelded seam, crack or soup, which
  welding joins. ``self_contact_vertices``: the other vertices sharing their exact position with another (a
  closed sheet touching itself at a point: 77 of the 100 FAUST-5k meshes have one such pair, on a sole), which
  welding would turn into a non-manifold vertex; counted, not flagged.
- ``soup``: at least two faces and at most 10 % of the referenced vertices shared by two faces or more (an
  unwelded export: every face carries its own three vertices).
- ``inconsistent_orientation``: edges of exactly two faces that both traverse it in the same direction.
- ``point_cloud``: no faces at all.

Faces with a repeated vertex index are left out of the edge, fan and orientation counts (they have no sides).
Faces must index 0..n-1 (:class:`service.errors.MeshParseError` otherwise, as :func:`service.mesh.load_mesh`).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from service.geometry import (
    check_face_indices,
    corner_fans,
    edge_table,
    fans_per_vertex,
    position_groups,
    repeated_corners,
    sorted_face_keys,
    triangle_areas,
    vertex_components,
    zero_area,
)

QUALITY_FLAGS: tuple[str, ...] = (
    "point_cloud", "soup", "components", "boundary", "non_manifold_edges", "non_manifold_vertices",
    "duplicate_faces", "zero_area_faces", "unreferenced_vertices", "coincident_vertices", "inconsistent_orientation",
)
# soup: at most this share of the referenced vertices belongs to two faces or more (a clean mesh: ~100 %)
SOUP_SHARED_SHARE = 0.1


def measure_quality(vertices: np.ndarray, faces: np.ndarray) -> dict:
    """The quality record of a mesh (see the module docstring): counts (int), the area share (float or None),
    ``soup`` / ``point_cloud`` (bool) and ``flags`` (sorted list of :data:`QUALITY_FLAGS`).

    ``vertices`` (n, 3) float, ``faces`` (m, 3) int (m may be 0: a point cloud). SHREC'11 (250 vertices) ~1 ms,
    FAUST-5k ~10 ms.
    """
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    n, m = len(vertices), len(faces)
    check_face_indices(faces, n)
    record = {"n_vertices": n, "n_faces": m}
    if m == 0:
        record.update(coincident_vertices=_coincident(vertices, np.ones(n, dtype=bool)), self_contact_vertices=0)
        record.update(components=0, largest_component_area_share=None, boundary_edges=0, boundary_loops=0,
                      non_manifold_edges=0, non_manifold_vertices=0, duplicate_faces=0, zero_area_faces=0,
                      unreferenced_vertices=0, soup=False, inconsistent_orientation=0, point_cloud=True)
    else:
        record.update(_component_counts(vertices, faces))
        record.update(_edge_counts(faces[~repeated_corners(faces)], vertices))
        uses = np.bincount(faces.ravel(), minlength=n)
        referenced = int(np.count_nonzero(uses))
        record.update(
            duplicate_faces=int(m - np.unique(sorted_face_keys(faces)).size),
            zero_area_faces=int(np.count_nonzero(zero_area(vertices, faces))),
            unreferenced_vertices=int(n - referenced),
            soup=bool(m >= 2 and np.count_nonzero(uses >= 2) <= SOUP_SHARED_SHARE * referenced),
            point_cloud=False,
        )
    record["flags"] = quality_flags(record)
    return record


def quality_flags(record: dict) -> list[str]:
    """The sorted :data:`QUALITY_FLAGS` that a quality record raises."""
    raised = {
        "point_cloud": record["point_cloud"], "soup": record["soup"], "components": record["components"] > 1,
        "boundary": record["boundary_edges"] > 0,
    }
    for name in QUALITY_FLAGS[4:]:
        raised[name] = record[name] > 0
    return sorted(name for name, on in raised.items() if on)


def _coincident(vertices: np.ndarray, among: np.ndarray) -> int:
    """Vertices of the mask ``among`` (n,) sharing their exact coordinates with another vertex of the mask."""
    if np.count_nonzero(among) < 2:
        return 0
    _, rank = position_groups(vertices[among])
    return int(np.count_nonzero(np.bincount(rank)[rank] > 1))


def _component_counts(vertices: np.ndarray, faces: np.ndarray) -> dict:
    _, labels = vertex_components(faces, len(vertices))
    face_label = labels[faces[:, 0]]
    present, face_label = np.unique(face_label, return_inverse=True)
    areas = np.bincount(face_label.ravel(), weights=np.nan_to_num(triangle_areas(vertices, faces), nan=0.0,
                                                                  posinf=0.0))
    if not areas.sum() > 0:  # every face degenerate: share by face count
        areas = np.bincount(face_label.ravel()).astype(np.float64)
    return {"components": int(present.size), "largest_component_area_share": float(areas.max() / areas.sum())}


def _edge_counts(faces: np.ndarray, vertices: np.ndarray) -> dict:
    """Boundary, non-manifold, orientation and coincidence counts of faces without repeated corners."""
    n = len(vertices)
    if len(faces) == 0:
        return {"boundary_edges": 0, "boundary_loops": 0, "non_manifold_edges": 0, "non_manifold_vertices": 0,
                "inconsistent_orientation": 0, "coincident_vertices": 0,
                "self_contact_vertices": _coincident(vertices, np.ones(n, dtype=bool))}
    edges, edge_of, counts = edge_table(faces)
    boundary = edges[counts == 1]
    loops = 0
    if len(boundary):
        graph = sp.coo_matrix((np.ones(len(boundary), dtype=np.int8), (boundary[:, 0], boundary[:, 1])),
                              shape=(n, n))
        labels = connected_components(graph, directed=False)[1]
        loops = int(np.unique(labels[boundary[:, 0]]).size)
    on_bad_edge = np.zeros(n, dtype=bool)
    on_bad_edge[edges[counts > 2].ravel()] = True
    fans = fans_per_vertex(faces, corner_fans(faces, edge_of, counts), n)
    on_boundary = np.zeros(n, dtype=bool)
    on_boundary[boundary.ravel()] = True
    coincident = _coincident(vertices, on_boundary)
    return {
        "coincident_vertices": coincident,
        "self_contact_vertices": _coincident(vertices, np.ones(n, dtype=bool)) - coincident,
        "boundary_edges": int(len(boundary)),
        "boundary_loops": loops,
        "non_manifold_edges": int(np.count_nonzero(counts > 2)),
        "non_manifold_vertices": int(np.count_nonzero((fans > 1) & ~on_bad_edge)),
        "inconsistent_orientation": _inconsistent(faces, edge_of, counts),
    }


def _inconsistent(faces: np.ndarray, edge_of: np.ndarray, counts: np.ndarray) -> int:
    """Edges of exactly two faces traversed in the same direction by both."""
    manifold = np.flatnonzero(counts[edge_of] == 2)
    order = manifold[np.argsort(edge_of[manifold], kind="stable")]
    flat = faces.ravel()
    return int(np.count_nonzero(flat[order[0::2]] == flat[order[1::2]]))
