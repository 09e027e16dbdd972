"""ORM rows -> response dictionaries (the shapes documented in :mod:`api.schemas`)."""

from __future__ import annotations

from service.storage.models import Analysis, Dataset, Mesh


def dataset_doc(dataset: Dataset, counts: dict[str, int]) -> dict:
    return {"id": dataset.id, "name": dataset.name, "created_at": dataset.created_at, "counts": counts}


def mesh_doc(mesh: Mesh, *, eigenvalues: dict | None = None, descriptors: list[str] | None = None) -> dict:
    return {
        "id": mesh.id,
        "dataset_id": mesh.dataset_id,
        "name": mesh.name,
        "label": mesh.label,
        "sha256": mesh.sha256,
        "format": mesh.format,
        "status": mesh.status,
        "error": mesh.error,
        "error_code": mesh.error_code,
        "n_vertices": mesh.n_vertices,
        "n_faces": mesh.n_faces,
        "area": mesh.area,
        "position": mesh.position,
        "created_at": mesh.created_at,
        "updated_at": mesh.updated_at,
        "eigenvalues": eigenvalues,
        "descriptors": descriptors or [],
    }


def analysis_doc(analysis: Analysis, figures: list[str]) -> dict:
    """``figures`` are stored names; the document lists them without ``.png`` (URL: figures/<name>.png)."""
    figures = [name[:-4] if name.endswith(".png") else name for name in figures]
    return {
        "id": analysis.id,
        "dataset_id": analysis.dataset_id,
        "parameters": analysis.parameters,
        "status": analysis.status,
        "stage": analysis.stage,
        "progress": float(analysis.progress or 0.0),
        "timings": analysis.timings,
        "error": analysis.error,
        "created_at": analysis.created_at,
        "started_at": analysis.started_at,
        "finished_at": analysis.finished_at,
        "figures": figures,
    }
