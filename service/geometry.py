"""Geometric primitives of triangle meshes shared by loading, quality measurement and repair (vectorised NumPy).

``vertices`` (n, 3) float64, ``faces`` (m, 3) int64 everywhere. This module imports nothing of ScaleScope but the
errors, so that :mod:`service.mesh`, :mod:`service.quality` and :mod:`service.repair` can all build on it.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from service.errors import MeshParseError

# A triangle counts as zero-area when twice its area is below this fraction of its longest edge squared, i.e.
# its smallest angle is below ~1e-12 rad. Real meshes go far lower than a degree (SHREC'11 simplified: 0.2 deg)
# and stay valid; only collinear or coincident corners, where the cotangent blows up, are caught.
DEGENERATE_RELATIVE_AREA = 1e-12


def triangle_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m,) areas of the triangles ``faces`` (m, 3) over ``vertices`` (n, 3)."""
    v0, v1, v2 = (vertices[faces[:, i]] for i in range(3))
    return 0.5 * np.linalg.norm(np.cross(v1 - v0, v2 - v0), axis=1)


def vertex_components(faces: np.ndarray, n_vertices: int) -> tuple[int, np.ndarray]:
    """Connected components of the vertex graph: (count, labels (n,)); a vertex of no face is its own component.

    Built from the faces rather than from the Laplacian, whose cotangent weights can cancel to exactly zero.
    """
    rows = faces[:, [0, 1, 2]].ravel()
    cols = faces[:, [1, 2, 0]].ravel()
    graph = sp.coo_matrix((np.ones(rows.size, dtype=np.int8), (rows, cols)), shape=(n_vertices, n_vertices))
    count, labels = connected_components(graph, directed=False)
    return int(count), labels.astype(np.int64)


def check_face_indices(faces: np.ndarray, n: int) -> None:
    """MeshParseError naming the first face whose indices are outside 0..n-1."""
    if faces.size and (faces.min() < 0 or faces.max() >= n):
        bad = int(np.flatnonzero((faces < 0).any(axis=1) | (faces >= n).any(axis=1))[0])
        raise MeshParseError(
            f"face {bad} references vertex {faces[bad].tolist()} but the mesh has {n} vertices (0..{n - 1})"
        )


def repeated_corners(faces: np.ndarray) -> np.ndarray:
    """(m,) bool: faces that use one vertex index twice (a zero-area triangle whatever the coordinates)."""
    return (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 2] == faces[:, 0])


def zero_area(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m,) bool: triangles whose area is zero relative to their size (see ``DEGENERATE_RELATIVE_AREA``).

    A repeated index always counts; a corner with a non-finite coordinate does not (NaN compares false)."""
    v0, v1, v2 = (vertices[faces[:, i]] for i in range(3))
    twice_area = np.linalg.norm(np.cross(v1 - v0, v2 - v0), axis=1)
    longest_sq = np.maximum.reduce([((v1 - v0) ** 2).sum(1), ((v2 - v1) ** 2).sum(1), ((v0 - v2) ** 2).sum(1)])
    return (twice_area <= DEGENERATE_RELATIVE_AREA * longest_sq) | repeated_corners(faces)


def position_groups(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertices with bitwise-equal coordinates: (first (u,) index of each distinct position in first-occurrence
    order, rank (n,) the position of every vertex in ``first``). ``rank[i] == rank[j]`` iff rows i, j are equal.

    Rows are compared as raw bytes (a structured void view sorts in one pass, ~3x faster than
    ``np.unique(axis=0)``); -0.0 and 0.0 count as different, like any bitwise comparison."""
    rows = np.ascontiguousarray(vertices, dtype=np.float64)
    keys = rows.view(np.dtype((np.void, rows.dtype.itemsize * rows.shape[1]))).ravel()
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    inverse = inverse.ravel()
    order = np.argsort(first, kind="stable")  # distinct rows sorted by where they first appear
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return first[order], rank[inverse]


def merge_identical_vertices(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices with bitwise-equal coordinates, keeping first-occurrence order (the inputs themselves,
    unchanged, when no two rows are equal)."""
    first, rank = position_groups(vertices)
    if first.size == len(vertices):
        return vertices, faces
    return vertices[first], rank[faces]


def edge_table(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Undirected edges of the faces' half-edges: (edges (e, 2) sorted pairs, edge_of (3m,) the edge of half-edge
    3f + c (from corner c to c + 1), counts (e,) faces per edge). Self-loops (repeated corners) are included."""
    a = faces.ravel()
    b = faces[:, [1, 2, 0]].ravel()
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    n = int(faces.max()) + 1 if faces.size else 1
    key = lo * n + hi
    unique, edge_of, counts = np.unique(key, return_inverse=True, return_counts=True)
    edges = np.stack([unique // n, unique % n], axis=1)
    return edges, edge_of.ravel(), counts


def corner_fans(faces: np.ndarray, edge_of: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """(3m,) fan label of every corner (corner 3f + c is vertex faces[f, c]): the corners of one vertex are in one
    fan when their faces are joined around it through manifold edges (edges of exactly two faces).

    A vertex whose corners fall in more than one fan is where separate sheets touch (a bowtie, or the end of a
    non-manifold edge, which joins nothing). Half-edge 3f + c runs from corner 3f + c to corner 3f + (c + 1) % 3.
    """
    m = faces.shape[0]
    starts = np.arange(3 * m)
    ends = 3 * (starts // 3) + (starts % 3 + 1) % 3
    manifold = np.flatnonzero(counts[edge_of] == 2)
    order = manifold[np.argsort(edge_of[manifold], kind="stable")]
    h1, h2 = order[0::2], order[1::2]  # the two half-edges of every manifold edge
    flat = faces.ravel()
    same = flat[h1] == flat[h2]  # both traverse the edge the same way (inconsistent orientation)
    a = np.concatenate([h1, ends[h1]])
    b = np.concatenate([np.where(same, h2, ends[h2]), np.where(same, ends[h2], h2)])
    graph = sp.coo_matrix((np.ones(a.size, dtype=np.int8), (a, b)), shape=(3 * m, 3 * m))
    return connected_components(graph, directed=False)[1].astype(np.int64)


def fans_per_vertex(faces: np.ndarray, fans: np.ndarray, n_vertices: int) -> np.ndarray:
    """(n,) number of distinct fans among each vertex's corners (0 for a vertex of no face)."""
    flat = faces.ravel()
    pairs = np.unique(flat * (int(fans.max()) + 1 if fans.size else 1) + fans)
    return np.bincount(pairs // (int(fans.max()) + 1 if fans.size else 1), minlength=n_vertices)


def sorted_face_keys(faces: np.ndarray) -> np.ndarray:
    """(m,) one value per face that is equal for faces with the same three vertices in any order (raw bytes of
    the sorted triple)."""
    triples = np.ascontiguousarray(np.sort(faces, axis=1), dtype=np.int64)
    return triples.view(np.dtype((np.void, 24))).ravel()
