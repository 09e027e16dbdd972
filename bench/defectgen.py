"""Seeded mesh defects of real collections (issue 24), for the defect benchmark and the tests.

``apply_defect(vertices, faces, kind, rng) -> (vertices, faces)`` applies ONE defect of ``kind`` (one of
:data:`DEFECT_KINDS`) to a clean mesh, with every random choice drawn from ``rng`` (a ``numpy.random.Generator``);
``write_mesh(path, V, F, fmt)`` writes the result exactly (float64 coordinates as ``repr`` text, so a file read
back gives the same arrays). :data:`DEFECT_FORMATS` is the format each kind is written in (a soup as OFF with
its duplicated vertices, never STL: an STL reader welds bitwise-equal vertices; a point cloud as XYZ).

Kinds (``restorable``: :data:`RESTORABLE` lists those the default repair undoes exactly):

- ``debris``: a second, small component (the fan of a random vertex, scaled by 0.5, moved outside the bounding
  box), appended.
- ``soup``: every face with its own three vertices (an unwelded export), in face order.
- ``point_cloud``: the vertices only, no faces; below ``POINT_CLOUD_MIN`` (2,000) points, area-uniform samples of
  the surface are appended up to it.
- ``zero_area_sliver``: a collinear triangle (a, midpoint of a-b, b) on a random edge, the midpoint appended.
- ``unreferenced_vertex``: one vertex of no face inside the bounding box, appended.
- ``crack``: a random vertex split in two: the faces of half of its fan (by angle around the vertex normal) use
  an appended copy at the same position, which opens a slit.
- ``fin``: a triangle on an existing edge, its third (appended) vertex lifted off the surface by half the edge
  length: a non-manifold edge (area a quarter of the edge length squared: at most 0.98 % of a SHREC'11 mesh's
  area with seed = mesh index, so the default repair's 1 % component policy drops every one; a fin of the
  full edge length exceeded 1 % on 11 of the 600, which repair then keeps as a component of their own).
- ``duplicated_face``: a random face appended a second time.
- ``hole``: a random vertex and its fan of faces removed (one boundary loop).
- ``flipped_faces``: 5 % of the faces (at least one) with reversed orientation.
- ``vertex_noise``: Gaussian noise of 5 % of the mean edge length on every coordinate.
- ``remesh``: a different triangulation of the same vertices: 20 % of the interior edges flipped (where both
  new triangles are proper and the edge does not exist yet).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

DEFECT_KINDS: tuple[str, ...] = ("debris", "soup", "point_cloud", "zero_area_sliver", "unreferenced_vertex", "crack",
                                 "fin", "duplicated_face", "hole", "flipped_faces", "vertex_noise", "remesh")
# the kinds the default repair (service.repair.DEFAULT_REPAIR) restores to the clean mesh exactly (a soup: up to
# a permutation of the vertices)
RESTORABLE: tuple[str, ...] = ("debris", "soup", "zero_area_sliver", "unreferenced_vertex", "crack", "fin",
                               "duplicated_face")
DEFECT_FORMATS: dict[str, str] = {kind: "off" for kind in DEFECT_KINDS} | {"point_cloud": "xyz"}
POINT_CLOUD_MIN = 2000
WRITE_FORMATS = ("off", "ply", "obj", "stl", "xyz")


def apply_defect(vertices: np.ndarray, faces: np.ndarray, kind: str,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (n', 3) float64, faces (m', 3) int64) of the clean mesh with one defect of ``kind``."""
    if kind not in DEFECT_KINDS:
        raise ValueError(f"unknown defect kind {kind!r}: expected one of {', '.join(DEFECT_KINDS)}")
    V = np.array(vertices, dtype=np.float64)
    F = np.array(faces, dtype=np.int64)
    return _KINDS[kind](V, F, rng)


def _fan(F: np.ndarray, v: int) -> np.ndarray:
    return np.flatnonzero((F == v).any(axis=1))


def _normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    return np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])


def _diagonal(V: np.ndarray) -> float:
    return float(np.linalg.norm(np.ptp(V, axis=0)))


def _debris(V, F, rng):
    fan = F[_fan(F, int(rng.integers(len(V))))]
    used, local = np.unique(fan, return_inverse=True)
    piece = V[used]
    piece = (piece - piece.mean(axis=0)) * 0.5
    direction = rng.standard_normal(3)
    piece += V.mean(axis=0) + direction / np.linalg.norm(direction) * 0.75 * _diagonal(V)
    return np.vstack([V, piece]), np.vstack([F, local.reshape(-1, 3) + len(V)])


