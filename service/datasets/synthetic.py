"""A small synthetic non-rigid retrieval benchmark that needs no download.

Every shape is a subdivided icosphere (2,562 vertices, 5,120 faces, closed and edge-manifold) deformed in two
stages:

1. Class prototype (the intrinsic shape, shared by a class): an ellipsoidal body with a class-specific number of
   limbs (long extrusions) and bumps (short ones) at class-specific places, lengths and widths.
2. Pose (per shape, near-isometric): every limb bends at a joint by a random angle (skinning-style rotation of
   its distal part), the whole body bends along its long axis, limb lengths and body axes jitter by a few
   percent, then small vertex noise, a random rotation, scale and translation.

Descriptors see 1 and barely 2, so classes are separable but not trivially (classes may share limb counts).
Everything is drawn from ``numpy.random.default_rng`` children of one seed: the same seed gives the same files.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from service.datasets.labels import LabelledFile, read_labels, write_labels

SUBDIVISIONS = 4  # icosphere level: 2,562 vertices, inside the 1,000-3,000 the benchmark asks for
MESH_DIR = "meshes"


@dataclass(frozen=True)
class _Extrusion:
    """One limb or bump of a class: where it leaves the body, how long and wide it is, where it bends."""

    direction: np.ndarray  # (3,) unit, on the unit sphere before the body is stretched
    length: float  # in body radii
    width: float  # angular radius of the footprint on the unit sphere, radians
    joint: float  # fraction of the length where the limb bends
    bends: bool  # limbs articulate, bumps do not


@dataclass(frozen=True)
class _Prototype:
    axes: np.ndarray  # (3,) ellipsoid semi-axes of the body, axes[0] the longest
    extrusions: tuple[_Extrusion, ...]


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _smoothstep(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    s = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def _prototype(index: int, rng: np.random.Generator) -> _Prototype:
    axes = np.array([rng.uniform(1.0, 1.7), rng.uniform(0.75, 1.0), rng.uniform(0.6, 0.9)])
    # Limb counts cycle through 1..5 so that classes spread over them; pairs of classes sharing a count (and
    # differing only in limb placement, lengths, bumps and body) keep the task from being trivial.
    n_limbs = 1 + index % 5
    n_bumps = int(rng.integers(0, 4))
    extrusions = []
    for i in range(n_limbs + n_bumps):
        limb = i < n_limbs
        extrusions.append(
            _Extrusion(
                direction=_unit(rng.standard_normal(3)),
                length=float(rng.uniform(0.7, 1.6) if limb else rng.uniform(0.15, 0.3)),
                width=float(rng.uniform(0.28, 0.42) if limb else rng.uniform(0.25, 0.4)),
                joint=float(rng.uniform(0.35, 0.6)),
                bends=limb,
            )
        )
    return _Prototype(axes, tuple(extrusions))


def _rotate_about(points: np.ndarray, pivot: np.ndarray, axis: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Rotate each point (n, 3) about the line ``pivot + s axis`` by its own angle (n,) (Rodrigues' formula)."""
    p = points - pivot
    cos, sin = np.cos(angles)[:, None], np.sin(angles)[:, None]
    return pivot + p * cos + np.cross(axis, p) * sin + np.outer(p @ axis, axis) * (1.0 - cos)


def _bend(points: np.ndarray, curvature: float) -> np.ndarray:
    """Bend the x axis into an arc of the given curvature in the x-y plane (isometric along the centre line)."""
    if abs(curvature) < 1e-9:
        return points
    x, y, z = points.T
    radius = 1.0 / curvature
    phi = curvature * x
    rho = radius - y
    return np.column_stack([rho * np.sin(phi), radius - rho * np.cos(phi), z])


