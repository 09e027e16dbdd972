"""What a person looks at for one stored mesh: its per-vertex signature at one scale, its geometry, a thumbnail.

- ``GET /api/v1/meshes/{id}/signature?descriptor=WKS&scale=i``: column i of ``service.descriptors.per_vertex``
  (n, T) from the stored spectrum, for any kind ``per_vertex`` supports; JSON or n float32 little-endian.
- ``GET /api/v1/meshes/{id}/geometry``: the vertices and faces exactly as the workers parsed the file (same
  vertex order as the spectrum), as one little-endian binary blob.
- ``GET /api/v1/meshes/{id}/thumbnail.png``: an orthographic render (the report's ``draw_mesh``) made once.

Everything here is a function of the stored bytes (mesh sha256, spectrum), so each response carries a strong
ETag; per-vertex matrices and thumbnails are kept in per-process LRU caches bounded in bytes
(``SCALESCOPE_VIEW_CACHE_BYTES``).
"""

from __future__ import annotations

import io
import struct
import threading
from collections import OrderedDict

import numpy as np
from flask import Response, current_app, json, request

from api import schemas
from api.caching import etag_of, immutable
from api.meshes import require_mesh
from api.openapi import Blueprint, error_responses, get
from api.problems import Problem
from api.state import db, settings
from service import descriptors
from service.descriptors import DescriptorParams
from service.errors import MeshError
from service.mesh import load_mesh
from service.storage import repository as repo
from service.usecases import repair_policy

blp = Blueprint("mesh views", __name__, description="Per-vertex signatures, geometry and thumbnails of meshes")

THUMBNAIL_PIXELS = 192
THUMBNAIL_VERSION = "1"  # part of the ETag: bump when the rendering changes
_EXTENSION = "scalescope.mesh_views"


class LRU:
    """A thread-safe LRU bounded in bytes: at most ``max_bytes`` of values (``size(value)`` each) in all.

    A value larger than the bound on its own is not kept (the request still gets it). One 41k-vertex mesh's
    signature at T=1024 is 41k x 1024 x 4 = 168 MB: an entry count alone bounded nothing.
    """

    def __init__(self, max_bytes: int, size):
        self.max_bytes = int(max_bytes)
        self.size = size
        self.nbytes = 0
        self._items: OrderedDict = OrderedDict()  # key -> (value, bytes)
        self._lock = threading.Lock()

    def get(self, key):
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                return self._items[key][0]
        return None

    def put(self, key, value) -> None:
        nbytes = int(self.size(value))
        with self._lock:
            old = self._items.pop(key, None)
            if old is not None:
                self.nbytes -= old[1]
            if nbytes > self.max_bytes:
                return
            self._items[key] = (value, nbytes)
            self.nbytes += nbytes
            while self.nbytes > self.max_bytes:
                _, (_, dropped) = self._items.popitem(last=False)
                self.nbytes -= dropped

    def __len__(self) -> int:
        return len(self._items)


def _signature_bytes(entry) -> int:
    matrix, values = entry  # (T, n) float32, T scale values
    return matrix.nbytes + 64 * len(values) + 256