def _soup(V, F, rng):
    return V[F].reshape(-1, 3), np.arange(3 * len(F), dtype=np.int64).reshape(-1, 3)


def _point_cloud(V, F, rng):
    if len(V) >= POINT_CLOUD_MIN:
        return V, np.empty((0, 3), dtype=np.int64)
    count = POINT_CLOUD_MIN - len(V)
    areas = np.linalg.norm(_normals(V, F), axis=1)
    chosen = rng.choice(len(F), size=count, p=areas / areas.sum())
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    w = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)  # uniform barycentric coordinates
    samples = np.einsum("ij,ijk->ik", w, V[F[chosen]])
    return np.vstack([V, samples]), np.empty((0, 3), dtype=np.int64)


def _random_edge(F, rng):
    f = int(rng.integers(len(F)))
    c = int(rng.integers(3))
    return int(F[f, c]), int(F[f, (c + 1) % 3]), f


def _sliver(V, F, rng):
    a, b, _ = _random_edge(F, rng)
    mid = 0.5 * (V[a] + V[b])
    return np.vstack([V, mid]), np.vstack([F, [[a, len(V), b]]])


def _unreferenced(V, F, rng):
    low, high = V.min(axis=0), V.max(axis=0)
    return np.vstack([V, low + rng.random(3) * (high - low)]), F


