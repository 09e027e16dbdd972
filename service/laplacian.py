"""Cotangent Laplacian of a triangle mesh: stiffness L and barycentric lumped mass M, both vectorised.

The generalized problem L phi = lambda M phi approximates -Delta phi = lambda phi on the surface:

    L_ij = -(cot alpha_ij + cot beta_ij) / 2   for each edge ij (alpha, beta: the angles opposite the edge),
    L_ii = -sum_j L_ij                        (rows sum to zero: constants are in the kernel),
    M_ii = sum of area(t) / 3 over the triangles t incident to vertex i.

Units: L is dimensionless, M is in file units squared, so eigenvalues are in 1 / units squared.

Two Laplacians (:data:`LAPLACIANS`, chosen by ``--laplacian`` / ``laplacian=``; part of a spectrum's identity):

- ``"cotan"`` (the paper's, the default): the cotangent stiffness and barycentric lumped mass above.
- ``"robust"``: Sharp and Crane, "A Laplacian for Nonmanifold Triangle Meshes" (SGP 2020), from the
  ``robust-laplacian`` package: the intrinsic Delaunay cotangent Laplacian of the mesh's tufted cover (defined
  on non-manifold edges and vertices, with mollification ``ROBUST_MOLLIFY`` of near-degenerate triangles), and
  for a point cloud (no faces) the same on the union of local Delaunay triangulations of each point's
  ``ROBUST_NEIGHBORS`` nearest neighbours. Its mass is lumped (diagonal) too; on a clean manifold mesh with
  Delaunay triangles it equals the cotangent Laplacian, elsewhere its spectrum is close
  (tests/unit/test_robust_laplacian.py).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from service.errors import LaplacianError, RobustLaplacianError
from service.geometry import triangle_areas, vertex_components
from service.laplacian_names import LAPLACIANS

ROBUST_MOLLIFY = 1e-5  # robust_laplacian's default mollify_factor (relative to the mean edge length)
# robust_laplacian.point_cloud_laplacian's default n_neighbors. Kept although fewer retrieve better on FAUST-5k clouds
# (HKS 0.95 / 0.87 / 0.74 of the mesh's with 12 / 16 / 30, WKS 0.40 / 0.43 / 0.37; bench/README.md item 13b): with
# 11-13 the local triangulations of a clean 2,562-point icosphere are not its own triangles (stiffness 36 % off
# with 12), with 16 and 30 they are (tests/unit/test_robust_laplacian.py). A change would also alter every stored
# robust spectrum of a cloud under the same key (the count is not part of it).
ROBUST_NEIGHBORS = 30


def check_laplacian(laplacian: object) -> str:
    """``laplacian`` if it is one of :data:`LAPLACIANS`, else :class:`service.errors.LaplacianError`
    (``laplacian_invalid``, 422)."""
    if not isinstance(laplacian, str) or laplacian not in LAPLACIANS:
        raise LaplacianError(f"unknown Laplacian {laplacian!r}: expected cotan (the paper's) or robust "
                             "(--laplacian robust on the CLI, laplacian=robust on the API)")
    return laplacian


def laplacian_matrices(mesh, laplacian: str = "cotan") -> tuple[sp.csc_matrix, np.ndarray, int]:
    """(stiffness L (n, n) CSC symmetric PSD, lumped mass (n,), number of connected components) of ``mesh``
    (anything with ``vertices`` (n, 3) and ``faces`` (m, 3); m = 0, a point cloud, only for ``"robust"``).

    Components: of the faces for ``"cotan"`` (``Mesh.n_components``: cotangent weights can cancel to exactly
    zero), of L's graph for ``"robust"`` (a point cloud's neighbourhoods decide its connectivity).
    """
    check_laplacian(laplacian)
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if laplacian == "cotan":
        n_components = getattr(mesh, "n_components", None)
        if n_components is None:
            n_components = vertex_components(faces, len(vertices))[0]
        return cotangent_stiffness(vertices, faces), lumped_mass(vertices, faces), int(n_components)
    stiffness, mass = robust_matrices(vertices, faces)
    from scipy.sparse.csgraph import connected_components

    return stiffness, mass, int(connected_components(stiffness, directed=False)[0])


def robust_matrices(vertices: np.ndarray, faces: np.ndarray, *, n_neighbors: int = ROBUST_NEIGHBORS
                    ) -> tuple[sp.csc_matrix, np.ndarray]:
    """Sharp and Crane's robust Laplacian (stiffness (n, n) CSC, lumped mass (n,)); a point cloud when faces is
    (0, 3), each point's local triangulation built from its ``n_neighbors`` nearest points. Same sign convention
    and units as :func:`cotangent_stiffness` / :func:`lumped_mass`."""
    import robust_laplacian  # compiled extension, imported only where it is used

    try:
        if len(faces):
            stiffness, mass = robust_laplacian.mesh_laplacian(vertices, faces, mollify_factor=ROBUST_MOLLIFY)
        else:
            stiffness, mass = robust_laplacian.point_cloud_laplacian(vertices, mollify_factor=ROBUST_MOLLIFY,
                                                                     n_neighbors=n_neighbors)
    except (RuntimeError, ValueError) as exc:  # geometry-central's assertions arrive as RuntimeError
        raise RobustLaplacianError(
            f"the robust Laplacian cannot be built on this {'mesh' if len(faces) else 'point cloud'} "
            f"({str(exc)[:200]}): repair it with --repair (CLI) or repair=true (API), which welds coincident "
            "points, and check that the points sample a surface") from exc
    mass = np.asarray(mass.diagonal(), dtype=np.float64)
    if not (np.all(np.isfinite(mass)) and np.all(mass > 0)):
        raise RobustLaplacianError(
            f"the robust Laplacian gives {int(np.count_nonzero(~(mass > 0)))} points no area (coincident or "
            "isolated points): repair it with --repair (CLI) or repair=true (API), which welds coincident points")
    stiffness = sp.csc_matrix(stiffness, dtype=np.float64)
    stiffness = (0.5 * (stiffness + stiffness.T)).tocsc()  # symmetric to the last bit, as the solvers assume
    stiffness.sum_duplicates()
    stiffness.sort_indices()
    return stiffness, mass


def _corner_cotangents(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m, 3) cotangent of the angle at each corner of each triangle.

    cot = (u . v) / |u x v| with u, v the two edges leaving the corner; |u x v| = 2 * area is the same at the
    three corners, so one cross product per face suffices.
    """
    p0, p1, p2 = (vertices[faces[:, i]] for i in range(3))
    twice_area = np.linalg.norm(np.cross(p1 - p0, p2 - p0), axis=1)
    dots = np.stack(
        [
            np.einsum("ij,ij->i", p1 - p0, p2 - p0),
            np.einsum("ij,ij->i", p2 - p1, p0 - p1),
            np.einsum("ij,ij->i", p0 - p2, p1 - p2),
        ],
        axis=1,
    )
    return dots / twice_area[:, None]


