"""Triangle meshes: loading OFF/OBJ/PLY/STL/GLB exactly as stored, and validation for the cotangent Laplacian.

The paper loads meshes "without additional processing", so :func:`load_mesh` keeps vertices and faces in file
order and never merges, splits or drops anything unless ``repair=True`` is asked for. Every defect that would make
the Laplacian undefined or the spectrum meaningless is rejected with its own :mod:`service.errors` class.

Decisions worth knowing:

- STL stores an unindexed triangle soup, so connectivity is recovered by merging vertices with *bitwise equal*
  coordinates (first-occurrence order). That is reading the format, not repair: no tolerance is involved.
- Disconnected meshes are allowed. Each connected component contributes one zero eigenvalue, and
  :func:`service.spectrum.compute_spectrum` drops one zero mode per component (``Spectrum.n_components``).
- trimesh silently triangulates quads and polygons in OFF/OBJ/PLY; :func:`load_mesh` compares the face count
  stored in the file with the triangle count trimesh returns and rejects any difference.
"""

from __future__ import annotations

import io
import os
import re
import warnings
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from service.errors import (
    DegenerateFacesError,
    EmptyFileError,
    FileTooLargeError,
    MeshError,
    MeshParseError,
    NonFiniteCoordinatesError,
    NonTriangularFacesError,
    TooFewVerticesError,
    TooManyVerticesError,
    UnreferencedVerticesError,
    UnsupportedFormatError,
)

SUPPORTED_FORMATS: tuple[str, ...] = ("off", "obj", "ply", "stl", "glb")

# A triangle counts as zero-area when twice its area is below this fraction of its longest edge squared, i.e.
# its smallest angle is below ~1e-12 rad. Real meshes go far lower than a degree (SHREC'11 simplified: 0.2 deg)
# and stay valid; only collinear or coincident corners, where the cotangent blows up, are caught.
DEGENERATE_RELATIVE_AREA = 1e-12


@dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle mesh: ``vertices`` (n, 3) float64 (file units), ``faces`` (m, 3) int64 indices into vertices.

    The arrays are copied and made read-only so that a Mesh can be shared between stages safely.
    """

    vertices: np.ndarray
    faces: np.ndarray
    name: str = ""

    def __post_init__(self) -> None:
        vertices = np.array(self.vertices, dtype=np.float64, order="C")
        faces = np.array(self.faces, dtype=np.int64, order="C")
        vertices.setflags(write=False)
        faces.setflags(write=False)
        object.__setattr__(self, "vertices", vertices)
        object.__setattr__(self, "faces", faces)

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    @cached_property
    def face_areas(self) -> np.ndarray:
        """(m,) triangle areas in file units squared."""
        return triangle_areas(self.vertices, self.faces)

    @property
    def area(self) -> float:
        """Total surface area (file units squared)."""
        return float(self.face_areas.sum())

    @cached_property
    def component_labels(self) -> np.ndarray:
        """(n,) connected-component index of every vertex (components joined by shared face vertices)."""
        return vertex_components(self.faces, self.n_vertices)[1]

    @property
    def n_components(self) -> int:
        """Number of connected components (isolated vertices count as their own component)."""
        return int(self.component_labels.max()) + 1 if self.n_vertices else 0


def triangle_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m,) areas of the triangles ``faces`` (m, 3) over ``vertices`` (n, 3)."""
    v0, v1, v2 = (vertices[faces[:, i]] for i in range(3))
    return 0.5 * np.linalg.norm(np.cross(v1 - v0, v2 - v0), axis=1)


def vertex_components(faces: np.ndarray, n_vertices: int) -> tuple[int, np.ndarray]:
    """Connected components of the vertex graph: (count, labels (n,)).

    Built from the faces rather than from the Laplacian, whose cotangent weights can cancel to exactly zero.
    """
    rows = faces[:, [0, 1, 2]].ravel()
    cols = faces[:, [1, 2, 0]].ravel()
    graph = sp.coo_matrix((np.ones(rows.size, dtype=np.int8), (rows, cols)), shape=(n_vertices, n_vertices))
    count, labels = connected_components(graph, directed=False)
    return int(count), labels.astype(np.int64)


