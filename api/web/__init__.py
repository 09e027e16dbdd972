"""The dashboard: server-rendered pages over the same database as the API, outside ``/api/v1``.

Pages: ``/`` (datasets and analyses), ``/datasets/<id>`` (meshes, upload, start an analysis),
``/analyses/<id>`` (the report as HTML, downloads, side-by-side comparison), ``/meshes/<id>`` (3D view coloured
by a per-vertex signature, nearest shapes). Templates autoescape (names and labels are untrusted text); the
report body is converted by :mod:`service.report.html` with raw HTML disabled. Every write goes through the
REST API from the page's scripts with the user's key (kept in the tab's sessionStorage, never in a cookie or a
URL). All JavaScript is in ``static/`` (three.js vendored from npm, with its licence): the Content-Security-Policy
forbids inline script and any other origin.

Reads follow ``SCALESCOPE_READ_REQUIRES_KEY``: when set, a page requested without ``Authorization`` is a small
"key needed" page whose script fetches the same URL with the key from sessionStorage and shows the result.

Access follows ``service.access`` as in the API: a page shows only what its viewer may read. With open reads a
page opened without a key is anonymous (team datasets only): a page it may not see (no such id, or someone
else's private dataset: the same answer) is a 404 with the "key needed" shell, so a tab holding a key loads it
with that key; lists and menus leave out the datasets and analyses the viewer may not read.
"""

from __future__ import annotations

import io
import math

import numpy as np
from flask import Response, abort, render_template, request, url_for

from api.caching import etag_of, immutable
from api.state import current_principal, db, settings
from api.web import runs as _runs  # noqa: F401  (the /analyses and /analyses/compare pages, on this blueprint)
from api.web.blueprint import bp, not_found, readable, saliency_curves
from service import access, descriptors
from service.report.html import figure_name, report_body_html, standalone_html
from service.storage import repository as repo
from service.storage.models import MESH_STATUSES

PER_PAGE = 50


def _page_of(session, get, row_id: int, principal):
    """``(row, its dataset, {dataset id: name}, finished analyses)`` for the page of one analysis or mesh (``get``:
    the repository's getter; :func:`not_found` when there is no such row or the viewer may not read it); names
    and analyses of the datasets the viewer may read only."""
    row = get(session, row_id)
    if row is None or not readable(session, principal, row.dataset_id):
        not_found()
    where = access.readable_clause(principal)
    return (row, repo.get_dataset_by_id(session, row.dataset_id), repo.dataset_names(session, where),
            repo.analysis_summaries(session, status="done", where=where))


@bp.route("/")
def index():
    where = access.readable_clause(current_principal())
    with db() as session:
        datasets = repo.list_datasets(session, by_id=True, where=where)
        counts = repo.status_counts(session, [d.id for d in datasets])
        analyses: dict[int, list] = {d.id: [] for d in datasets}
        for row in repo.analysis_summaries(session, where=where):
            analyses.setdefault(row.dataset_id, []).append(row)
        items = [{"id": d.id, "name": d.name, "created_at": d.created_at, "counts": counts[d.id],
                  "analyses": analyses.get(d.id, [])} for d in datasets]
    return render_template("index.html", datasets=items, statuses=MESH_STATUSES)


