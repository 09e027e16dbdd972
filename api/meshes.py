"""Meshes: upload (validated before anything is stored), list, show, download, delete, nearest shapes."""

from __future__ import annotations

import hashlib
import io
import logging
import re

from flask import send_file

from api import jobs, schemas
from api.caching import etag_of, immutable
from api.datasets import require_dataset
from api.openapi import LOCATION, Blueprint, get, keyed
from api.paging import fetch_limit, keyset_links, keyset_page, page_links
from api.problems import Problem
from api.serialize import mesh_doc
from api.state import current_caller, current_principal, db, rate_limit_uploads, settings
from service import access
from service.errors import MeshError
from service.mesh import SUPPORTED_FORMATS, prepare_mesh, read_mesh_file
from service.pipeline import descriptor_grid, required_k_max
from service.quality import measure_quality
from service.storage import repository as repo
from service.usecases import repair_policy

blp = Blueprint("meshes", __name__, description="Upload meshes, follow their computation, nearest shapes")
log = logging.getLogger("api.meshes")

MEDIA_TYPES = {"obj": "model/obj", "stl": "model/stl", "glb": "model/gltf-binary", "ply": "application/x-ply",
               "off": "application/x-off"}
_CONTROL = re.compile(r"[\x00-\x1f\x7f]")


def require_mesh(session, mesh_id: int, need: str = "read"):
    """The mesh if the caller may ``need`` its dataset: 404 ``mesh_not_found`` when it does not exist or is in
    someone else's private dataset, 403 when the caller may read but not write it (``service.access``)."""
    principal = current_caller() if need != "read" else current_principal()
    return access.require_mesh(session, principal, mesh_id, need)


def safe_name(filename: str | None) -> str:
    """The file's base name only (no directories: ``../../x.off`` -> ``x.off``), without control characters."""
    base = re.split(r"[\\/]", filename or "")[-1]
    base = _CONTROL.sub("", base).strip().lstrip(".")
    return base[:500]


def _format_of(name: str) -> str:
    fmt = name.rsplit(".", 1)[-1].lower() if "." in name else ""
    if fmt not in SUPPORTED_FORMATS:
        shown = f"'.{fmt}'" if fmt else "no extension"
        raise Problem(415, f"{name or 'the file'}: {shown} is not a supported mesh format; name the file with one "
                           f"of {', '.join('.' + f for f in SUPPORTED_FORMATS)}", code="unsupported_format")
    return fmt


def upload_k_max() -> int:
    """The eigenpairs the workers will solve for: a mesh needs more vertices than this."""
    cfg = settings()
    return required_k_max(descriptor_grid(cfg.k, cfg.t), cfg)


def read_and_validate(upload, *, max_vertices: int, min_vertices: int) -> tuple[str, str, bytes, object]:
    """``(name, format, bytes, Mesh)`` of one uploaded part on the paper's path (no repair, cotan), or the problem
    that rejects it (see :func:`read_upload`)."""
    return read_upload(upload, max_vertices=max_vertices, min_vertices=min_vertices)[:4]


def read_upload(upload, *, max_vertices: int, min_vertices: int, repair: dict | None = None,
                laplacian: str = "cotan") -> tuple[str, str, bytes, object, dict]:
    """``(name, format, bytes, Mesh, quality)`` of one uploaded part, or the problem that rejects it (nothing
    stored). The file is validated as its mesh job will load it: repaired first with ``repair`` (a stored policy
    document; None: the paper's path) and checked for ``laplacian``; ``quality`` is of the file as uploaded."""
    cfg = settings()
    name = safe_name(upload.filename)
    fmt = _format_of(name)
    data = upload.stream.read(cfg.max_upload_bytes + 1)
    if len(data) > cfg.max_upload_bytes:
        raise Problem(413, f"{name}: larger than the upload limit of {cfg.max_upload_bytes} bytes",
                      code="file_too_large")
    try:
        vertices, faces, label = read_mesh_file(data, fmt=fmt, name=name, max_bytes=cfg.max_upload_bytes)
        quality = measure_quality(vertices, faces)
        mesh, _ = prepare_mesh(vertices, faces, name=label, repair=repair_policy(repair), laplacian=laplacian,
                               max_vertices=max_vertices, min_vertices=min_vertices)
    except MeshError as exc:
        raise Problem(exc.http_status, f"{name}: {exc.detail}", code=exc.code) from exc
    return name, fmt, data, mesh, quality


