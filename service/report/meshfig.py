"""Figure 6 (per-vertex WKS on three meshes at three scales) and the mesh renderer it shares with the API.

Meshes are drawn orthographically in their principal axes. For the report (``upright=True, smooth=True``) the
longest axis is vertical, so shapes stand rather than lie across the panel, and faces are Gouraud-shaded: colours
interpolated between vertices (per-vertex values and per-vertex Lambert lighting), painted farthest first, and
rasterised inside the PDF/SVG. The flat (one colour per face) renderer stays for the API's small signature images.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.artist import Artist, allow_rasterization
from matplotlib.collections import PolyCollection
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from matplotlib.image import AxesImage
from matplotlib.transforms import IdentityTransform

from service.errors import ScaleScopeError

MeshProvider = Callable[[str], "tuple[np.ndarray, np.ndarray, np.ndarray] | None"]
Fig6Mesh = tuple[str, str, str, np.ndarray, np.ndarray, np.ndarray]  # role, class, info, V (n,3), F (m,3), wks (n,T)


class Skip(Exception):
    """A figure that cannot be drawn from these results (the message says why)."""


def project(vertices: np.ndarray, *, upright: bool = False) -> np.ndarray:
    """Vertices (n, 3) in their principal axes: columns x, y on screen, z towards the viewer.

    ``upright=False``: the widest axis horizontal (x); ``upright=True``: the widest axis vertical (y), its long
    thin end down.
    """
    centred = vertices - vertices.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    coords = centred @ vt.T
    # SVD signs are arbitrary: fix them so that the same shape is always drawn the same way up.
    skew = np.sign(np.sum(coords**3, axis=0))
    coords = coords * np.where(skew == 0, 1.0, skew)
    if upright and coords.shape[1] == 3:
        # The longest axis vertical, its long thin tail (legs, a tail, a stem: the positive skew) pointing down,
        # so that a standing figure stands; x keeps its sign and z turns to keep the view right-handed.
        coords = coords[:, [1, 0, 2]] * np.array([1.0, -1.0, 1.0])
    return coords


def percentile_normalise(values: np.ndarray) -> np.ndarray:
    """Values (n,) mapped to [0, 1] between their 5th and 95th percentiles (clipped)."""
    lo, hi = np.percentile(values, [5, 95])
    if hi <= lo:
        return np.full(values.shape, 0.5)
    return np.clip((values - lo) / (hi - lo), 0.0, 1.0)


class GouraudMesh(Artist):
    """Triangles (m, 3, 2) in data coordinates with one RGBA (m, 3, 4) per corner, drawn in the given order."""

    def __init__(self, triangles: np.ndarray, colours: np.ndarray) -> None:
        super().__init__()
        self._triangles, self._colours = triangles, colours
        self.set_rasterized(True)  # thousands of gradients: one image inside the PDF/SVG

    @allow_rasterization
    def draw(self, renderer) -> None:
        if not self.get_visible():
            return
        renderer.open_group("gouraud_mesh", gid=self.get_gid())
        gc = renderer.new_gc()
        self._set_gc_clip(gc)
        renderer.draw_gouraud_triangles(gc, self._triangles, self._colours, self.axes.transData.frozen())
        gc.restore()
        renderer.close_group("gouraud_mesh")


MESH_PIXELS = 420  # longest side of a shaded mesh image (a Figure 6 panel is ~2.4 in wide at 130 dpi: ~310 px)


def raster_mesh(triangles: np.ndarray, colours: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                pixels: int = MESH_PIXELS) -> np.ndarray:
    """Gouraud-shaded triangles (m, 3, 2) with corner colours (m, 3, 4), painted in order, as an RGBA image
    (h, w, 4) uint8 covering the box ``lo``..``hi`` (transparent outside the mesh)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    span = np.maximum(hi - lo, 1e-12)
    scale = pixels / float(span.max())
    w, h = (max(2, int(np.ceil(float(x) * scale))) for x in span)
    fig = Figure(figsize=(w / 100.0, h / 100.0), dpi=100)
    canvas = FigureCanvasAgg(fig)
    fig.patch.set_alpha(0.0)
    ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
    ax.set_axis_off()
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.add_artist(GouraudMesh(triangles, colours))
    canvas.draw()
    return np.asarray(canvas.buffer_rgba()).copy()