@bp.route("/datasets/<id:dataset_id>")
def dataset_page(dataset_id: int):
    status = request.args.get("status") or None
    label = request.args.get("class") or None
    flag = request.args.get("flag") or None
    if status is not None and status not in MESH_STATUSES:
        status = None
    page = max(1, min(request.args.get("page", 1, type=int) or 1, 1_000_000))
    principal = current_principal()
    with db() as session:
        dataset = repo.get_dataset_by_id(session, dataset_id)
        if dataset is None or not readable(session, principal, dataset_id):
            not_found()
        counts = repo.status_counts(session, [dataset_id])[dataset_id]
        quality = repo.quality_summary(session, dataset_id)
        flag = flag if flag in quality["counts"] else None
        meshes, total = repo.list_meshes(session, dataset_id=dataset_id, status=status, label=label, flag=flag,
                                         offset=(page - 1) * PER_PAGE, limit=PER_PAGE)
        classes = repo.class_labels(session, dataset_id)
        analyses = repo.analysis_summaries(session, dataset_id)
        info = {"id": dataset.id, "name": dataset.name, "created_at": dataset.created_at,
                "repair": dataset.repair, "laplacian": dataset.laplacian or "cotan"}
        rows = [{"id": m.id, "name": m.name, "label": m.label, "status": m.status, "error": m.error,
                 "n_vertices": m.n_vertices, "n_faces": m.n_faces, "position": m.position,
                 "flags": (m.quality or {}).get("flags") or [], "laplacian": m.laplacian or "cotan",
                 "repaired": m.repair is not None} for m in meshes]
    pages = max(1, math.ceil(total / PER_PAGE))
    return render_template("dataset.html", dataset=info, counts=counts, meshes=rows, total=total, page=page,
                           pages=pages, per_page=PER_PAGE, status=status, label=label, classes=classes,
                           statuses=MESH_STATUSES, analyses=analyses, settings=settings(), quality=quality,
                           flag=flag)


def _retrieval_rows(results: dict) -> list[tuple[str, dict]]:
    retrieval = (results or {}).get("retrieval") or {}
    return [(name, metrics) for name, metrics in retrieval.items() if isinstance(metrics, dict)]


@bp.route("/analyses/<id:analysis_id>")
def analysis_page(analysis_id: int):
    compare_id = request.args.get("compare", type=int)
    principal = current_principal()
    with db() as session:
        analysis, dataset, names, done = _page_of(session, repo.get_analysis, analysis_id, principal)
        done = [r for r in done if r.id != analysis_id]
        figures = repo.figure_names(session, analysis_id)
        body = None
        if analysis.status == "done":
            def resolve(src: str) -> str | None:
                name = figure_name(src)
                if name is None or name not in figures:
                    return None
                return url_for("analyses.analysis_figure", analysis_id=analysis_id, name=name.removesuffix(".png"))

            def resolve_file(href: str) -> str | None:  # figures/x.pdf, tables/x.tex: the API's file URL
                return url_for("analyses.analysis_file", analysis_id=analysis_id, path=href)

            body = report_body_html(analysis.report or "", resolve, resolve_file)
        other = None
        if compare_id is not None and analysis.status == "done":
            row = repo.get_analysis(session, compare_id)
            if (row is not None and row.status == "done" and row.id != analysis_id
                    and readable(session, principal, row.dataset_id)):
                other = {"id": row.id, "dataset": names.get(row.dataset_id), "parameters": row.parameters,
                         "retrieval": dict(_retrieval_rows(row.results))}
        doc = {"id": analysis.id, "dataset_id": analysis.dataset_id, "dataset": dataset.name if dataset else "",
               "status": analysis.status, "stage": analysis.stage, "progress": analysis.progress or 0.0,
               "error": analysis.error, "parameters": analysis.parameters, "created_at": analysis.created_at,
               "finished_at": analysis.finished_at,
               "retrieval": _retrieval_rows(analysis.results) if analysis.status == "done" else []}
    methods = [name for name, _ in doc["retrieval"]]
    if other:
        methods += [m for m in other["retrieval"] if m not in methods]
    return render_template("analysis.html", analysis=doc, body=body, done=done, dataset_names=names, other=other,
                           methods=methods, this_retrieval=dict(doc["retrieval"]))