def validate_mesh(vertices: np.ndarray, faces: np.ndarray, *, min_vertices: int | None = None) -> None:
    """Raise the matching :class:`service.errors.MeshError` if the mesh cannot carry a cotangent Laplacian.

    ``vertices`` (n, 3) float, ``faces`` (m, 3) int. ``min_vertices`` is usually K + 1 (K eigenpairs plus the
    constant mode). Disconnected meshes pass (see the module docstring).
    """
    vertices = np.asarray(vertices)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise MeshParseError(f"vertices must have shape (n, 3), got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[0] == 0:
        raise MeshParseError(f"the mesh has no faces (faces array of shape {faces.shape})")
    if faces.shape[1] != 3:
        raise NonTriangularFacesError(f"faces have {faces.shape[1]} vertices each; only triangles are supported")
    n = vertices.shape[0]
    if not np.issubdtype(faces.dtype, np.integer):
        raise MeshParseError(f"face indices must be integers, got dtype {faces.dtype}")
    _check_face_indices(faces, n)
    if min_vertices is not None and n < min_vertices:
        raise TooFewVerticesError(f"the mesh has {n} vertices; at least {min_vertices} are needed (K + 1)")

    finite = np.isfinite(vertices).all(axis=1)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        raise NonFiniteCoordinatesError(
            f"{bad.size} vertices have NaN or infinite coordinates (first: vertex {int(bad[0])})"
        )

    repeated = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 2] == faces[:, 0])
    if repeated.any():
        bad = np.flatnonzero(repeated)
        raise DegenerateFacesError(
            f"{bad.size} faces repeat a vertex index (first: face {int(bad[0])} = {faces[bad[0]].tolist()}); "
            "their cotangent weights are undefined (load with repair=True to drop them)"
        )
    degenerate = _zero_area(vertices, faces)
    if degenerate.any():
        bad = np.flatnonzero(degenerate)
        raise DegenerateFacesError(
            f"{bad.size} faces have zero area (first: face {int(bad[0])} = {faces[bad[0]].tolist()}); "
            "their cotangent weights are undefined (load with repair=True to drop them)"
        )

    used = np.bincount(faces.ravel(), minlength=n) > 0
    if not used.all():
        bad = np.flatnonzero(~used)
        raise UnreferencedVerticesError(
            f"{bad.size} vertices belong to no face (first: vertex {int(bad[0])}); they would add spurious zero "
            "modes (load with repair=True to drop them)"
        )


def _check_face_indices(faces: np.ndarray, n: int) -> None:
    """MeshParseError naming the first face whose indices are outside 0..n-1."""
    if faces.size and (faces.min() < 0 or faces.max() >= n):
        bad = int(np.flatnonzero((faces < 0).any(axis=1) | (faces >= n).any(axis=1))[0])
        raise MeshParseError(
            f"face {bad} references vertex {faces[bad].tolist()} but the mesh has {n} vertices (0..{n - 1})"
        )


def _zero_area(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m,) bool: triangles whose area is zero relative to their size (see ``DEGENERATE_RELATIVE_AREA``)."""
    v0, v1, v2 = (vertices[faces[:, i]] for i in range(3))
    twice_area = np.linalg.norm(np.cross(v1 - v0, v2 - v0), axis=1)
    longest_sq = np.maximum.reduce([((v1 - v0) ** 2).sum(1), ((v2 - v1) ** 2).sum(1), ((v0 - v2) ** 2).sum(1)])
    return twice_area <= DEGENERATE_RELATIVE_AREA * longest_sq


def repair_mesh(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Opt-in clean-up: merge exactly duplicate vertices, drop degenerate faces, then unreferenced vertices.

    Returns new (vertices (n', 3), faces (m', 3)); surviving vertices keep their relative order.
    """
    vertices, faces = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    _check_face_indices(faces, len(vertices))  # indexing with an out-of-range face would be an IndexError
    vertices, faces = _merge_identical_vertices(vertices, faces)
    finite_faces = np.isfinite(vertices[faces]).all(axis=(1, 2))
    faces = faces[finite_faces]
    repeated = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 2] == faces[:, 0])
    faces = faces[~repeated]
    faces = faces[~_zero_area(vertices, faces)]
    used = np.bincount(faces.ravel(), minlength=len(vertices)) > 0
    new_index = np.cumsum(used) - 1
    return vertices[used], new_index[faces]


