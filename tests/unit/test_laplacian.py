"""Cotangent stiffness and lumped mass: structure, known values, and LaPy's independent assembly."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from bench.meshgen import grid, icosphere, torus
from service.laplacian import cotangent_stiffness, lumped_mass


@pytest.fixture(scope="module", params=["sphere", "torus", "grid"])
def mesh(request):
    return {"sphere": icosphere(2), "torus": torus(20, 10), "grid": grid(8, 7)}[request.param]


def test_stiffness_is_symmetric_psd_with_zero_row_sums(mesh):
    L = cotangent_stiffness(*mesh)
    assert isinstance(L, sp.csc_matrix) and L.shape == (len(mesh[0]),) * 2
    assert abs(L - L.T).max() < 1e-13
    assert np.abs(np.asarray(L.sum(axis=1))).max() < 1e-12
    smallest = np.linalg.eigvalsh(L.toarray())[0]
    assert smallest > -1e-10  # PSD (these meshes are Delaunay enough that no negative weight breaks it)
    assert np.all(L.diagonal() > 0)


def test_mass_sums_to_the_surface_area(mesh):
    vertices, faces = mesh
    mass = lumped_mass(vertices, faces)
    p0, p1, p2 = (vertices[faces[:, i]] for i in range(3))
    area = 0.5 * np.linalg.norm(np.cross(p1 - p0, p2 - p0), axis=1).sum()
    assert mass.shape == (len(vertices),) and np.all(mass > 0)
    assert mass.sum() == pytest.approx(area, rel=1e-13)


def test_flat_grid_area_and_linear_functions_are_harmonic():
    vertices, faces = grid(6, 5)
    L = cotangent_stiffness(vertices, faces)
    assert lumped_mass(vertices, faces).sum() == pytest.approx(1.0, rel=1e-13)  # unit square
    # the cotangent Laplacian is exact on linear functions at interior vertices
    f = 2.0 * vertices[:, 0] - 3.0 * vertices[:, 1]
    interior = (vertices[:, 0] > 0) & (vertices[:, 0] < 1) & (vertices[:, 1] > 0) & (vertices[:, 1] < 1)
    assert np.abs((L @ f)[interior]).max() < 1e-12


def test_single_triangle_by_hand():
    # right isosceles triangle: corner angles 90, 45, 45 degrees -> cot = 0, 1, 1
    vertices = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    faces = np.array([[0, 1, 2]])
    L = cotangent_stiffness(vertices, faces).toarray()
    expected = 0.5 * np.array([[2, -1, -1], [-1, 1, 0], [-1, 0, 1]], float)
    assert np.allclose(L, expected, atol=1e-15)
    assert np.allclose(lumped_mass(vertices, faces), [1 / 6] * 3)


def test_equals_lapy_assembly():
    from lapy import Solver, TriaMesh

    vertices, faces = torus(16, 9)
    solver = Solver(TriaMesh(vertices, faces), lump=True)
    L = cotangent_stiffness(vertices, faces)
    assert abs(L - solver.stiffness).max() < 1e-12
    assert np.allclose(lumped_mass(vertices, faces), solver.mass.diagonal(), rtol=1e-12)
