"""Analyses: start one on a dataset, follow it, read its results document, report and figures."""

from __future__ import annotations

import logging
import re

from flask import Response, json

from api import jobs, schemas
from api.caching import etag_of, immutable
from api.datasets import require_dataset
from api.openapi import LOCATION, Blueprint, get, keyed
from api.problems import Problem
from api.serialize import analysis_doc
from api.state import current_caller, current_principal, db, settings
from service import access
from service.analysis.request import AnalysisRequest
from service.errors import AnalysisError
from service.pipeline import descriptor_grid
from service.storage import repository as repo
from service.storage.models import Analysis

blp = Blueprint("analyses", __name__, description="Saliency analyses, their results, report and figures")
log = logging.getLogger("api.analyses")
_FIGURE_NAME = re.compile(r"^[A-Za-z0-9_.-]{1,200}$")


def require_analysis(session, analysis_id: int, need: str = "read") -> Analysis:
    """The analysis if the caller may ``need`` its dataset: 404 ``analysis_not_found`` when it does not exist or
    belongs to someone else's private dataset, 403 when the caller may read but not write it."""
    principal = current_caller() if need != "read" else current_principal()
    return access.require_analysis(session, principal, analysis_id, need)


def require_done(analysis: Analysis, what: str) -> None:
    if analysis.status != "done":
        detail = f"analysis {analysis.id} is {analysis.status}"
        detail += (f" ({analysis.error})" if analysis.error
                   else f" at stage {analysis.stage!r}" if analysis.stage else "")
        raise Problem(409, f"{detail}: its {what} exists once it is done", code="analysis_not_done")


@keyed(blp, "POST", "/api/v1/datasets/<id:dataset_id>/analyses", schemas.Analysis, body=schemas.AnalysisCreate,
       status=202, errors=(401, 403, 404, 409, 422), headers=LOCATION)
def start_analysis(body, dataset_id: int):
    """Queue an analysis of the dataset's finished descriptors (K, T default to the server's settings).

    The job refuses to run while meshes are queued or computing unless `use_finished` is true; that refusal
    shows as status `failed` with its reason.
    """
    cfg = settings()
    try:
        request = AnalysisRequest.create(cfg, **{k: v for k, v in body.items() if k != "descriptor"})
    except AnalysisError as exc:
        raise Problem(422, exc.detail, code="invalid_parameters") from exc
    grid = descriptor_grid(cfg.k, cfg.t)
    if (request.K, request.T) not in grid:
        raise Problem(409, f"(K={request.K}, T={request.T}) is not a computed parameter set; the workers compute "
                      f"(K, T) in {grid}", code="parameters_not_computed")
    with db() as session:
        dataset = require_dataset(session, dataset_id, "write")
        _require_descriptors(session, dataset_id, list(request.descriptors or ()))
        analysis = repo.create_analysis(session, dataset, request.to_params(), owner_key_id=current_caller().key_id)
        doc = analysis_doc(analysis, [])
    try:
        jobs.submit_analysis(cfg, doc["id"])
    except Exception:
        log.exception("analysis %s stored but not dispatched", doc["id"])
    return doc, 202, {"Location": f"/api/v1/analyses/{doc['id']}"}


def _require_descriptors(session, dataset_id: int, names: list[str]) -> None:
    """422 naming the descriptors the dataset does not have, with a "did you mean" (built-in families and their
    full keys are always there), before any analysis row is stored."""
    from service.descriptor_names import check_descriptor_names, unknown_names
    from service.errors import NotFoundError

    if not unknown_names(names, ()):
        return
    try:
        check_descriptor_names(names, [s.name for s in repo.list_descriptor_sets(session, dataset_id)],
                               dataset=dataset_id)
    except NotFoundError as exc:
        raise Problem(422, exc.detail, code="descriptor_not_found") from exc


@get(blp, "/api/v1/analyses/<id:analysis_id>", schemas.Analysis, errors=(404,))
def show_analysis(analysis_id: int):
    """Status (queued, running, done, failed), stage, progress 0-1, timings, error, figure names."""
    with db() as session:
        analysis = require_analysis(session, analysis_id)
        return analysis_doc(analysis, repo.figure_names(session, analysis_id))


@keyed(blp, "DELETE", "/api/v1/analyses/<id:analysis_id>", status=204, errors=(401, 403, 404, 409))
def delete_analysis(analysis_id: int):
    """Delete an analysis with its report and figures: the writers of its dataset (as for starting one). 409
    while it is queued or running."""
    with db() as session:
        analysis = require_analysis(session, analysis_id, "write")
        if analysis.status in ("queued", "running"):
            raise Problem(409, f"analysis {analysis_id} is {analysis.status}: delete it once it is done or failed",
                          code="analysis_running")
        repo.delete_analysis(session, analysis_id)
    return ""


