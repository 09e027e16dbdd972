"""Cotangent Laplacian of a triangle mesh: stiffness L and barycentric lumped mass M, both vectorised.

The generalized problem L phi = lambda M phi approximates -Delta phi = lambda phi on the surface:

    L_ij = -(cot alpha_ij + cot beta_ij) / 2   for each edge ij (alpha, beta: the angles opposite the edge),
    L_ii = -sum_j L_ij                        (rows sum to zero: constants are in the kernel),
    M_ii = sum of area(t) / 3 over the triangles t incident to vertex i.

Units: L is dimensionless, M is in file units squared, so eigenvalues are in 1 / units squared.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from service.mesh import triangle_areas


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
