"""Opt-in mesh repair: named steps, each recorded with what it changed; a mesh without defects comes back as is.

The paper loads meshes "without additional processing", so nothing here runs unless a caller asks for it
(``--repair`` on the CLI, ``repair=true`` on the API, a dataset default). :func:`repair_mesh_arrays` applies, in
this order (``changed`` counts the unit named):

1. ``weld_exact``: boundary vertices with bitwise-equal coordinates become one (vertices removed). Only
   vertices on a boundary edge (every point of a point cloud) are candidates: they are the copies of an unwelded
   seam, crack or soup, while two coincident interior vertices of a closed sheet are a self-contact (FAUST-5k has
   them) that welding would turn into a non-manifold vertex.
2. ``weld_tolerance``: the same within ``RepairPolicy.weld_tolerance`` times the diagonal of the bounding box of
   the finite vertices (``log["tolerance"]`` is that absolute distance); chains join (a union of pairs).
3. ``drop_zero_area_faces``: faces with a repeated vertex, zero area (:mod:`service.geometry`) or a non-finite
   corner (faces removed).
4. ``drop_duplicate_faces``: faces with the same three vertices as an earlier one, in any order (faces removed).
5. ``split_non_manifold_edges``: at both ends of every edge of three or more faces, each fan of faces around the
   vertex (faces joined through edges of exactly two faces) but the first gets its own copy of the vertex
   (vertices added); a fin becomes a separate triangle, two sheets crossing along an edge become four boundaries.
6. ``split_non_manifold_vertices``: the same at any other vertex with several fans (a bowtie).
7. ``drop_small_components``: components whose share of the total area is below
   ``RepairPolicy.min_component_share`` (the largest one always stays; components removed).
8. ``drop_unreferenced_vertices``: vertices of no face, including those the steps above left (vertices removed;
   not for a point cloud, whose points belong to no face by definition).

Every step keeps the surviving vertices and faces in their order, and a step that changes nothing returns its
input arrays themselves, so repairing a mesh without these defects returns the very same arrays. Repairs that
restore a defect exactly (a crack, sliver, unreferenced vertex, duplicated face, fin, debris appended to a mesh)
give back the clean mesh bit for bit; a soup comes back welded with its vertices in first-use order (the clean
mesh up to a permutation of the vertices, which no pooled descriptor sees).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from service import geometry
from service.errors import MeshParseError, RepairPolicyError

REPAIR_STEPS = ("weld_exact", "weld_tolerance", "drop_zero_area_faces", "drop_duplicate_faces",
                "split_non_manifold_edges", "split_non_manifold_vertices", "drop_small_components",
                "drop_unreferenced_vertices")
_MAX_SPLIT_ROUNDS = 4  # a split can leave an edge non-manifold only in contrived fans; a round more resolves it


@dataclass(frozen=True)
class RepairPolicy:
    """How :func:`repair_mesh_arrays` repairs: ``weld_tolerance`` relative to the bounding-box diagonal (0: exact
    welding only, at most 0.01), ``min_component_share`` of the total area below which a component is dropped
    (0 keeps all, below 1), ``split_non_manifold`` (steps 5 and 6). Invalid values raise
    :class:`service.errors.RepairPolicyError` (``repair_invalid``, 422)."""

    weld_tolerance: float = 1e-6
    min_component_share: float = 0.01
    split_non_manifold: bool = True

    def __post_init__(self) -> None:
        for name, top in (("weld_tolerance", 0.01), ("min_component_share", 1.0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
                raise RepairPolicyError(f"repair policy: {name} must be a number, got {value!r}")
            value = float(value)
            if not (math.isfinite(value) and 0.0 <= value and (value <= top if name == "weld_tolerance"
                                                                else value < top)):
                bound = "<= 0.01" if name == "weld_tolerance" else "< 1"
                raise RepairPolicyError(f"repair policy: {name} must be >= 0 and {bound}, got {value!r}")
            object.__setattr__(self, name, value)
        if not isinstance(self.split_non_manifold, (bool, np.bool_)):
            raise RepairPolicyError(f"repair policy: split_non_manifold must be true or false, got "
                                    f"{self.split_non_manifold!r}")
        object.__setattr__(self, "split_non_manifold", bool(self.split_non_manifold))

    def to_dict(self) -> dict:
        """JSON-ready: {"weld_tolerance": float, "min_component_share": float, "split_non_manifold": bool}."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: object) -> RepairPolicy:
        """Inverse of :meth:`to_dict`; missing keys take the defaults, unknown keys or bad values raise
        :class:`service.errors.RepairPolicyError`."""
        if not isinstance(d, dict):
            raise RepairPolicyError(f"repair policy must be an object, got {type(d).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(str(k) for k in d if k not in known)
        if unknown:
            raise RepairPolicyError(f"repair policy: unknown key(s) {', '.join(unknown)} (expected "
                                    f"{', '.join(sorted(known))})")
        return cls(**d)


DEFAULT_REPAIR = RepairPolicy()


def resolve_policy(repair: RepairPolicy | bool | None) -> RepairPolicy | None:
    """``True`` -> :data:`DEFAULT_REPAIR`, ``False`` / ``None`` -> None (no repair), a policy -> itself."""
    if repair is None or repair is False:
        return None
    if repair is True:
        return DEFAULT_REPAIR
    if isinstance(repair, RepairPolicy):
        return repair
    raise RepairPolicyError(f"repair must be true, false or a repair policy, got {repair!r}")


def repair_mesh_arrays(vertices: np.ndarray, faces: np.ndarray,
                       policy: RepairPolicy = DEFAULT_REPAIR) -> tuple[np.ndarray, np.ndarray, dict]:
    """Apply the steps of the module docstring: (vertices (n', 3) float64, faces (m', 3) int64, log).

    ``log`` (JSON-ready): {"policy": policy.to_dict(), "tolerance": absolute weld distance, "steps": [{"step",
    "changed"}, ...] in order, "n_vertices": [before, after], "n_faces": [before, after]}. Raises
    :class:`service.errors.MeshParseError` for faces outside 0..n-1 or arrays of the wrong shape.
    """
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3:
        raise MeshParseError(f"repair needs vertices (n, 3) and faces (m, 3), got {V.shape} and {F.shape}")
    geometry.check_face_indices(F, len(V))
    finite = V[np.isfinite(V).all(axis=1)]
    tolerance = float(policy.weld_tolerance * np.linalg.norm(np.ptp(finite, axis=0))) if len(finite) else 0.0
    log = {"policy": policy.to_dict(), "tolerance": tolerance, "steps": [],
           "n_vertices": [int(len(V)), 0], "n_faces": [int(len(F)), 0]}
    cloud = len(F) == 0
    steps = {
        "weld_exact": lambda V, F: _weld(V, F, 0.0, cloud),
        "weld_tolerance": lambda V, F: _weld(V, F, tolerance, cloud) if tolerance > 0 else (V, F, 0),
        "drop_zero_area_faces": _drop_zero_area,
        "drop_duplicate_faces": _drop_duplicates,
        "split_non_manifold_edges": lambda V, F: _split(V, F, edges_only=True) if policy.split_non_manifold
        else (V, F, 0),
        "split_non_manifold_vertices": lambda V, F: _split(V, F, edges_only=False) if policy.split_non_manifold
        else (V, F, 0),
        "drop_small_components": lambda V, F: _drop_components(V, F, policy.min_component_share),
        "drop_unreferenced_vertices": lambda V, F: (V, F, 0) if cloud else _drop_unreferenced(V, F),
    }
    for name in REPAIR_STEPS:
        V, F, changed = steps[name](V, F) if len(F) or name.startswith("weld") else (V, F, 0)
        log["steps"].append({"step": name, "changed": int(changed)})
    log["n_vertices"][1], log["n_faces"][1] = int(len(V)), int(len(F))
    return V, F, log


def _merge(V: np.ndarray, F: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Merge every vertex i into ``target[i] <= i`` (its group's first vertex); the others are removed."""
    keep = target == np.arange(len(V))
    removed = int(len(V) - np.count_nonzero(keep))
    if removed == 0:
        return V, F, 0
    new_index = np.cumsum(keep) - 1
    return V[keep], new_index[target[F]], removed


def _boundary_vertices(F: np.ndarray, n: int) -> np.ndarray:
    """(n,) bool: vertices on an edge of exactly one face (faces with a repeated corner ignored)."""
    mask = np.zeros(n, dtype=bool)
    proper = F[~geometry.repeated_corners(F)]
    if len(proper):
        edges, _, counts = geometry.edge_table(proper)
        mask[edges[counts == 1].ravel()] = True
    return mask


def _weld(V: np.ndarray, F: np.ndarray, tolerance: float, cloud: bool) -> tuple[np.ndarray, np.ndarray, int]:
    """Weld candidate vertices (boundary ones; all points of a cloud) closer than ``tolerance`` (0: equal)."""
    candidates = np.ones(len(V), dtype=bool) if cloud else _boundary_vertices(F, len(V))
    candidates &= np.isfinite(V).all(axis=1)
    index = np.flatnonzero(candidates)
    if index.size < 2:
        return V, F, 0
    if tolerance == 0.0:
        first, rank = geometry.position_groups(V[index])
        group_first = index[first][rank]  # the first candidate at each candidate's position
    else:
        pairs = cKDTree(V[index]).query_pairs(tolerance, output_type="ndarray")
        if len(pairs) == 0:
            return V, F, 0
        graph = coo_matrix((np.ones(len(pairs), dtype=np.int8), (pairs[:, 0], pairs[:, 1])),
                           shape=(index.size, index.size))
        labels = connected_components(graph, directed=False)[1]
        lowest = np.full(labels.max() + 1, np.iinfo(np.int64).max)
        np.minimum.at(lowest, labels, index)
        group_first = lowest[labels]
    target = np.arange(len(V))
    target[index] = group_first
    return _merge(V, F, target)


def _drop_faces(V: np.ndarray, F: np.ndarray, drop: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    count = int(np.count_nonzero(drop))
    return (V, F, 0) if count == 0 else (V, F[~drop], count)


def _drop_zero_area(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    with np.errstate(invalid="ignore", over="ignore"):
        bad = geometry.zero_area(V, F) | ~np.isfinite(V[F]).all(axis=(1, 2))
    return _drop_faces(V, F, bad)


def _drop_duplicates(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    _, first = np.unique(geometry.sorted_face_keys(F), return_index=True)
    keep = np.zeros(len(F), dtype=bool)
    keep[first] = True
    return _drop_faces(V, F, ~keep)


def _split(V: np.ndarray, F: np.ndarray, *, edges_only: bool) -> tuple[np.ndarray, np.ndarray, int]:
    """Give every fan but the first of the chosen vertices its own copy (see steps 5 and 6)."""
    added = 0
    for _ in range(_MAX_SPLIT_ROUNDS):
        edges, edge_of, counts = geometry.edge_table(F)
        fans = geometry.corner_fans(F, edge_of, counts)
        flat = F.ravel()
        chosen = np.zeros(len(V), dtype=bool)
        if edges_only:
            chosen[edges[counts > 2].ravel()] = True
        else:
            chosen[:] = True
        corners = np.flatnonzero(chosen[flat])
        # (vertex, fan) pairs in corner order: the first pair of each vertex keeps it, every other pair is new
        pair_key = flat[corners] * (3 * len(F)) + fans[corners]
        pairs, first_corner, pair_of = np.unique(pair_key, return_index=True, return_inverse=True)
        pair_vertex = pairs // (3 * len(F))
        order = np.lexsort((corners[first_corner], pair_vertex))  # per vertex, its fans by first corner
        leading = np.ones(order.size, dtype=bool)
        leading[1:] = pair_vertex[order][1:] != pair_vertex[order][:-1]
        extra = order[~leading]
        if extra.size == 0:
            break
        extra = extra[np.argsort(corners[first_corner][extra], kind="stable")]  # new vertices in corner order
        new_id = np.full(pairs.size, -1)
        new_id[extra] = len(V) + np.arange(extra.size)
        moved = new_id[pair_of.ravel()]
        flat = flat.copy()
        flat[corners[moved >= 0]] = moved[moved >= 0]
        V = np.concatenate([V, V[pair_vertex[extra]]])
        F = flat.reshape(-1, 3)
        added += int(extra.size)
        if not edges_only:
            break  # fans of other vertices do not change when a vertex is split
    return V, F, added


def _drop_components(V: np.ndarray, F: np.ndarray, share: float) -> tuple[np.ndarray, np.ndarray, int]:
    if share <= 0:
        return V, F, 0
    count, labels = geometry.vertex_components(F, len(V))
    if count < 2:
        return V, F, 0
    face_label = labels[F[:, 0]]
    areas = np.bincount(face_label, weights=geometry.triangle_areas(V, F), minlength=count)
    small = areas < share * areas.sum()
    small[np.argmax(areas)] = False
    dropped = int(np.count_nonzero(small & (np.bincount(face_label, minlength=count) > 0)))
    if dropped == 0:
        return V, F, 0
    return V, F[~small[face_label]], dropped


def _drop_unreferenced(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    used = np.bincount(F.ravel(), minlength=len(V)) > 0
    removed = int(len(V) - np.count_nonzero(used))
    if removed == 0:
        return V, F, 0
    return V[used], (np.cumsum(used) - 1)[F], removed