@get(blp, "/api/v1/analyses/<id:analysis_id>/results", schemas.AnalysisResults, errors=(404, 409),
     description="the whole results document")
def analysis_results(analysis_id: int):
    """The results document: saliency, scale_groups, fingerprints, overlap, retrieval, robustness, ..."""
    with db() as session:
        analysis = require_analysis(session, analysis_id)
        require_done(analysis, "results document")
        body = json.dumps(analysis.results)
    return immutable(Response(body, mimetype="application/json"), etag_of("results", body))


@get(blp, "/api/v1/analyses/<id:analysis_id>/report", errors=(404, 409),
     description="report.md", content_type="text/markdown")
def analysis_report(analysis_id: int):
    """The report as Markdown (figures are referenced as `figures/<name>.png`)."""
    with db() as session:
        analysis = require_analysis(session, analysis_id)
        require_done(analysis, "report")
        report = analysis.report or ""
    return immutable(Response(report, mimetype="text/markdown"), etag_of("report.md", report))


@get(blp, "/api/v1/analyses/<id:analysis_id>/figures/<string:name>.png", errors=(404, 409),
     description="the figure", content_type="image/png")
def analysis_figure(analysis_id: int, name: str):
    """One figure of the report as PNG (names in the analysis document's `figures`)."""
    with db() as session:
        analysis = require_analysis(session, analysis_id)
        require_done(analysis, "figures")
        names = repo.figure_names(session, analysis_id)
        # Stored names may carry the .png suffix or not: accept the URL either way (a PDF/SVG twin is a file,
        # not a PNG: GET .../files/figures/<name>.pdf).
        ok = _FIGURE_NAME.match(name) and not name.endswith((".pdf", ".svg"))
        candidates = [n for n in (name, f"{name}.png") if n in names] if ok else []
        png = repo.figure_png(session, analysis_id, candidates[0]) if candidates else None
        if png is None:
            raise Problem(404, f"analysis {analysis_id} has no figure {name!r}; it has {names}",
                          code="figure_not_found")
    return immutable(Response(png, mimetype="image/png"), etag_of("figure", png))


@get(blp, "/api/v1/analyses/<id:analysis_id>/files", schemas.ReportFile(many=True), errors=(404, 409),
     description="every stored file of the report")
def analysis_files(analysis_id: int):
    """The report's files: each figure as PNG, PDF and SVG (`figures/…`) and each table as LaTeX (booktabs) and
    CSV (`tables/…`), with size and media type; fetch one with `GET /api/v1/analyses/<id>/files/<path>`."""
    from service.report import media_type, stored_name_path

    with db() as session:
        analysis = require_analysis(session, analysis_id)
        require_done(analysis, "report files")
        rows = repo.figure_sizes(session, analysis_id)
    out = [{"path": stored_name_path(n if "." in n else f"{n}.png"), "size": size} for n, size in rows]
    return [{**f, "media_type": media_type(f["path"])} for f in sorted(out, key=lambda f: f["path"])]


@get(blp, "/api/v1/analyses/<id:analysis_id>/files/<path:path>", errors=(404, 409),
     description="one report file (figure PNG/PDF/SVG, table TeX/CSV)", content_type="application/octet-stream")
def analysis_file(analysis_id: int, path: str):
    """One file of the report by its path from `GET /api/v1/analyses/<id>/files`: `figures/<name>.png|pdf|svg` or
    `tables/<name>.tex|csv` (any other path is a 404 `report_file_not_found`), with its media type."""
    from service.report import media_type, path_stored_name

    name = path_stored_name(path)
    with db() as session:
        analysis = require_analysis(session, analysis_id)
        require_done(analysis, "report files")
        data = repo.figure_png(session, analysis_id, name) if name else None
        if data is None and name and name.endswith(".png") and "/" not in name:  # stored before the suffix
            data = repo.figure_png(session, analysis_id, name.removesuffix(".png"))
    if data is None:
        raise Problem(404, f"analysis {analysis_id} has no report file {path[:200]!r}; GET /api/v1/analyses/"
                           f"{analysis_id}/files lists them", code="report_file_not_found")
    response = immutable(Response(data, mimetype=media_type(path)), etag_of("file", path, data))
    if path.endswith(".svg"):  # an SVG opened from here is a document of this origin: no script, no fetch
        response.headers["Content-Security-Policy"] = "default-src 'none'; style-src 'unsafe-inline'"
    if path.endswith((".tex", ".csv", ".pdf")):
        response.headers["Content-Disposition"] = f'attachment; filename="{path.rsplit("/", 1)[-1]}"'
    return response