def _caches() -> dict[str, LRU]:
    """This app's caches: per-vertex signatures (7/8 of ``SCALESCOPE_VIEW_CACHE_BYTES``) and thumbnails (1/8)."""
    caches = current_app.extensions.get(_EXTENSION)
    if caches is None:
        total = settings().view_cache_bytes
        caches = current_app.extensions.setdefault(_EXTENSION, {
            "signature": LRU(total - total // 8, _signature_bytes),
            "thumbnail": LRU(total // 8, lambda png: len(png) + 256),
        })
    return caches


def _parsed_mesh(session, mesh_id: int):
    """The stored file parsed as the workers parse it (``compute_mesh``, with the mesh's repair policy and
    Laplacian: the geometry its spectrum belongs to), or a problem."""
    row = repo.mesh_file(session, mesh_id)
    if row.data is None:
        raise Problem(404, f"mesh {mesh_id} is a descriptor-only shape: it has no geometry", code="no_mesh_file")
    cfg = settings()
    options = repo.require_mesh(session, mesh_id)
    try:
        return load_mesh(row.data, fmt=row.format, name=row.name, max_bytes=cfg.max_upload_bytes,
                         max_vertices=cfg.max_vertices, repair=repair_policy(options.repair),
                         laplacian=options.laplacian or "cotan")
    except MeshError as exc:
        raise Problem(409, f"mesh {mesh_id} cannot be parsed: {exc.detail}", code=exc.code) from exc


def scale_value(spectrum, params: DescriptorParams, scale: int) -> float | None:
    """The physical value of scale i: HKS time t_i, WKS energy e_i; None for a kind without one here."""
    evals = np.asarray(spectrum.eigenvalues[: params.K], dtype=np.float64)
    if params.kind == "HKS":
        return float(descriptors.hks_times(evals, params.T, params.hks_c)[scale])
    if params.kind == "WKS":
        return float(descriptors.wks_energies(evals, params.T, params.wks_sigma)[0][scale])
    return None


def _params(args: dict) -> DescriptorParams:
    cfg = settings()
    try:
        return DescriptorParams(args["descriptor"], args.get("K") or cfg.k, args.get("T") or cfg.t,
                                hks_c=args.get("hks_c", "4pi2"), wks_sigma=args.get("wks_sigma", "paper"))
    except ValueError as exc:
        raise Problem(400, str(exc), code="invalid_descriptor_parameters") from exc


def _wants_binary(args: dict) -> bool:
    if args.get("format"):
        return args["format"] == "binary"
    best = request.accept_mimetypes.best_match(["application/json", "application/octet-stream"])
    return best == "application/octet-stream" and request.accept_mimetypes["application/octet-stream"] > \
        request.accept_mimetypes["application/json"]


@blp.route("/api/v1/meshes/<id:mesh_id>/signature", methods=["GET"])
@blp.arguments(schemas.SignatureQuery, location="query")
@blp.response(200, schemas.Signature, description="JSON; with `format=binary` (or `Accept: "
              "application/octet-stream`) the body is n float32 little-endian values and the rest is in the headers "
              "X-Vertex-Count, X-Min, X-Max, X-Scale-Value, X-Parameters")
@blp.doc(responses={200: {"content": {"application/octet-stream": {
    "schema": {"type": "string", "format": "binary", "description": "n float32 little-endian values"}}}}})
@error_responses(blp, 400, 404, 409)
def mesh_signature(args, mesh_id: int):
    """The per-vertex descriptor of the mesh at scale `scale` (column i of the (n, T) per-vertex signature).

    Computed from the stored spectrum through `service.descriptors.per_vertex` with the same parameters as the
    stored global descriptors (K, T, hks_c, wks_sigma default to the server's). Values follow the vertex order
    of `/geometry`. 409 while the mesh has no spectrum (queued, computing or failed).
    """
    params = _params(args)
    scale = args["scale"]
    if scale >= params.T:
        raise Problem(400, f"scale={scale}: the descriptor has T={params.T} scales (0 to {params.T - 1})",
                      code="invalid_scale")
    with db() as session:
        require_mesh(session, mesh_id)  # 404 for someone else's private dataset, as for no mesh
        mesh = repo.mesh_header(session, mesh_id)
        cache = _caches()["signature"]
        cache_key = (mesh_id, mesh.sha256, params.key)
        hit = cache.get(cache_key)
        if hit is None:
            try:
                spectrum = repo.load_spectrum(session, mesh_id)
            except repo.NotFoundError as exc:
                raise Problem(409, f"mesh {mesh_id} has no spectrum yet (status {mesh.status})",
                              code="spectrum_missing") from exc
            if params.K > spectrum.k:
                raise Problem(409, f"K={params.K} exceeds the {spectrum.k} stored eigenpairs of mesh {mesh_id}",
                              code="parameters_not_computed")
            per_vertex = descriptors.per_vertex(spectrum, params)  # (n, T)
            values = [scale_value(spectrum, params, i) for i in range(params.T)]
            hit = (np.ascontiguousarray(per_vertex.T, dtype="<f4"), values)  # (T, n): a row per scale
            cache.put(cache_key, hit)
    column, scale_values = hit[0][scale], hit[1]
    lo, hi = float(column.min()), float(column.max())
    etag = etag_of("signature", str(mesh_id), mesh.sha256 or "", params.key, str(scale))
    if _wants_binary(args):
        response = Response(column.tobytes(), mimetype="application/octet-stream")
        response.headers.update({"X-Vertex-Count": str(column.size), "X-Min": repr(lo), "X-Max": repr(hi),
                                 "X-Scale-Value": repr(scale_values[scale]), "X-Parameters": params.key})
        return immutable(response, etag + "b")
    doc = {"mesh_id": mesh_id, "descriptor": params.kind, "parameters": params.key, "scale": scale, "T": params.T,
           "scale_value": scale_values[scale], "n_vertices": int(column.size), "min": lo, "max": hi,
           "values": [float(x) for x in column]}
    return immutable(Response(json.dumps(doc), mimetype="application/json"), etag + "j")


@get(blp, "/api/v1/meshes/<id:mesh_id>/geometry", errors=(404, 409),
     description="little-endian: uint32 n, uint32 m, n x 3 float32 vertices, m x 3 uint32 faces",
     content_type="application/octet-stream")
def mesh_geometry(mesh_id: int):
    """Vertices and faces of the stored file as parsed for its spectrum (the signature's vertex order)."""
    with db() as session:
        require_mesh(session, mesh_id)
        row = repo.mesh_header(session, mesh_id)
        mesh = _parsed_mesh(session, mesh_id)
    body = (struct.pack("<II", mesh.n_vertices, mesh.n_faces)
            + np.ascontiguousarray(mesh.vertices, dtype="<f4").tobytes()
            + np.ascontiguousarray(mesh.faces, dtype="<u4").tobytes())
    return immutable(Response(body, mimetype="application/octet-stream"), etag_of("geometry", row.sha256 or ""))


def render_thumbnail(vertices: np.ndarray, faces: np.ndarray, pixels: int = THUMBNAIL_PIXELS) -> bytes:
    """A PNG of ``pixels`` x ``pixels``: the report's orthographic ``draw_mesh`` in one shaded colour."""
    from matplotlib.colors import ListedColormap
    from matplotlib.figure import Figure

    from service.report.figures import draw_mesh

    dpi = 96
    fig = Figure(figsize=(pixels / dpi, pixels / dpi), dpi=dpi)
    ax = fig.add_axes((0.02, 0.02, 0.96, 0.96))
    draw_mesh(ax, vertices, faces, np.full(vertices.shape[0], 0.5), ListedColormap(["#5b8fc9"]))
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi, transparent=True)
    return buffer.getvalue()


@get(blp, "/api/v1/meshes/<id:mesh_id>/thumbnail.png", errors=(404, 409),
     description="a small PNG render of the mesh", content_type="image/png")
def mesh_thumbnail(mesh_id: int):
    """A thumbnail of the mesh, rendered on the server the first time it is asked for and kept."""
    with db() as session:
        require_mesh(session, mesh_id)
        row = repo.mesh_header(session, mesh_id)
        cache = _caches()["thumbnail"]
        key = (mesh_id, row.sha256)
        png = cache.get(key)
        if png is None:
            mesh = _parsed_mesh(session, mesh_id)
            png = render_thumbnail(mesh.vertices, mesh.faces)
            cache.put(key, png)
    return immutable(Response(png, mimetype="image/png"), etag_of("thumbnail", row.sha256 or "", THUMBNAIL_VERSION))