@keyed(blp, "POST", "/api/v1/datasets/<id:dataset_id>/meshes", schemas.UploadAccepted, body=schemas.MeshUpload,
       location="multipart", status=202, errors=(401, 403, 404, 409, 413, 415, 422, 429), headers=LOCATION,
       description="stored and queued: follow Location until status is done or failed")
def upload_meshes(form, dataset_id: int):
    """Upload one or more mesh files (multipart `file`, repeated for several) with an optional class `label`,
    `repair` policy and `laplacian` (both default to the dataset's; the stored file is never changed).

    Every file is parsed and validated (the core's mesh checks, the vertex limits, duplicates by sha256) before
    anything is stored: one bad file rejects the whole request and nothing is kept. Accepted meshes are queued
    for their spectrum and descriptors.
    """
    cfg = settings()
    files = form["file"]
    with db() as session:
        dataset = require_dataset(session, dataset_id, "write")
        defaults = (dataset.repair, dataset.laplacian or "cotan")
    rate_limit_uploads(len(files))
    min_vertices = upload_k_max() + 1  # K positive eigenpairs plus the constant mode
    repair = form["repair"] if "repair" in form else defaults[0]  # absent: the dataset's defaults
    laplacian = form.get("laplacian") or defaults[1]
    parsed = [read_upload(f, max_vertices=cfg.max_vertices, min_vertices=min_vertices, repair=repair,
                          laplacian=laplacian) for f in files]

    seen: dict[str, str] = {}
    for name, _, data, _, _ in parsed:
        digest = hashlib.sha256(data).hexdigest()
        if digest in seen:
            raise Problem(409, f"{name} has the same content as {seen[digest]} in this request",
                          code="duplicate_mesh")
        seen[digest] = name

    with db() as session:
        dataset = require_dataset(session, dataset_id, "write")
        files = [repo.NewMesh(data, name, fmt, label=form.get("label"), n_vertices=mesh.n_vertices,
                              n_faces=mesh.n_faces, area=float(mesh.area), quality=quality, repair=repair,
                              laplacian=laplacian) for name, fmt, data, mesh, quality in parsed]
        try:
            stored = repo.add_meshes(session, dataset, files)
        except repo.DuplicateMeshError as exc:
            raise Problem(409, exc.detail, code="duplicate_mesh", existing_id=exc.existing_id) from exc
        session.flush()
        docs = [mesh_doc(m) for m in stored]
    ids = [d["id"] for d in docs]
    try:
        jobs.submit_meshes(cfg, ids)
    except Exception:  # stored and queued: `scalescope compute` or a re-dispatch picks them up
        log.exception("meshes %s stored but not dispatched", ids)
    return {"id": ids[0], "meshes": docs}, 202, {"Location": f"/api/v1/meshes/{ids[0]}"}


