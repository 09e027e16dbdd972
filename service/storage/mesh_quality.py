"""Mesh quality, repair and Laplacian: the defect measurement, the repair log, the compute options a
mesh is queued again with, and the dataset-level summaries of them.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sqlalchemy import delete, select, update
from sqlalchemy.orm import Session

from service.storage._common import IMPORT_KIND, _id_in
from service.storage.datasets import bump_dataset_version
from service.storage.models import Descriptor, Mesh, Spectrum, utcnow


def set_mesh_quality(session: Session, mesh_id: int, quality: dict | None) -> None:
    """Store the defect measurement of a mesh's file (``service.quality.measure_quality``)."""
    session.execute(update(Mesh).where(Mesh.id == mesh_id).values(quality=quality))


def set_mesh_repair_log(session: Session, mesh_id: int, repair_log: dict | None) -> None:
    """What repair changed on the geometry the spectrum was computed on (None: not repaired)."""
    session.execute(update(Mesh).where(Mesh.id == mesh_id).values(repair_log=repair_log))


def set_compute_options(session: Session, mesh_ids: Sequence[int], *, repair: Any = ...,
                        laplacian: str | None = None) -> list[int]:
    """Ask for another repair policy (``repair``: a policy dict or None = the paper's path; ``...`` = unchanged)
    and/or Laplacian for these meshes; returns the ids whose options changed (they are ``queued`` again).

    A changed policy changes the geometry: the mesh's spectra and computed descriptors are deleted (imported sets
    stay). A changed Laplacian alone keeps them: both Laplacians' descriptors live side by side (different keys)."""
    ids = list(mesh_ids)
    if not ids or (repair is ... and laplacian is None):
        return []
    rows = session.execute(select(Mesh.id, Mesh.repair, Mesh.laplacian, Mesh.dataset_id)
                           .where(Mesh.id.in_(ids), Mesh.sha256.is_not(None))).all()
    changed, regeometry = [], []
    for mesh_id, stored_repair, stored_laplacian, _ in rows:
        new_repair = stored_repair if repair is ... else repair
        if new_repair != stored_repair:
            regeometry.append(mesh_id)
        if new_repair != stored_repair or (laplacian is not None and laplacian != stored_laplacian):
            changed.append(mesh_id)
    if not changed:
        return []
    if regeometry:
        session.execute(delete(Descriptor).where(Descriptor.mesh_id.in_(regeometry), Descriptor.kind != IMPORT_KIND))
        session.execute(delete(Spectrum).where(Spectrum.mesh_id.in_(regeometry)))
    values: dict[str, Any] = {"status": "queued", "error": None, "error_code": None, "attempts": 0,
                              "updated_at": utcnow()}
    if repair is not ...:
        values.update(repair=repair, repair_log=None)
    if laplacian is not None:
        values["laplacian"] = laplacian
    session.execute(update(Mesh).where(Mesh.id.in_(changed)).values(**values))
    for dataset_id in {row[3] for row in rows if row[0] in set(changed)}:
        bump_dataset_version(session, dataset_id)
    return changed


def mesh_quality_rows(session: Session, mesh_ids: Sequence[int]) -> dict[int, tuple[dict | None, dict | None, str]]:
    """``{mesh id: (quality, repair_log, laplacian)}`` of the given meshes (one query)."""
    ids = list(mesh_ids)
    if not ids:
        return {}
    rows = session.execute(select(Mesh.id, Mesh.quality, Mesh.repair_log, Mesh.laplacian)
                           .where(_id_in(session, Mesh.id, ids)))
    return {int(i): (q, r, lap) for i, q, r, lap in rows}


def failures_by_code(session: Session, dataset_ids: Sequence[int]) -> dict[str, tuple[int, str]]:
    """``{error code: (failed meshes, the message of the first one)}`` over the given datasets."""
    out: dict[str, tuple[int, str]] = {}
    rows = session.execute(select(Mesh.error_code, Mesh.name, Mesh.error)
                           .where(Mesh.dataset_id.in_(list(dataset_ids)), Mesh.status == "failed")
                           .order_by(Mesh.dataset_id, Mesh.position))
    for code, name, error in rows:
        code = code or "mesh_invalid"
        n, example = out.get(code, (0, error if name in (error or "") else f"{name}: {error}"))
        out[code] = (n + 1, example)
    return out


def quality_summary(session: Session, dataset_id: int) -> dict[str, Any]:
    """A dataset's defects at a glance: ``n_meshes`` (with a file), ``n_measured``, ``n_flagged``, ``counts``
    {flag: meshes}, ``repair_requested``, ``repaired`` (meshes whose repair changed something), ``laplacian``
    {cotan, robust} and ``failed`` {error code: meshes}."""
    rows = session.execute(select(Mesh.quality, Mesh.repair, Mesh.repair_log, Mesh.laplacian, Mesh.status,
                                  Mesh.error_code)
                           .where(Mesh.dataset_id == dataset_id, Mesh.sha256.is_not(None)))
    out: dict[str, Any] = {"n_meshes": 0, "n_measured": 0, "n_flagged": 0, "counts": {}, "repair_requested": 0,
                           "repaired": 0, "laplacian": {"cotan": 0, "robust": 0}, "failed": {}}
    for quality, repair, repair_log, laplacian, status, error_code in rows:
        out["n_meshes"] += 1
        out["laplacian"][laplacian] = out["laplacian"].get(laplacian, 0) + 1
        out["repair_requested"] += repair is not None
        out["repaired"] += bool(repair_log and any(step.get("changed") for step in repair_log.get("steps", [])))
        if status == "failed":
            out["failed"][error_code or "mesh_invalid"] = out["failed"].get(error_code or "mesh_invalid", 0) + 1
        if quality is None:
            continue
        out["n_measured"] += 1
        flags = quality.get("flags") or []
        out["n_flagged"] += bool(flags)
        for flag in flags:
            out["counts"][flag] = out["counts"].get(flag, 0) + 1
    out["counts"] = dict(sorted(out["counts"].items()))
    out["failed"] = dict(sorted(out["failed"].items()))
    return out