def _pose(unit_vertices: np.ndarray, proto: _Prototype, rng: np.random.Generator, noise: float) -> np.ndarray:
    """Vertices (n, 3) of one shape of the class ``proto`` from the icosphere's unit vertices (n, 3)."""
    axes = proto.axes * rng.uniform(0.96, 1.04, 3)
    X = unit_vertices * axes  # ellipsoid body
    # Extrude along the body normal at the limb's root: the footprint ring stays on the body, the cap moves out.
    profiles, roots, normals, lengths = [], [], [], []
    for e in proto.extrusions:
        angle = np.arccos(np.clip(unit_vertices @ e.direction, -1.0, 1.0))
        s = np.clip(angle / e.width, 0.0, 1.0)
        profile = 0.5 * (1.0 + np.cos(np.pi * s))  # 1 at the tip's centre, 0 (with zero slope) on the ring
        length = e.length * rng.uniform(0.93, 1.07)
        normal = _unit(e.direction / axes**2)  # ellipsoid normal at the root
        X = X + np.outer(length * profile, normal)
        profiles.append(profile)
        roots.append(e.direction * axes)
        normals.append(normal)
        lengths.append(length)
    # Articulation: rotate the part of each limb beyond its joint, blending over a short band so the bend is smooth.
    for e, profile, root, normal, length in zip(proto.extrusions, profiles, roots, normals, lengths, strict=False):
        if not e.bends:
            continue
        axis = _unit(np.cross(normal, rng.standard_normal(3)))
        pivot = root + e.joint * length * normal
        weight = _smoothstep(profile, e.joint - 0.15, e.joint + 0.15)
        X = _rotate_about(X, pivot, axis, rng.uniform(-0.8, 0.8) * weight)
    X = _bend(X, rng.uniform(-0.35, 0.35) / proto.axes[0])
    X = X + rng.normal(0.0, noise, X.shape)
    X = X * rng.uniform(0.8, 1.25)
    return Rotation.random(random_state=rng).apply(X) + rng.uniform(-1.0, 1.0, 3)


def _write_off(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    with path.open("w", encoding="ascii") as fh:
        fh.write(f"OFF\n{len(vertices)} {len(faces)} 0\n")
        np.savetxt(fh, vertices, fmt="%.6f")
        np.savetxt(fh, np.column_stack([np.full(len(faces), 3), faces]), fmt="%d")


def generate(
    out_dir: str | Path,
    *,
    n_classes: int = 10,
    per_class: int = 10,
    seed: int = 0,
    noise: float = 0.003,
) -> list[LabelledFile]:
    """Write ``n_classes x per_class`` OFF meshes to ``out_dir/meshes/`` and ``out_dir/labels.csv``.

    Classes are named ``class00``, ``class01``...; files ``meshes/class03_07.off``. ``noise`` is the standard
    deviation of the vertex jitter in body radii. Returns the written collection as :func:`read_labels` sees it.
    """
    for name, value in (("n_classes", n_classes), ("per_class", per_class)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 2:
            raise ValueError(f"{name} must be an integer >= 2 (a retrieval benchmark needs it), got {value!r}")
    if not np.isfinite(noise) or noise < 0:
        raise ValueError(f"noise must be a non-negative number, got {noise!r}")
    out = Path(out_dir)
    (out / MESH_DIR).mkdir(parents=True, exist_ok=True)

    sphere = trimesh.creation.icosphere(subdivisions=SUBDIVISIONS)
    unit_vertices = _unit(np.asarray(sphere.vertices, dtype=np.float64))
    faces = np.asarray(sphere.faces, dtype=np.int64)

    # One child stream per class, then one per shape: adding classes or shapes never changes the existing ones.
    class_seeds = np.random.SeedSequence(seed).spawn(n_classes)
    rows = []
    for c, class_seed in enumerate(class_seeds):
        proto_seed, *shape_seeds = class_seed.spawn(per_class + 1)
        proto = _prototype(c, np.random.default_rng(proto_seed))
        label = f"class{c:02d}"
        for j, shape_seed in enumerate(shape_seeds):
            vertices = _pose(unit_vertices, proto, np.random.default_rng(shape_seed), noise)
            rel = f"{MESH_DIR}/{label}_{j:02d}.off"
            _write_off(out / rel, vertices, faces)
            rows.append((rel, label))
    write_labels(out, rows)
    return read_labels(out)