def cotangent_stiffness(vertices: np.ndarray, faces: np.ndarray) -> sp.csc_matrix:
    """Cotangent stiffness matrix L, (n, n) CSC, symmetric positive semi-definite with zero row sums.

    ``vertices`` (n, 3) float64, ``faces`` (m, 3) int64 of a validated mesh (no zero-area faces).
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    n = vertices.shape[0]
    half_cot = 0.5 * _corner_cotangents(vertices, faces)
    # the corner at position c is opposite the edge (c+1, c+2)
    i = faces[:, [1, 2, 0]].ravel()
    j = faces[:, [2, 0, 1]].ravel()
    w = half_cot.ravel()
    off = sp.coo_matrix((np.concatenate([-w, -w]), (np.concatenate([i, j]), np.concatenate([j, i]))), shape=(n, n))
    off = off.tocsc()  # sums duplicate (edge shared by two triangles) entries
    diagonal = -np.asarray(off.sum(axis=1)).ravel()
    stiffness = (off + sp.diags(diagonal, format="csc")).tocsc()
    stiffness.sum_duplicates()
    stiffness.sort_indices()
    return stiffness


def lumped_mass(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(n,) barycentric lumped mass: a third of the area of every incident triangle, file units squared."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    third = triangle_areas(vertices, faces) / 3.0
    return np.bincount(faces.ravel(), weights=np.repeat(third, 3), minlength=vertices.shape[0])