def _merge_identical_vertices(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices with bitwise-equal coordinates, keeping first-occurrence order."""
    _, first, inverse = np.unique(vertices, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.ravel()
    order = np.argsort(first, kind="stable")  # unique rows sorted by where they first appear
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return vertices[first[order]], rank[inverse][faces]


def load_mesh(
    source: str | os.PathLike | bytes,
    *,
    fmt: str | None = None,
    name: str | None = None,
    repair: bool = False,
    max_bytes: int | None = None,
    max_vertices: int | None = None,
    min_vertices: int | None = None,
) -> Mesh:
    """Load a triangle mesh from a path or from bytes and validate it.

    ``source``: a path (format from its extension unless ``fmt`` is given) or the file's bytes (``fmt`` required,
    one of :data:`SUPPORTED_FORMATS`). ``repair=True`` merges duplicate vertices and drops degenerate faces and
    unreferenced vertices before validation. ``max_bytes`` / ``max_vertices`` / ``min_vertices`` bound the input.
    Raises a :class:`service.errors.MeshError` subclass naming the exact problem.
    """
    if isinstance(source, (bytes, bytearray, memoryview)):
        if fmt is None:
            raise UnsupportedFormatError(f"fmt is required for bytes input: one of {', '.join(SUPPORTED_FORMATS)}")
        data = bytes(source)
        label = name or ""
    else:
        path = Path(source)
        fmt = fmt or path.suffix.lstrip(".")
        label = name if name is not None else path.stem
        if not path.is_file():
            raise MeshParseError(f"{path}: no such file")
        if max_bytes is not None and path.stat().st_size > max_bytes:
            raise FileTooLargeError(f"{path.name}: {path.stat().st_size} bytes exceeds the limit of {max_bytes}")
        data = path.read_bytes()
    fmt = fmt.lower().lstrip(".")
    if fmt not in SUPPORTED_FORMATS:
        raise UnsupportedFormatError(f"unsupported mesh format {fmt!r}: expected one of {', '.join(SUPPORTED_FORMATS)}")
    if max_bytes is not None and len(data) > max_bytes:
        raise FileTooLargeError(f"{len(data)} bytes exceeds the limit of {max_bytes}")
    if not data.strip():
        raise EmptyFileError("the file is empty" if not data else "the file contains only whitespace")

    vertices, faces = _parse(data, fmt)
    if repair:
        vertices, faces = repair_mesh(vertices, faces)
    if max_vertices is not None and len(vertices) > max_vertices:
        raise TooManyVerticesError(f"the mesh has {len(vertices)} vertices; the limit is {max_vertices}")
    validate_mesh(vertices, faces, min_vertices=min_vertices)
    return Mesh(vertices, faces, name=label)


def _parse(data: bytes, fmt: str) -> tuple[np.ndarray, np.ndarray]:
    """trimesh parse with no processing; returns raw (vertices, faces) after the format-specific checks."""
    if fmt == "off":
        plain = _parse_plain_off(data)
        if plain is not None:
            return plain
    import trimesh  # heavy import, only where meshes are actually read

    try:
        loaded = trimesh.load(io.BytesIO(data), file_type=fmt, process=False, maintain_order=True)
    except MeshError:
        raise
    except Exception as exc:  # trimesh raises anything from ValueError to struct.error on bad bytes
        raise MeshParseError(f"cannot parse the file as {fmt.upper()}: {type(exc).__name__}: {exc}") from exc

    if isinstance(loaded, trimesh.Scene):
        # GLB (and empty OBJ/STL parses) come back as scenes: place every mesh by its node transform, then stack
        meshes = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
        if not meshes:
            raise MeshParseError(f"no triangle geometry found in the {fmt.upper()} data")
        loaded = meshes[0] if len(meshes) == 1 else trimesh.util.concatenate(meshes)
    if not isinstance(loaded, trimesh.Trimesh):
        raise MeshParseError(f"the {fmt.upper()} data holds a {type(loaded).__name__}, not a triangle mesh")
    vertices = np.asarray(loaded.vertices, dtype=np.float64)
    faces = np.asarray(loaded.faces, dtype=np.int64).reshape(-1, 3)
    if len(vertices) == 0 or len(faces) == 0:
        raise MeshParseError(
            f"no {'vertices' if len(vertices) == 0 else 'faces'} could be read from the {fmt.upper()} data"
        )

    stored = _stored_face_count(data, fmt, loaded)
    if stored is not None and stored != len(faces):
        raise NonTriangularFacesError(
            f"the file stores {stored} faces but they make {len(faces)} triangles: some faces are quads or "
            "polygons (or have fewer than 3 corners); only triangle meshes are supported"
        )
    if fmt == "obj":
        stored_vertices = len(_OBJ_VERTEX.findall(data))
        if stored_vertices > len(vertices):  # trimesh drops unreferenced OBJ vertices when texture indices exist
            raise UnreferencedVerticesError(
                f"the file stores {stored_vertices} vertices but only {len(vertices)} belong to a face"
            )
    if fmt == "stl":
        vertices, faces = _merge_identical_vertices(vertices, faces)
    return vertices, faces


def _parse_plain_off(data: bytes) -> tuple[np.ndarray, np.ndarray] | None:
    """(vertices (n, 3), faces (m, 3)) of an OFF file in its plainest layout, parsed by NumPy; else None.

    The layout: an ``OFF`` line, a counts line (n m [edges]), n lines of exactly 3 numbers, m lines of exactly
    ``3 i j k``, no comment and no blank line. Anything else (comments, COFF colours, polygons, extra columns)
    returns None and goes to trimesh. For this layout trimesh reads the same numbers (its vertices are the first
    3 tokens of each vertex line, its faces the tokens after the count), so the arrays are identical; parsing
    a FAUST-5k file takes ~7 ms instead of trimesh's ~28 ms (pure-Python splitting of every line).
    """
    if b"#" in data:
        return None
    lines = data.split(b"\n", 2)
    if len(lines) < 3 or lines[0].strip() != b"OFF":
        return None
    counts = lines[1].split()
    if len(counts) not in (2, 3) or not all(c.isdigit() for c in counts):
        return None
    n, m = int(counts[0]), int(counts[1])
    if n < 1 or m < 1:
        return None
    parts = lines[2].split(b"\n", n)
    if len(parts) != n + 1:
        return None
    vertex_block, face_block = b"\n".join(parts[:n]), parts[n].rstrip()
    if not (np.all(_tokens_per_line(vertex_block) == 3) and np.all(_tokens_per_line(face_block) == 4)):
        return None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)  # older NumPy warns and stops at a bad token
            vertices = np.fromstring(vertex_block, dtype=np.float64, sep=" ")
            faces = np.fromstring(face_block, dtype=np.int64, sep=" ")
    except ValueError:  # a token that is not a number: trimesh gives the error
        return None
    if vertices.size != 3 * n or faces.size != 4 * m:
        return None
    faces = faces.reshape(m, 4)
    if not np.all(faces[:, 0] == 3):
        return None
    return vertices.reshape(n, 3), np.ascontiguousarray(faces[:, 1:])


def _tokens_per_line(block: bytes) -> np.ndarray:
    """(lines,) number of whitespace-separated tokens on each ``\\n``-separated line of ``block``.

    Bytes <= 32 count as separators (the whitespace characters and control characters, which no number holds)."""
    raw = np.frombuffer(block, dtype=np.uint8)
    if raw.size == 0 or raw[-1] == ord("\n"):
        return np.zeros(1, dtype=np.intp)  # an empty (last) line
    blank = raw <= 32
    starts = ~blank
    starts[1:] &= blank[:-1]  # first byte of every token
    return np.add.reduceat(starts, np.concatenate([[0], np.flatnonzero(raw == ord("\n")) + 1]), dtype=np.intp)


_OBJ_FACE = re.compile(rb"^[ \t]*f[ \t]", re.MULTILINE)
_OBJ_VERTEX = re.compile(rb"^[ \t]*v[ \t]", re.MULTILINE)
_OFF_COMMENT = re.compile(rb"#[^\n]*")


def _stored_face_count(data: bytes, fmt: str, loaded) -> int | None:
    """Number of face records in the raw file (OFF header, OBJ ``f`` lines, PLY face element), else None."""
    if fmt == "obj":
        return len(_OBJ_FACE.findall(data))
    if fmt == "ply":
        raw = loaded.metadata.get("_ply_raw", {})
        face = raw.get("face")
        return int(face["length"]) if face is not None else None
    if fmt == "off":
        tokens = _OFF_COMMENT.sub(b"", data[:4096]).split()
        if tokens and tokens[0].endswith(b"OFF"):
            try:
                return int(tokens[2])
            except (IndexError, ValueError):
                return None
    return None
