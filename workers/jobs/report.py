"""The analysis job's documents beyond the suite's: results["quality"], results["config"], and the rendered report
(report.md, figures in every format, tables) with the meshes its saliency figures draw."""

from __future__ import annotations

import tempfile
from collections.abc import Callable
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import TYPE_CHECKING, Any

from service.analysis.request import AnalysisRequest
from service.config import Settings
from service.descriptors import DescriptorParams, per_vertex
from service.mesh import load_mesh
from service.retrieval import evaluate
from service.storage import repository as repo
from service.storage.db import backend_name, session_scope
from service.usecases import repair_policy
from workers.broker import broker_kind

if TYPE_CHECKING:
    from service.analysis import Collection

VERSIONS_OF = ("scalescope", "numpy", "scipy", "trimesh", "sqlalchemy", "celery")  # results["config"]["versions"]


def quality_document(settings: Settings, collection: Collection, bulk: repo.DescriptorMatrices,
                     request: AnalysisRequest) -> dict:
    """results["quality"] of the analysed shapes (service.analysis.quality), for the primary descriptor."""
    # the analysis stack (SciPy's stats) and the report (matplotlib) load when an analysis runs, not with every
    # worker and CLI process that imports the jobs
    from service.analysis.quality import quality_section
    from service.analysis.suite import resolve_descriptors

    _, primary, matrices, _ = resolve_descriptors(collection, request.descriptors, request.primary, K=request.K,
                                                  T=request.T, hks_c=request.hks_c)
    with session_scope(settings) as session:
        rows = repo.mesh_quality_rows(session, bulk.mesh_ids)
    ordered = [rows.get(int(i), (None, None, "cotan")) for i in bulk.mesh_ids]
    return quality_section(collection.names, [r[0] for r in ordered], [r[1] for r in ordered],
                           [request.laplacian] * len(ordered), primary=primary,
                           ap=evaluate(matrices[primary], collection.labels).ap, codes=collection.codes,
                           seed=request.seed, n_boot=request.n_boot)


def config_document(settings: Settings, dataset_name: str, request: AnalysisRequest, bulk: repo.DescriptorMatrices,
                    counts: dict[str, int]) -> dict:
    """results["config"]: the parameters, the solvers and package versions, the dataset and where it ran."""
    versions = {}
    for package in VERSIONS_OF:
        try:
            versions[package] = version(package)
        except PackageNotFoundError:
            versions[package] = None
    with session_scope(settings) as session:
        solvers = repo.solvers_used(session, bulk.mesh_ids)
    return {
        "K": request.K,
        "T": request.T,
        "hks_c": request.hks_c,
        "wks_sigma": "paper",
        "seed": request.seed,
        "n_random": request.n_random,
        "n_boot": request.n_boot,
        "solver": solvers,
        "versions": versions,
        "dataset": dataset_name,
        "laplacian": request.laplacian,
        "n_shapes": len(bulk.mesh_ids),
        "n_classes": len(set(bulk.labels)),
        "n_failed": counts["failed"],
        "database": backend_name(settings.database_url),
        "broker": broker_kind(settings),
    }


def render_report(results: dict, settings: Settings, dataset_id: int) -> tuple[str, dict[str, bytes]]:
    """``write_report`` into a temp dir; returns (report.md text, {stored name: bytes}): the figures in every
    format and the tables (names as ``service.report.report_files`` gives them)."""
    from service.report import report_files, write_report  # see quality_document

    with tempfile.TemporaryDirectory(prefix="scalescope-report-") as tmp:
        config = results.get("config") or {}
        provider = make_mesh_provider(settings, dataset_id, K=config.get("K"), T=config.get("T"))
        path = Path(write_report(results, tmp, mesh_provider=provider))
        report_file = path if path.is_file() else Path(tmp) / "report.md"
        report_md = report_file.read_text(encoding="utf-8")
        figures = report_files(Path(tmp))
    return report_md, figures


def make_mesh_provider(settings: Settings, dataset_id: int, *, K: int | None = None,
                       T: int | None = None) -> Callable[[str], Any]:
    """``mesh_provider(class_name) -> (mesh, per-vertex WKS (n, T))`` for the report's saliency figures.

    Loads the first finished mesh of that class (by position) with its stored spectrum; None if there is none.
    ``K``, ``T``: the analysis' own (default the server's ``SCALESCOPE_K`` / ``SCALESCOPE_T``), so that Figure 6
    draws the scales the analysis measured.
    """
    K, T = int(K or settings.k), int(T or settings.t)

    def provider(class_name: str):
        with session_scope(settings) as session:
            meshes, _ = repo.list_meshes(session, dataset_id=dataset_id, status="done", label=class_name, limit=None)
            # descriptor-only shapes have no mesh to draw, point clouds no surface
            meshes = [m for m in meshes if m.sha256 is not None and m.n_faces != 0]
            if not meshes:
                return None
            mesh_id, repair, laplacian = meshes[0].id, meshes[0].repair, meshes[0].laplacian or "cotan"
            data, fmt, name = repo.mesh_bytes(session, mesh_id)
            spectrum = repo.load_spectrum(session, mesh_id)
        # the geometry its spectrum was computed on (repaired when it asked for repair)
        mesh = load_mesh(data, fmt=fmt, name=name, repair=repair_policy(repair), laplacian=laplacian)
        params = DescriptorParams("WKS", K=min(K, len(spectrum.eigenvalues)), T=T)
        return mesh, per_vertex(spectrum, params)

    return provider
