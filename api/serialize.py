"""ORM rows -> response dictionaries (the shapes documented in :mod:`api.schemas`), and the app's JSON encoder.

:class:`StrictJSONProvider` is the one serialisation point of every JSON body (``jsonify``, flask-smorest's
responses, ``flask.json.dumps`` in views and problem documents, ``tojson`` in templates): it never writes
``NaN``, ``Infinity`` or ``-Infinity``, which are not JSON (a browser's ``response.json()`` throws). A
non-finite float becomes ``null`` and the event is logged (a value that overflowed is a bug or an input that
should have been refused; the answer stays parseable either way).
"""

from __future__ import annotations

import logging
import math
from typing import Any

from flask.json.provider import DefaultJSONProvider

from service.storage.models import Analysis, Dataset, Mesh

log = logging.getLogger("api.serialize")


def finite_or_none(doc: Any) -> Any:
    """``doc`` with every non-finite float (also inside dicts, lists and tuples) replaced by None."""
    if isinstance(doc, float):
        return doc if math.isfinite(doc) else None
    if isinstance(doc, dict):
        return {key: finite_or_none(value) for key, value in doc.items()}
    if isinstance(doc, (list, tuple)):
        return [finite_or_none(value) for value in doc]
    return doc


class StrictJSONProvider(DefaultJSONProvider):
    """Flask's JSON provider with ``allow_nan=False``: non-finite floats are written as ``null``."""

    def dumps(self, obj: Any, **kwargs: Any) -> str:
        kwargs["allow_nan"] = False
        try:
            return super().dumps(obj, **kwargs)
        except ValueError as exc:
            if "JSON compliant" not in str(exc):
                raise
            log.warning("a response held a non-finite number; written as null")
            return super().dumps(finite_or_none(obj), **kwargs)


def dataset_doc(dataset: Dataset, counts: dict[str, int], owner: str | None = None) -> dict:
    """``owner``: the owning key's name (None: the operator's dataset)."""
    return {"id": dataset.id, "name": dataset.name, "created_at": dataset.created_at, "counts": counts,
            "owner": owner, "visibility": dataset.visibility, "repair": dataset.repair,
            "laplacian": dataset.laplacian or "cotan"}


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
        "quality": mesh.quality,
        "repair": mesh.repair,
        "repair_log": mesh.repair_log,
        "laplacian": mesh.laplacian or "cotan",
    }


def analysis_doc(analysis: Analysis, figures: list[str]) -> dict:
    """``figures`` are stored names; the document lists the PNG figures without ``.png`` (URL:
    figures/<name>.png); their PDF/SVG twins and the tables are listed by GET /api/v1/analyses/<id>/files."""
    figures = [name[:-4] if name.endswith(".png") else name for name in figures
               if "/" not in name and not name.endswith((".pdf", ".svg"))]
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
