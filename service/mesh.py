"""Triangle meshes and point clouds: loading OFF/OBJ/PLY/STL/GLB/XYZ exactly as stored, validation for the Laplacian.

The paper loads meshes "without additional processing", so :func:`load_mesh` keeps vertices and faces in file
order and never merges, splits or drops anything unless a repair is asked for (``repair=True`` or a
:class:`service.repair.RepairPolicy`; ``--repair`` on the CLI, ``repair=true`` on the API). Every defect that would
make the Laplacian undefined or the spectrum meaningless is rejected with its own :mod:`service.errors` class,
whose message names the remedy. :func:`read_mesh_file` (the arrays as stored) + :func:`prepare_mesh` (repair and
validation) are the two halves of :func:`load_mesh`; the pipeline measures the quality between them.

Decisions worth knowing:

- STL stores an unindexed triangle soup, so connectivity is recovered by merging vertices with *bitwise equal*
  coordinates (first-occurrence order). That is reading the format, not repair: no tolerance is involved.
- Disconnected meshes are allowed. Each connected component contributes one zero eigenvalue, and
  :func:`service.spectrum.compute_spectrum` drops one zero mode per component (``Spectrum.n_components``).
- A triangle soup (faces that share almost no vertex, an unwelded export) is refused (``mesh_soup``): its
  Laplacian knows no neighbours. Repair welds it.
- A point cloud (PLY/OFF with vertices only, XYZ) loads as a Mesh with zero faces for ``laplacian="robust"`` only;
  with the cotangent Laplacian it is refused (``mesh_point_cloud``) with that remedy.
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

from service.errors import (
    CoincidentPointsError,
    DegenerateFacesError,
    DegeneratePointCloudError,
    EmptyFileError,
    FileTooLargeError,
    MeshError,
    MeshParseError,
    NonFiniteCoordinatesError,
    NonTriangularFacesError,
    PointCloudError,
    RepairEmptiedMeshError,
    TooFewVerticesError,
    TooManyVerticesError,
    TriangleSoupError,
    UnreferencedVerticesError,
    UnsupportedFormatError,
)
from service.geometry import (  # noqa: F401  (triangle_areas, vertex_components: public names of this module)
    DEGENERATE_RELATIVE_AREA,
    check_face_indices,
    merge_identical_vertices,
    position_groups,
    repeated_corners,
    triangle_areas,
    vertex_components,
    zero_area,
)
from service.laplacian import check_laplacian
from service.quality import SOUP_SHARED_SHARE
from service.repair import DEFAULT_REPAIR, RepairPolicy, repair_mesh_arrays, resolve_policy

SUPPORTED_FORMATS: tuple[str, ...] = ("off", "obj", "ply", "stl", "glb", "xyz")
# Formats that can hold triangles, and those that can hold a point cloud (vertices only; XYZ holds nothing else).
MESH_FORMATS: tuple[str, ...] = ("off", "obj", "ply", "stl", "glb")
POINT_CLOUD_FORMATS: tuple[str, ...] = ("ply", "off", "xyz")

# The remedy every refusal that repair can lift names (the CLI flag and the API form field).
REPAIR_REMEDY = "repair it with --repair (CLI) or the form field repair=true (API)"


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
        return len(self.vertices)

    @property
    def n_faces(self) -> int:
        return len(self.faces)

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


def validate_mesh(vertices: np.ndarray, faces: np.ndarray, *, min_vertices: int | None = None,
                  laplacian: str = "cotan") -> None:
    """Raise the matching :class:`service.errors.MeshError` if the mesh cannot carry the ``laplacian``.

    ``vertices`` (n, 3) float, ``faces`` (m, 3) int. ``min_vertices`` is usually K + 1 (K eigenpairs plus the
    constant mode). Disconnected meshes pass (see the module docstring). No faces at all (a point cloud) passes
    only with ``laplacian="robust"``; a triangle soup never does (its faces share no vertex: weld it first).
    """
    vertices = np.asarray(vertices)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise MeshParseError(f"vertices must have shape (n, 3), got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[0] == 0:
        _validate_point_cloud(vertices, laplacian, min_vertices)
        return
    if faces.shape[1] != 3:
        raise NonTriangularFacesError(f"faces have {faces.shape[1]} vertices each; only triangles are supported: "
                                      "triangulate the mesh before uploading it")
    n = vertices.shape[0]
    if not np.issubdtype(faces.dtype, np.integer):
        raise MeshParseError(f"face indices must be integers, got dtype {faces.dtype}")
    check_face_indices(faces, n)
    if min_vertices is not None and n < min_vertices:
        raise TooFewVerticesError(f"the mesh has {n} vertices; at least {min_vertices} are needed (K + 1): use a "
                                  "finer mesh or a smaller K (--K)")
    _check_finite(vertices)
    repeated = repeated_corners(faces)
    if repeated.any():
        bad = np.flatnonzero(repeated)
        raise DegenerateFacesError(
            f"{bad.size} faces repeat a vertex index (first: face {int(bad[0])} = {faces[bad[0]].tolist()}); "
            f"their cotangent weights are undefined: {REPAIR_REMEDY}, which drops them"
        )
    degenerate = zero_area(vertices, faces)
    if degenerate.any():
        bad = np.flatnonzero(degenerate)
        raise DegenerateFacesError(
            f"{bad.size} faces have zero area (first: face {int(bad[0])} = {faces[bad[0]].tolist()}); "
            f"their cotangent weights are undefined: {REPAIR_REMEDY}, which drops them"
        )
    uses = np.bincount(faces.ravel(), minlength=n)
    if not uses.all():
        bad = np.flatnonzero(uses == 0)
        raise UnreferencedVerticesError(
            f"{bad.size} vertices belong to no face (first: vertex {int(bad[0])}); they would add spurious zero "
            f"modes: {REPAIR_REMEDY}, which drops them"
        )
    if len(faces) >= 2 and np.count_nonzero(uses >= 2) <= SOUP_SHARED_SHARE * n:
        raise TriangleSoupError(
            f"the {len(faces)} faces share almost no vertex ({np.count_nonzero(uses >= 2)} of {n} vertices belong "
            f"to two faces or more): a triangle soup, whose Laplacian knows no neighbours; {REPAIR_REMEDY}, which "
            "welds coincident vertices first"
        )


def _check_finite(vertices: np.ndarray) -> None:
    finite = np.isfinite(vertices).all(axis=1)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        raise NonFiniteCoordinatesError(
            f"{bad.size} vertices have NaN or infinite coordinates (first: vertex {int(bad[0])}): {REPAIR_REMEDY}, "
            "which drops the faces that use them (a point cloud: remove those points)"
        )


def _validate_point_cloud(vertices: np.ndarray, laplacian: str, min_vertices: int | None) -> None:
    """A file of vertices only: accepted for the robust Laplacian, refused with the remedy for the cotangent."""
    n = vertices.shape[0]
    if laplacian != "robust":
        raise PointCloudError(
            f"the file holds {n} points and no faces (a point cloud): the cotangent Laplacian needs triangles; "
            "compute it with the robust Laplacian, --laplacian robust (CLI) or the form field laplacian=robust (API)"
        )
    if min_vertices is not None and n < min_vertices:
        raise TooFewVerticesError(f"the point cloud has {n} points; at least {min_vertices} are needed (K + 1): "
                                  "use a denser cloud or a smaller K (--K)")
    _check_finite(vertices)
    centred = vertices - vertices.mean(axis=0)
    spread = np.linalg.svd(centred, compute_uv=False) if n >= 3 else np.zeros(3)
    if not spread[1] > 1e-9 * spread[0]:
        raise DegeneratePointCloudError(
            f"the {n} points lie on {'one point' if not spread[0] > 0 else 'one line'}: they sample no surface, and "
            "no Laplacian of a surface exists for them; check the file")
    coincident = _coincident_points(vertices)
    if coincident:
        # zero distances between neighbours make the point cloud Laplacian's weights blow up (an ill-posed solve)
        raise CoincidentPointsError(
            f"{coincident} of the {n} points repeat another point exactly: {REPAIR_REMEDY}, which welds them")


def _coincident_points(vertices: np.ndarray) -> int:
    first, _ = position_groups(vertices)
    return int(len(vertices) - first.size)


def repair_mesh(vertices: np.ndarray, faces: np.ndarray,
                policy: RepairPolicy = DEFAULT_REPAIR) -> tuple[np.ndarray, np.ndarray]:
    """Opt-in clean-up, :func:`service.repair.repair_mesh_arrays` without its log: (vertices (n', 3), faces (m', 3))."""
    vertices, faces, _ = repair_mesh_arrays(vertices, faces, policy)
    return vertices, faces


def read_mesh_file(source: str | os.PathLike | bytes, *, fmt: str | None = None, name: str | None = None,
                   max_bytes: int | None = None) -> tuple[np.ndarray, np.ndarray, str]:
    """The arrays of a mesh file exactly as stored, unvalidated: (vertices (n, 3) float64, faces (m, 3) int64, the
    mesh's name). m is 0 for a point cloud (PLY/OFF with vertices only, XYZ). Raises the file-level
    :class:`service.errors.MeshError` subclasses (empty, too large, unsupported format, unparsable)."""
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
    return vertices, faces, label


def prepare_mesh(vertices: np.ndarray, faces: np.ndarray, *, name: str = "",
                 repair: RepairPolicy | bool | None = None, laplacian: str = "cotan",
                 max_vertices: int | None = None, min_vertices: int | None = None) -> tuple[Mesh, dict | None]:
    """Repair (when asked: a :class:`service.repair.RepairPolicy`, ``True`` for the default one) and validate
    stored arrays for ``laplacian``: (Mesh, the repair log or None)."""
    check_laplacian(laplacian)
    policy = resolve_policy(repair)
    log = None
    if policy is not None:
        before = len(faces)
        vertices, faces, log = repair_mesh_arrays(vertices, faces, policy)
        if before and not len(faces):
            raise RepairEmptiedMeshError(
                f"repair dropped all {before} faces (every one degenerate, duplicated or in a dropped component); "
                "nothing is left to compute: check the file, or repair with a smaller min_component_share")
    if max_vertices is not None and len(vertices) > max_vertices:
        raise TooManyVerticesError(f"the mesh has {len(vertices)} vertices; the limit is {max_vertices}: "
                                   "simplify it before uploading")
    validate_mesh(vertices, faces, min_vertices=min_vertices, laplacian=laplacian)
    return Mesh(vertices, faces, name=name), log


def load_mesh(
    source: str | os.PathLike | bytes,
    *,
    fmt: str | None = None,
    name: str | None = None,
    repair: RepairPolicy | bool | None = False,
    laplacian: str = "cotan",
    max_bytes: int | None = None,
    max_vertices: int | None = None,
    min_vertices: int | None = None,
) -> Mesh:
    """Load a triangle mesh (or, with ``laplacian="robust"``, a point cloud) from a path or bytes and validate it.

    ``source``: a path (format from its extension unless ``fmt`` is given) or the file's bytes (``fmt`` required,
    one of :data:`SUPPORTED_FORMATS`). ``repair``: a :class:`service.repair.RepairPolicy` (``True``: the default
    one) applied before validation (:mod:`service.repair`). ``max_bytes`` / ``max_vertices`` / ``min_vertices``
    bound the input. Raises a :class:`service.errors.MeshError` subclass naming the exact problem and its remedy.
    """
    vertices, faces, label = read_mesh_file(source, fmt=fmt, name=name, max_bytes=max_bytes)
    return prepare_mesh(vertices, faces, name=label, repair=repair, laplacian=laplacian, max_vertices=max_vertices,
                        min_vertices=min_vertices)[0]


def _parse(data: bytes, fmt: str) -> tuple[np.ndarray, np.ndarray]:
    """trimesh parse with no processing; returns raw (vertices, faces) after the format-specific checks."""
    if fmt == "xyz":
        return _parse_xyz(data), np.empty((0, 3), dtype=np.int64)
    if fmt == "off":
        plain = _parse_plain_off(data)
        if plain is not None:
            return plain
    loaded = _load_trimesh(data, fmt)
    vertices = np.asarray(loaded.vertices, dtype=np.float64)
    faces = np.asarray(loaded.faces, dtype=np.int64).reshape(-1, 3)
    if len(vertices) and len(faces) == 0 and fmt in POINT_CLOUD_FORMATS:
        return vertices, faces  # a point cloud: validate_mesh decides (robust Laplacian only)
    if len(vertices) == 0 or len(faces) == 0:
        raise MeshParseError(
            f"no {'vertices' if len(vertices) == 0 else 'faces'} could be read from the {fmt.upper()} data"
        )
    _check_stored_counts(data, fmt, loaded, len(vertices), len(faces))
    if fmt == "stl":
        vertices, faces = merge_identical_vertices(vertices, faces)
    return vertices, faces


def _load_trimesh(data: bytes, fmt: str):
    """trimesh's parse of ``data`` (no processing) as one ``trimesh.Trimesh``: a scene's meshes placed and
    stacked, a point cloud as a mesh without faces; MeshParseError when it holds no triangle geometry."""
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
    if isinstance(loaded, trimesh.PointCloud) and fmt in POINT_CLOUD_FORMATS:
        loaded = trimesh.Trimesh(vertices=loaded.vertices, faces=np.empty((0, 3), dtype=np.int64), process=False)
    if not isinstance(loaded, trimesh.Trimesh):
        raise MeshParseError(f"the {fmt.upper()} data holds a {type(loaded).__name__}, not a triangle mesh")
    return loaded


def _check_stored_counts(data: bytes, fmt: str, loaded, n_vertices: int, n_faces: int) -> None:
    """The counts the file states against what trimesh read: polygons split into triangles, or OBJ vertices
    dropped, are errors (the mesh would not be the file's)."""
    stored = _stored_face_count(data, fmt, loaded)
    if stored is not None and stored != n_faces:
        raise NonTriangularFacesError(
            f"the file stores {stored} faces but they make {n_faces} triangles: some faces are quads or "
            "polygons (or have fewer than 3 corners); only triangle meshes are supported"
        )
    if fmt == "obj":
        stored_vertices = len(_OBJ_VERTEX.findall(data))
        if stored_vertices > n_vertices:  # trimesh drops unreferenced OBJ vertices when texture indices exist
            raise UnreferencedVerticesError(
                f"the file stores {stored_vertices} vertices but only {n_vertices} belong to a face"
            )


def _parse_xyz(data: bytes) -> np.ndarray:
    """(n, 3) points of an XYZ file: one point per line, at least 3 numbers (further columns, e.g. normals or
    colours, are ignored), the same count on every line; ``#`` starts a comment, blank lines are skipped."""
    rows = [line.split(b"#", 1)[0].split() for line in data.splitlines()]
    rows = [row for row in rows if row]
    widths = {len(row) for row in rows}
    if not rows or min(widths) < 3 or len(widths) != 1:
        raise MeshParseError("cannot parse the file as XYZ: every line must hold the same number (>= 3) of values "
                             f"(found {sorted(widths)[:5]})")
    try:
        points = np.array([[float(x) for x in row[:3]] for row in rows], dtype=np.float64)
    except ValueError as exc:
        raise MeshParseError(f"cannot parse the file as XYZ: {exc}") from exc
    return points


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