def _vertex_light(p: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Two-sided Lambert factor (n,) in [0, 1] per vertex: |z| of the area-weighted vertex normal (view along z)."""
    tri = p[faces]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # (m, 3), length = 2 x area
    # Faces of one vertex may disagree in orientation (non-oriented input): align each to +z before summing.
    face_n *= np.where(face_n[:, 2:3] < 0, -1.0, 1.0)
    vn = np.zeros_like(p)
    np.add.at(vn, faces.ravel(), np.repeat(face_n, 3, axis=0))
    length = np.linalg.norm(vn, axis=1)
    return np.abs(vn[:, 2]) / np.where(length > 0, length, 1.0)


def shaded_triangles(vertices: np.ndarray, faces: np.ndarray, values: np.ndarray, cmap, *,
                     upright: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The Gouraud-shaded view of a mesh: triangles (m, 3, 2) on screen, farthest first, their corner colours
    (m, 3, 4) from per-vertex ``values`` (n,) in [0, 1] dimmed by per-vertex light, and the screen box lo, hi (2,)."""
    p = project(vertices, upright=upright)
    tri = p[faces]  # (m, 3, 3)
    order = np.argsort(tri[:, :, 2].mean(axis=1), kind="stable")  # farthest first, nearest painted last
    rgba = cmap(values)  # (n, 4)
    rgba[:, :3] *= (0.55 + 0.45 * _vertex_light(p, faces))[:, None]  # depth cue; hue still encodes the value
    return tri[order][:, :, :2], rgba[faces[order]], p[:, :2].min(axis=0), p[:, :2].max(axis=0)


def draw_mesh(ax, vertices: np.ndarray, faces: np.ndarray, values: np.ndarray, cmap, *,
              upright: bool = False, smooth: bool = False) -> None:
    """Painter's-algorithm orthographic render of a mesh, coloured by per-vertex ``values`` (n,) in [0, 1].

    ``smooth``: Gouraud shading (colours and light interpolated across faces); else one colour per face.
    """
    if smooth:
        triangles, colours, lo, hi = shaded_triangles(vertices, faces, values, cmap, upright=upright)
        # Shaded once into an image shown by imshow: PNG, PDF and SVG then embed the same pixels instead of
        # rasterising thousands of gradient triangles once per format.
        image = raster_mesh(triangles, colours, lo, hi)
        ax.imshow(image, extent=(lo[0], hi[0], lo[1], hi[1]), origin="upper", interpolation="antialiased")
    else:
        p = project(vertices, upright=upright)
        tri = p[faces]  # (m, 3, 3)
        order = np.argsort(tri[:, :, 2].mean(axis=1), kind="stable")  # farthest first, nearest painted last
        lo, hi = p[:, :2].min(axis=0), p[:, :2].max(axis=0)
        normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        lengths = np.linalg.norm(normals, axis=1)
        facing = np.abs(normals[:, 2]) / np.where(lengths > 0, lengths, 1.0)
        rgba = cmap(values[faces].mean(axis=1))
        rgba[:, :3] *= (0.6 + 0.4 * facing)[:, None]
        polys = PolyCollection(tri[order][:, :, :2], facecolors=rgba[order], edgecolors=rgba[order],
                               linewidths=0.2)
        ax.add_collection(polys, autolim=False)  # the limits are set below: no extents pass over the faces
    pad = 0.03 * float((hi - lo).max())
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    for spine in ax.spines.values():
        spine.set_visible(False)


def checked_mesh(provided: Any, cls: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices (n, 3), faces (m, 3), wks (n, T)) from the provider's answer, checked.

    The contract is a 3-tuple; a 2-tuple (object with ``.vertices`` and ``.faces`` such as ``service.mesh.Mesh``,
    wks) is accepted too, since the workers' provider returns that.
    """
    try:
        if len(provided) == 2 and hasattr(provided[0], "vertices") and hasattr(provided[0], "faces"):
            provided = (provided[0].vertices, provided[0].faces, provided[1])
        vertices, faces, wks = (np.asarray(a) for a in provided)
    except (TypeError, ValueError):
        raise Skip(f"mesh_provider({cls!r}) did not return (vertices, faces, wks)") from None
    vertices, wks = vertices.astype(float), wks.astype(float)
    n = vertices.shape[0] if vertices.ndim == 2 else -1
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise Skip(f"mesh_provider({cls!r}): vertices must be (n, 3) and faces (m, 3)")
    if wks.ndim != 2 or wks.shape[0] != n:
        raise Skip(f"mesh_provider({cls!r}): wks must be (n, T) with n = {n} vertices, got {wks.shape}")
    if faces.size == 0 or faces.min() < 0 or faces.max() >= n:
        raise Skip(f"mesh_provider({cls!r}): faces index outside the {n} vertices")
    return vertices, faces.astype(np.int64), wks


def fig6_meshes(results: Mapping[str, Any], mesh_provider: MeshProvider | None, order: list[str],
                confused: tuple[str, float] | None) -> tuple[list[Fig6Mesh], list[str]]:
    """The rows of Figure 6 (easy, hard, most confused with hard) fetched through ``mesh_provider``, and notes on
    rows that could not be had. Runs in the calling process (the provider may hold a database session)."""
    if mesh_provider is None:
        raise Skip("no mesh_provider was given, so there are no meshes to draw")
    hard, easy = order[0], order[-1]
    per_class = results.get("per_class") or {}

    def wks_map(c: str) -> str:
        v = (per_class.get(c) or {}).get("WKS")
        return f"mAP {float(v):.2f}" if v is not None else "mAP n/a"

    rows = [("easy", easy, wks_map(easy)), ("hard", hard, wks_map(hard))]
    if confused is not None:
        rows.append(("most confused with hard", confused[0], f"confusion {confused[1]:.3f}"))
    meshes, notes = [], []
    for role, cls, info in rows:
        try:
            provided = mesh_provider(cls)
            if provided is None:
                raise Skip(f"no mesh for class {cls!r}")
            meshes.append((role, cls, info, *checked_mesh(provided, cls)))
        except (Skip, ScaleScopeError) as exc:
            notes.append(f"row '{role}' skipped: {exc}")
    if not meshes:
        raise Skip("; ".join(notes) or "no meshes")
    return meshes, notes


class PixelImage(AxesImage):
    """An RGB uint8 image (h, w, 3) laid out to cover exactly h x w raster pixels: the raster draws its pixels as
    they are (an AxesImage would turn them into floats, add an alpha plane, resample 1:1 and convert back, ~0.1 s
    for Figure 6's image); PDF and SVG embed it unsampled, as an AxesImage with interpolation "none" does."""

    def __init__(self, ax, rgb: np.ndarray, **kwargs: Any) -> None:
        super().__init__(ax, interpolation="none", **kwargs)
        self.set_data(rgb)
        self._rgba = np.empty((*rgb.shape[:2], 4), np.uint8)  # (h, w, 4), opaque, bottom row first as Agg takes it
        self._rgba[:, :, :3], self._rgba[:, :, 3] = rgb[::-1], 255
        self.set_clip_path(ax.patch)  # as imshow does

    def make_image(self, renderer, magnification=1.0, unsampled=False):
        box = self.get_window_extent(renderer)
        h, w = self._rgba.shape[:2]
        if unsampled or magnification != 1.0 or abs(box.width - w) > 0.5 or abs(box.height - h) > 0.5:
            return super().make_image(renderer, magnification, unsampled)  # not 1:1: matplotlib's resampling
        # whole pixels, as the 1:1 resampling placed them (a half-pixel offset would be rounded up by Agg)
        return self._rgba, float(np.floor(box.x0)), float(np.floor(box.y0)), IdentityTransform()


CELL_INCHES = (2.4, 3.2)  # (w, h) of one Figure 6 mesh: the size each panel had as an Axes of its own


def mesh_grid_image(cells: list[list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]],
                    cell: tuple[int, int], pad: float = 0.03) -> np.ndarray:
    """One RGB image (rows * h, cols * w, 3) uint8 on white of a grid of shaded meshes.

    ``cells[r][c]``: (triangles (m, 3, 2), corner colours (m, 3, 4), lo (2,), hi (2,)) as from
    :func:`shaded_triangles`; each mesh is scaled to fit its (w, h) cell with equal aspect and a ``pad`` margin,
    centred. All are painted in one Agg pass (meshes never overlap, each keeps its own far-to-near order).
    """
    w, h = cell
    rows, cols = len(cells), max(len(row) for row in cells)
    triangles, colours = [], []
    for r, row in enumerate(cells):
        for c, (tri, rgba, lo, hi) in enumerate(row):
            span = np.maximum(hi - lo, 1e-12)
            scale = (1 - 2 * pad) * min(w / span[0], h / span[1])
            centre = np.array([(c + 0.5) * w, (rows - r - 0.5) * h])  # y up in the raster, row 0 at the top
            triangles.append((tri - (lo + hi) / 2) * scale + centre)
            colours.append(rgba)
    image = raster_mesh(np.concatenate(triangles), np.concatenate(colours), np.zeros(2),
                        np.array([cols * w, rows * h], dtype=float), pixels=max(cols * w, rows * h))
    alpha = image[:, :, 3:4].astype(np.float32) / 255.0  # flattened onto the figure's white: no mask to store
    return (image[:, :, :3] * alpha + 255.0 * (1.0 - alpha) + 0.5).astype(np.uint8)


def fig6_draw(meshes: list[Fig6Mesh], notes: list[str], scales: tuple[int, ...], path: Path,
              save: Callable[[Figure, Path], None], dpi: float = 130) -> str:
    """Draw Figure 6: one row per mesh, one column per scale index in ``scales``; returns the caption's tail.

    The grid is one image in one Axes (rows and columns named by its tick labels), not an Axes per mesh: the
    meshes are shaded together once at ``dpi``, and the figure is laid out around the image in fixed inches, so
    the image maps 1:1 onto the PNG's pixels and PDF and SVG embed it as it is (interpolation "none").
    """
    if any(m[5].shape[1] <= max(scales) for m in meshes):
        raise Skip(f"per-vertex WKS has fewer than {max(scales) + 1} scales")
    import matplotlib  # the colormap registry; no backend is touched

    cmap = matplotlib.colormaps["viridis"]
    cells = [[shaded_triangles(vertices, faces, percentile_normalise(wks[:, i]), cmap, upright=True)
              for i in scales] for _, _, _, vertices, faces, wks in meshes]
    rows, cols = len(meshes), len(scales)
    w, h = (int(round(x * dpi)) for x in CELL_INCHES)
    left, right, top, bottom = 0.55, 1.45, 0.35, 0.1  # inches: row labels, colour bar, column titles
    width, height = cols * w / dpi, rows * h / dpi
    fig = Figure(figsize=(left + width + right, bottom + height + top))
    W, H = fig.get_size_inches()
    ax = fig.add_axes((left / W, bottom / H, width / W, height / H))
    image = PixelImage(ax, mesh_grid_image(cells, (w, h)), extent=(0, cols, rows, 0))
    ax.add_image(image)
    ax.set(xlim=(0, cols), ylim=(rows, 0))
    ax.set_xticks(np.arange(cols) + 0.5, [f"{g} (i = {i})" for i, g in zip(scales, ("short", "mid", "long"),
                                                                             strict=False)], fontsize=10)
    ax.set_yticks(np.arange(rows) + 0.5, [f"{role}:\n{cls} ({info})" for role, cls, info, *_ in meshes],
                  fontsize=9, rotation=90, va="center", multialignment="center")
    ax.tick_params(length=0, top=True, labeltop=True, bottom=False, labelbottom=False)
    for spine in ax.spines.values():
        spine.set_visible(False)
    cax = fig.add_axes(((left + width + 0.15) / W, (bottom + 0.275 * height) / H, 0.2 / W, 0.45 * height / H))
    sm = matplotlib.cm.ScalarMappable(norm=Normalize(0, 1), cmap=cmap)
    cbar = fig.colorbar(sm, cax=cax)
    cbar.set_ticks([0, 1], labels=["≤ 5th pct", "≥ 95th pct"])
    cbar.set_label("WKS, normalised per mesh and scale")
    save(fig, path)
    shown = "; ".join(f"{role}: {cls} ({info})" for role, cls, info, *_ in meshes)
    return f" Rows: {shown}." + ((" " + "; ".join(notes) + ".") if notes else "")