def compare_saliency_png(a: tuple[str, dict], b: tuple[str, dict]) -> bytes:
    """Saliency s_i over the scale index of both analyses, one panel per descriptor kind, both on each panel."""
    from matplotlib.figure import Figure

    (label_a, sal_a), (label_b, sal_b) = a, b
    kinds = [k for k in sal_a if k in sal_b] or sorted(set(sal_a) | set(sal_b))
    fig = Figure(figsize=(4.2 * max(1, len(kinds)), 3.2), dpi=110, layout="constrained")
    axes = fig.subplots(1, max(1, len(kinds)), squeeze=False)[0]
    for ax, kind in zip(axes, kinds, strict=False):  # one panel per kind
        for label, sal, style in ((label_a, sal_a, "-"), (label_b, sal_b, "--")):
            if kind in sal:
                ax.plot(np.arange(len(sal[kind])), sal[kind], style, marker="o", markersize=3, label=label)
        ax.axhline(0.0, color="#888", linewidth=0.8)
        ax.set_title(f"{kind} saliency")
        ax.set_xlabel("scale index i")
        ax.set_ylabel("s_i (mAP drop)")
        ax.legend(fontsize=8)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    return buffer.getvalue()


@bp.route("/analyses/<id:analysis_id>/compare/<id:other_id>/saliency.png")
def compare_png(analysis_id: int, other_id: int):
    principal = current_principal()
    with db() as session:
        rows = repo.analyses_by_id(session, [analysis_id, other_id])
        if len(rows) != 2 or any(r.status != "done" or not readable(session, principal, r.dataset_id)
                                 for r in rows.values()):
            abort(404)
        a, b = rows[analysis_id], rows[other_id]
        png = compare_saliency_png((f"analysis {a.id}", saliency_curves(a.results)),
                                   (f"analysis {b.id}", saliency_curves(b.results)))
        etag = etag_of("compare", str(a.id), str(a.finished_at), str(b.id), str(b.finished_at))
    return immutable(Response(png, mimetype="image/png"), etag)


@bp.route("/analyses/<id:analysis_id>/report.html")
def analysis_report_html(analysis_id: int):
    """The self-contained report (figures embedded), the same file ``scalescope analyze --out`` writes."""
    principal = current_principal()
    with db() as session:
        analysis = repo.get_analysis(session, analysis_id)
        if analysis is None or analysis.status != "done" or not readable(session, principal, analysis.dataset_id):
            abort(404)
        figures = {name: repo.figure_png(session, analysis_id, name)  # the PNGs: what report.md shows
                   for name in repo.figure_names(session, analysis_id) if "/" not in name
                   and not name.endswith((".pdf", ".svg"))}
        text = standalone_html(analysis.report or "", figures)  # byte for byte the file `analyze --out` writes
    response = Response(text, mimetype="text/html")
    response.headers["Content-Disposition"] = f'attachment; filename="report-{analysis_id}.html"'
    return immutable(response, etag_of("report.html", text))


@bp.route("/meshes/<id:mesh_id>")
def mesh_page(mesh_id: int):
    cfg = settings()
    principal = current_principal()
    with db() as session:
        mesh, dataset, names, analyses = _page_of(session, repo.get_mesh, mesh_id, principal)
        analyses = [r for r in analyses if (r.parameters or {}).get("T", cfg.t) == cfg.t]
        n_spectra = repo.spectrum_count(session, mesh_id)
        info = {"id": mesh.id, "name": mesh.name, "label": mesh.label, "status": mesh.status, "error": mesh.error,
                "n_vertices": mesh.n_vertices, "n_faces": mesh.n_faces, "area": mesh.area, "format": mesh.format,
                "dataset_id": mesh.dataset_id, "dataset": dataset.name if dataset else "",
                "has_file": mesh.format is not None, "has_spectrum": bool(n_spectra),
                "quality": mesh.quality, "repair": mesh.repair, "repair_log": mesh.repair_log,
                "laplacian": mesh.laplacian or "cotan"}
    return render_template("mesh.html", mesh=info, kinds=descriptors.KINDS, T=cfg.t, K=cfg.k, analyses=analyses,
                           dataset_names=names)