def _crack(V, F, rng):
    for _ in range(100):
        v = int(rng.integers(len(V)))
        fan = _fan(F, v)
        if fan.size >= 4:
            break
    normal = _normals(V, F[fan]).sum(axis=0)
    normal /= np.linalg.norm(normal)
    axis_u = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
    axis_u /= np.linalg.norm(axis_u)
    axis_w = np.cross(normal, axis_u)
    offsets = V[F[fan]].mean(axis=1) - V[v]
    angle = np.arctan2(offsets @ axis_w, offsets @ axis_u)
    start = rng.uniform(-np.pi, np.pi)
    half = fan[np.mod(angle - start, 2 * np.pi) < np.pi]
    if half.size in (0, fan.size):
        half = fan[: fan.size // 2]
    F = F.copy()
    rows = F[half]
    rows[rows == v] = len(V)
    F[half] = rows
    return np.vstack([V, V[v]]), F


def _fin(V, F, rng):
    a, b, f = _random_edge(F, rng)
    normal = _normals(V, F[[f]])[0]
    length = np.linalg.norm(V[b] - V[a])
    tip = 0.5 * (V[a] + V[b]) + normal / np.linalg.norm(normal) * 0.5 * length  # a flap of half the edge
    return np.vstack([V, tip]), np.vstack([F, [[a, b, len(V)]]])


def _duplicated(V, F, rng):
    return V, np.vstack([F, F[[int(rng.integers(len(F)))]]])


def _hole(V, F, rng):
    v = int(rng.integers(len(V)))
    F = np.delete(F, _fan(F, v), axis=0)
    keep = np.ones(len(V), dtype=bool)
    keep[v] = False
    return V[keep], (np.cumsum(keep) - 1)[F]


def _flipped(V, F, rng):
    count = max(1, int(round(0.05 * len(F))))
    chosen = rng.choice(len(F), size=count, replace=False)
    F = F.copy()
    F[chosen] = F[chosen][:, [0, 2, 1]]
    return V, F


def _noise(V, F, rng):
    edges = np.linalg.norm(V[F] - V[F[:, [1, 2, 0]]], axis=2)
    return V + rng.normal(scale=0.05 * float(edges.mean()), size=V.shape), F


def _remesh(V, F, rng):
    """Flip 20 % of the interior edges, one at a time in random order, each only if still valid."""
    F = F.copy()
    a, b = F.ravel(), F[:, [1, 2, 0]].ravel()
    key = np.minimum(a, b) * len(V) + np.maximum(a, b)
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    pairs = np.flatnonzero((sorted_key[1:] == sorted_key[:-1])
                           & np.r_[True, sorted_key[1:-1] != sorted_key[:-2]]
                           & np.r_[sorted_key[2:] != sorted_key[1:-1], True])
    existing = set(key.tolist())
    touched = np.zeros(len(F), dtype=bool)
    target = int(0.2 * pairs.size)
    flipped = 0
    for p in rng.permutation(pairs):
        if flipped >= target:
            break
        f, g = order[p] // 3, order[p + 1] // 3
        if touched[f] or touched[g]:
            continue
        new = _flip(V, F[f], F[g])
        if new is None:
            continue
        c, d = int(new[0][2]), int(new[1][2])
        edge = min(c, d) * len(V) + max(c, d)
        if edge in existing:
            continue
        existing.add(edge)
        F[f], F[g] = new
        touched[f] = touched[g] = True
        flipped += 1
    return V, F


def _flip(V, f, g):
    """The two triangles of the flipped shared edge of faces f, g (same orientation), or None if improper."""
    shared = [x for x in f if x in g]
    if len(shared) != 2:
        return None
    c = int([x for x in f if x not in shared][0])
    d = int([x for x in g if x not in shared][0])
    i = list(f).index(c)
    p, q = int(f[(i + 1) % 3]), int(f[(i + 2) % 3])  # f = (c, p, q): the shared edge runs p -> q
    new_f, new_g = np.array([c, p, d]), np.array([d, q, c])
    old = _normals(V, np.array([f, g])).sum(axis=0)
    normals = _normals(V, np.array([new_f, new_g]))
    area = np.linalg.norm(normals, axis=1)
    if np.any(area <= 1e-3 * np.linalg.norm(old)) or np.any(normals @ old <= 0):
        return None
    return new_f, new_g


_KINDS = {"debris": _debris, "soup": _soup, "point_cloud": _point_cloud, "zero_area_sliver": _sliver,
          "unreferenced_vertex": _unreferenced, "crack": _crack, "fin": _fin, "duplicated_face": _duplicated,
          "hole": _hole, "flipped_faces": _flipped, "vertex_noise": _noise, "remesh": _remesh}


def write_mesh(path: str | Path, vertices: np.ndarray, faces: np.ndarray, fmt: str | None = None) -> Path:
    """Write (vertices (n, 3), faces (m, 3)) exactly as given (no welding, no reordering) as OFF, PLY (ASCII),
    OBJ, STL (binary float32: welds on reading, so not for soups) or XYZ (vertices only); ``fmt`` defaults to
    the path's extension. Coordinates are written as ``repr`` floats, so reading gives the same float64 arrays
    (STL excepted). Returns the path."""
    path = Path(path)
    fmt = (fmt or path.suffix.lstrip(".")).lower()
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    points = "\n".join(" ".join(repr(float(x)) for x in row) for row in V.tolist())
    triangles = "\n".join(" ".join(str(int(i)) for i in row) for row in F.tolist())
    if fmt == "off":
        text = f"OFF\n{len(V)} {len(F)} 0\n{points}\n" + "".join(f"3 {line}\n" for line in triangles.splitlines())
    elif fmt == "ply":
        header = (f"ply\nformat ascii 1.0\nelement vertex {len(V)}\nproperty double x\nproperty double y\n"
                  f"property double z\n")
        if len(F):
            header += f"element face {len(F)}\nproperty list uchar int vertex_indices\n"
        text = header + f"end_header\n{points}\n" + "".join(f"3 {line}\n" for line in triangles.splitlines())
    elif fmt == "obj":
        text = "".join(f"v {line}\n" for line in points.splitlines()) + "".join(
            "f " + " ".join(str(int(i) + 1) for i in row) + "\n" for row in F.tolist())
    elif fmt == "xyz":
        text = points + "\n"
    elif fmt == "stl":
        path.write_bytes(_stl_bytes(V, F))
        return path
    else:
        raise ValueError(f"cannot write {fmt!r}: one of {', '.join(WRITE_FORMATS)}")
    path.write_text(text)
    return path


def _stl_bytes(V: np.ndarray, F: np.ndarray) -> bytes:
    record = np.dtype([("normal", "<f4", 3), ("corners", "<f4", (3, 3)), ("attr", "<u2")])
    data = np.zeros(len(F), dtype=record)
    normals = _normals(V, F)
    norms = np.linalg.norm(normals, axis=1, keepdims=True)
    data["normal"] = np.divide(normals, norms, out=np.zeros_like(normals), where=norms > 0)
    data["corners"] = V[F]
    return b"\0" * 80 + np.uint32(len(F)).tobytes() + data.tobytes()
