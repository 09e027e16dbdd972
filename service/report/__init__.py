"""The report: ``report.md`` with the paper's Tables 1-6 beside the measured values, the claims and Figures 2-6."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from service.errors import AnalysisError

if TYPE_CHECKING:
    from service.report.figures import MeshProvider

__all__ = ["write_report"]

REPORT_NAME = "report.md"
FIGURE_DIR = "figures"


def write_report(results: Mapping[str, Any], out_dir: Path, *, mesh_provider: MeshProvider | None = None) -> Path:
    """Write ``out_dir/report.md`` and ``out_dir/figures/*.png`` from a results document; return the report path.

    ``mesh_provider(class_name) -> (vertices (n, 3), faces (m, 3), wks (n, T)) or None`` supplies the meshes of
    Figure 6, which is skipped (with a note in the report) without it. Missing optional keys skip their table or
    figure and the report says which; only a ``results`` that is not a mapping is an error.
    """
    if not isinstance(results, Mapping):
        raise AnalysisError(f"the results document must be a mapping (a parsed results.json), got "
                            f"{type(results).__name__}")
    # Imported here, not at the top: the API's pages import service.report.html, which must not pull matplotlib
    # and the analysis statistics into every API process (about 95 MB of each gunicorn worker's memory).
    from service.report.claims import evaluate_claims
    from service.report.figures import render_figures
    from service.report.markdown import render_markdown

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    figures = render_figures(results, out_dir / FIGURE_DIR, mesh_provider=mesh_provider)
    text = render_markdown(results, evaluate_claims(results), figures)
    path = out_dir / REPORT_NAME
    path.write_text(text, encoding="utf-8")
    return path
