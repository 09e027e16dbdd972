"""The report: ``report.md`` with the paper's Tables 1-6 beside the measured values, the claims and Figures 2-6;
``figures/*.png|pdf|svg`` and ``tables/*.tex|csv`` beside it."""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from service.errors import AnalysisError

if TYPE_CHECKING:
    from service.report.figures import MeshProvider

__all__ = ["media_type", "path_stored_name", "report_files", "stored_name_path", "write_report"]

REPORT_NAME = "report.md"
FIGURE_DIR = "figures"
TABLE_DIR = "tables"


def write_report(results: Mapping[str, Any], out_dir: Path, *, mesh_provider: MeshProvider | None = None,
                 processes: int = 2) -> Path:
    """Write ``out_dir/report.md``, ``out_dir/figures/*.{png,pdf,svg}`` and ``out_dir/tables/*.{tex,csv}`` from a
    results document; return the report path.

    ``mesh_provider(class_name) -> (vertices (n, 3), faces (m, 3), wks (n, T)) or None`` supplies the meshes of
    Figure 6, which is skipped (with a note in the report) without it. Missing optional keys skip their table or
    figure and the report says which; only a ``results`` that is not a mapping is an error. ``processes``: figures
    are drawn in a forked pool of that many processes (1: all in this one).
    """
    if not isinstance(results, Mapping):
        raise AnalysisError(f"the results document must be a mapping (a parsed results.json), got "
                            f"{type(results).__name__}")
    # Imported here, not at the top: the API's pages import service.report.html, which must not pull matplotlib
    # and the analysis statistics into every API process (about 95 MB of each gunicorn worker's memory).
    from service.report.claims import evaluate_claims
    from service.report.figures import render_figures
    from service.report.markdown import render_markdown
    from service.report.tables import collecting, write_tables

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    figures = render_figures(results, out_dir / FIGURE_DIR, mesh_provider=mesh_provider, processes=processes)
    with collecting() as tables:
        text = render_markdown(results, evaluate_claims(results), figures)
    write_tables(tables, out_dir)
    path = out_dir / REPORT_NAME
    path.write_text(text, encoding="utf-8")
    return path


# ---- stored report files ----------------------------------------------------------------------------------------
# A report's files are stored one row each (models.Figure); the row's name is the file's path relative to the
# report's figures/ folder for a figure ("fig2_pr.png", "fig2_pr.pdf") and relative to the report for a table
# ("tables/table2_retrieval.tex"), so the names stored before tables existed (PNG file names) keep their meaning.
MEDIA_TYPES = {"png": "image/png", "pdf": "application/pdf", "svg": "image/svg+xml",
               "tex": "application/x-tex", "csv": "text/csv"}
_FIGURE_EXTS, _TABLE_EXTS = ("png", "pdf", "svg"), ("tex", "csv")
_STEM = r"[A-Za-z0-9][A-Za-z0-9_.-]{0,150}"
_PATH = re.compile(rf"^(?:{FIGURE_DIR}/({_STEM})\.(png|pdf|svg)|{TABLE_DIR}/({_STEM})\.(tex|csv))$")


def report_files(out_dir: Path) -> dict[str, bytes]:
    """``{stored name: bytes}`` of the figures (every format) and tables a :func:`write_report` left in ``out_dir``."""
    out_dir = Path(out_dir)
    files: dict[str, bytes] = {}
    for ext in _FIGURE_EXTS:
        files.update({p.name: p.read_bytes() for p in sorted((out_dir / FIGURE_DIR).glob(f"*.{ext}"))})
    for ext in _TABLE_EXTS:
        files.update({f"{TABLE_DIR}/{p.name}": p.read_bytes() for p in sorted((out_dir / TABLE_DIR).glob(f"*.{ext}"))})
    return files


def stored_name_path(name: str) -> str:
    """The path (relative to the report folder) of a stored name: ``fig2_pr.png`` -> ``figures/fig2_pr.png``,
    ``tables/x.tex`` unchanged."""
    return name if name.startswith(f"{TABLE_DIR}/") else f"{FIGURE_DIR}/{name}"


def path_stored_name(path: str) -> str | None:
    """The stored name of a report path (``figures/fig2_pr.pdf`` -> ``fig2_pr.pdf``); None unless ``path`` is
    exactly ``figures/<name>.png|pdf|svg`` or ``tables/<name>.tex|csv`` (no other folder, no ``..``, no slash in
    the name)."""
    match = _PATH.fullmatch(path or "")
    if match is None or ".." in path:
        return None
    return path.removeprefix(f"{FIGURE_DIR}/")


def media_type(path: str) -> str:
    """The media type of a report file by its extension (``application/octet-stream`` when unknown)."""
    return MEDIA_TYPES.get(path.rsplit(".", 1)[-1].lower(), "application/octet-stream")
