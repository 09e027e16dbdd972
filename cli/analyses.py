"""``scalescope analyze | analyses list | report``: analyses in the configured database.

``analyze`` is a shell over :func:`service.usecases.analyze_dataset` (the descriptor names are checked first, so
a typo earns a "did you mean" and leaves no analysis row behind); ``report`` writes a stored analysis' files
(:func:`service.usecases.export_analysis`); ``analyses list`` shows every analysis of every dataset with its
parameters, status, headline mAPs and claim verdict counts.
"""

from __future__ import annotations

import json
from collections import Counter
from typing import Any

import click

from cli.options import analysis_options, analysis_request
from service.analysis.request import DEFAULTS, AnalysisRequest
from service.config import get_settings
from service.descriptors import DEFAULT_DESCRIPTORS
from service.storage.db import ensure_schema, session_scope


def check_names(dataset: str, names: list[str] | None, settings) -> None:
    """``descriptor_not_found`` with "did you mean" for a NAME the dataset does not have (nothing stored)."""
    if not names:
        return
    from service.descriptor_names import check_descriptor_names, unknown_names
    from service.storage import repository as repo

    ensure_schema(settings)
    with session_scope(settings) as session:
        ds = repo.require_dataset(session, dataset)
        if unknown_names(names, ()):  # only then are the imported sets worth reading
            check_descriptor_names(names, [s.name for s in repo.list_descriptor_sets(session, ds.id)],
                                   dataset=dataset)


def headline(results: dict[str, Any] | None) -> tuple[dict[str, float], Counter]:
    """(mAP of every retrieval entry, verdict counts of the claims) of a results document."""
    results = results or {}
    maps = {name: entry["mAP"] for name, entry in (results.get("retrieval") or {}).items()
            if isinstance(entry, dict) and isinstance(entry.get("mAP"), (int, float))}
    return maps, Counter(str(c.get("verdict")) for c in results.get("claims") or [] if isinstance(c, dict))


def _params_text(params: dict[str, Any]) -> str:
    names = params.get("descriptors") or DEFAULT_DESCRIPTORS
    text = f"{'+'.join(names)} K={params.get('K')} T={params.get('T')} seed={params.get('seed')}"
    text += f" n_boot={params.get('n_boot', DEFAULTS.n_boot)}"
    return text + (f" primary={params['primary']}" if params.get("primary") else "")


def register(group: click.Group) -> None:
    @group.command("analyze")
    @click.argument("name")
    @click.option("--out", "out_dir", type=click.Path(file_okay=False),
                  help="Also write results.json, report.md, report.html, figures/ and tables/ here.")
    @analysis_options
    def analyze(name: str, out_dir: str | None, quiet: bool, **options: Any) -> None:
        """Run the analysis of dataset NAME from the stored descriptors (progress: stage and fraction)."""
        from service.usecases import analyze_dataset, export_analysis
        from workers.dispatch import dispatcher

        settings = get_settings()
        request = AnalysisRequest.create(settings, **analysis_request(options))
        check_names(name, list(request.descriptors or ()), settings)
        analysis_id = analyze_dataset(dispatcher(settings), name, request, settings=settings, progress=not quiet)
        click.echo(f"analysis {analysis_id} done")
        if out_dir:
            click.echo(f"wrote {export_analysis(analysis_id, out_dir, settings=settings)}")

    @group.group("analyses")
    def analyses_group() -> None:
        """Analyses stored in the database."""

    @analyses_group.command("list")
    @click.option("--dataset", default=None, help="Only this dataset (default: every dataset).")
    @click.option("--status", type=click.Choice(["queued", "running", "done", "failed"]), default=None)
    @click.option("--json", "as_json", is_flag=True, help="One JSON document instead of the table.")
    def analyses_list(dataset: str | None, status: str | None, as_json: bool) -> None:
        """Every analysis (all datasets): id, dataset, status, parameters, headline mAPs, claim verdicts."""
        from service.storage import repository as repo

        settings = get_settings()
        ensure_schema(settings)
        rows = []
        with session_scope(settings) as session:
            dataset_id = repo.require_dataset(session, dataset).id if dataset else None
            for analysis in repo.list_analyses(session, dataset_id, status):
                maps, verdicts = headline(analysis.results if analysis.status == "done" else None)
                rows.append({"id": analysis.id, "dataset": analysis.dataset.name, "status": analysis.status,
                             "parameters": analysis.parameters, "mAP": maps, "verdicts": dict(verdicts),
                             "error": analysis.error,
                             "created_at": analysis.created_at.isoformat() if analysis.created_at else None})
        if as_json:
            click.echo(json.dumps(rows, indent=2, default=str))
            return
        if not rows:
            click.echo("no analysis" + (f" of dataset {dataset!r}" if dataset else ""))
            return
        for row in rows:
            maps = " ".join(f"{k}={v:.3f}" for k, v in row["mAP"].items())
            verdicts = ", ".join(f"{n} {v}" for v, n in sorted(row["verdicts"].items()))
            detail = row["error"] if row["status"] == "failed" else f"mAP {maps}" + (f"; {verdicts}" if verdicts
                                                                                   else "")
            click.echo(f"{row['id']:>5}  {row['dataset']}  {row['status']:<7} {_params_text(row['parameters'])}"
                       f"\n       {detail}")

    @group.command("report")
    @click.argument("analysis_id", type=int)
    @click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False),
                  help="Where results.json, report.md, report.html, figures/ and tables/ go.")
    def report(analysis_id: int, out_dir: str) -> None:
        """Write the stored report of analysis ANALYSIS_ID (as the database holds it) into --out."""
        from service.usecases import export_analysis

        click.echo(f"wrote {export_analysis(analysis_id, out_dir, settings=get_settings())}")