@get(blp, "/api/v1/datasets/<id:dataset_id>/meshes", schemas.MeshPage, query=schemas.MeshListQuery, errors=(404,))
def list_meshes(args, dataset_id: int):
    """The meshes of a dataset in upload order, filtered by `class`, `status`, `name` and `sha256`.

    Keyset pages (`after`, `limit`) are the scalable way through a large dataset; page-number pages (`page`,
    `per_page`) count the matches. Both answer with RFC 8288 `Link` headers to the next pages.
    """
    filters = {k: args.get(k) for k in ("status", "label", "name", "sha256", "flag")}
    with db() as session:
        require_dataset(session, dataset_id)
        keyset = "after" in args or "limit" in args
        if keyset:
            limit = args.get("limit", 100)
            after = args.get("after")
            rows, next_after = keyset_page(
                repo.list_meshes_after(session, dataset_id, after=None if after in (None, -1) else after,
                                       limit=fetch_limit(limit), **filters),
                limit, key=lambda m: m.position)
        else:
            page, per_page = args["page"], args["per_page"]
            rows, total = repo.list_meshes(session, dataset_id=dataset_id, offset=(page - 1) * per_page,
                                           limit=per_page, **filters)
        ids = [m.id for m in rows]
        eigen = repo.eigen_summaries(session, ids)
        keys = repo.descriptor_keys_of(session, ids)
        items = [mesh_doc(m, eigenvalues=eigen.get(m.id), descriptors=keys[m.id]) for m in rows]
    if keyset:
        return {"items": items, "limit": limit, "next_after": next_after}, 200, keyset_links(next_after, limit)
    return ({"items": items, "total": total, "page": page, "per_page": per_page}, 200,
            page_links(page, per_page, total))


@get(blp, "/api/v1/meshes/<id:mesh_id>", schemas.Mesh, errors=(404,))
def show_mesh(mesh_id: int):
    """Status, error, vertex/face counts, area, the eigenvalue summary and the stored descriptor keys."""
    with db() as session:
        mesh = require_mesh(session, mesh_id)
        return mesh_doc(mesh, eigenvalues=repo.eigen_summaries(session, [mesh_id]).get(mesh_id),
                        descriptors=repo.descriptor_keys_of(session, [mesh_id])[mesh_id])


@keyed(blp, "DELETE", "/api/v1/meshes/<id:mesh_id>", status=204, errors=(401, 403, 404))
def delete_mesh(mesh_id: int):
    """Delete a mesh with its spectrum and descriptors (its dataset's neighbour cache is invalidated)."""
    with db() as session:
        require_mesh(session, mesh_id, "write")
        repo.delete_mesh(session, mesh_id)
    return ""


@keyed(blp, "PATCH", "/api/v1/meshes/<id:mesh_id>", schemas.Mesh, body=schemas.MeshPatch, errors=(400, 401, 403, 404))
def update_mesh(body, mesh_id: int):
    """Change the mesh's class `label` (null: unlabelled); later analyses and neighbour answers use it (its
    dataset's version is bumped, so caches refresh). Same rule as an upload: the dataset's writers."""
    with db() as session:
        require_mesh(session, mesh_id, "write")
        mesh = repo.set_mesh_label(session, mesh_id, body["label"])
        return mesh_doc(mesh, eigenvalues=repo.eigen_summaries(session, [mesh_id]).get(mesh_id),
                        descriptors=repo.descriptor_keys_of(session, [mesh_id])[mesh_id])


@get(blp, "/api/v1/meshes/<id:mesh_id>/file", errors=(404,),
     description="the original file, byte for byte", content_type="application/octet-stream")
def download_mesh(mesh_id: int):
    """The uploaded file exactly as stored (404 `no_mesh_file` for a descriptor-only shape)."""
    with db() as session:
        require_mesh(session, mesh_id)
        row = repo.mesh_file(session, mesh_id)  # 404 mesh_not_found through the core error handler
        if row.data is None:
            raise Problem(404, f"shape {mesh_id} ({row.name!r}) is descriptor-only: it was imported with a "
                               "descriptor matrix and has no mesh file", code="no_mesh_file")
    response = send_file(io.BytesIO(row.data), mimetype=MEDIA_TYPES.get(row.format, "application/octet-stream"),
                         as_attachment=True, download_name=row.name or f"mesh-{mesh_id}.{row.format}",
                         etag=False, conditional=False)
    return immutable(response, etag_of("file", row.sha256 or hashlib.sha256(row.data).hexdigest()))
