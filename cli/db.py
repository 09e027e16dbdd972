"""``scalescope ingest | compute | analyze | worker | db upgrade``: the database-backed batch path.

The commands are shells over :mod:`service.usecases` (which ``scalescope reproduce`` runs too), with the work
dispatched by :func:`workers.dispatch.dispatcher` (Celery when a broker is configured, else the local pool).
"""

from __future__ import annotations

import click

from service.config import get_settings
from service.storage.db import backend_name, ensure_schema
from service.usecases import analyze_dataset, compute_dataset, export_analysis, ingest_dataset
from workers.dispatch import dispatcher

HKS_CONSTANTS = ("4pi2", "4ln10")


def _check_n_boot(ctx, param, value: int) -> int:
    if value != 0 and value < 10:
        raise click.BadParameter("must be 0 (no intervals) or at least 10")
    return value


n_boot_option = click.option(
    "--n-boot", "n_boot", type=int, default=1000, show_default=True, callback=_check_n_boot,
    help="Bootstrap resamples for the intervals and three-way claim verdicts (seeded from --seed; 0: none).")


def _hks_option(f):
    return click.option("--hks-c", "hks_c", type=click.Choice(HKS_CONSTANTS), default="4pi2", show_default=True,
                        help="HKS time-range constant: the paper's 4 pi^2 or Sun et al.'s 4 ln 10.")(f)


def register(group: click.Group) -> None:
    @group.command("ingest")
    @click.argument("dataset_dir", type=click.Path(exists=True, file_okay=False))
    @click.option("--dataset", help="Dataset name (default: the folder's name).")
    def ingest(dataset_dir: str, dataset: str | None) -> None:
        """Store the meshes listed in DATASET_DIR/labels.csv in the database (duplicates are skipped)."""
        summary = ingest_dataset(dataset_dir, dataset=dataset)
        click.echo(f"dataset {summary.dataset!r}: {len(summary.added)} mesh(es) added, "
                   f"{len(summary.duplicates)} already stored ({summary.seconds:.1f} s)")

    @group.command("compute")
    @click.option("--dataset", help="Only this dataset (default: every dataset).")
    @click.option("--K", "K", type=int, default=None, help="Also compute this K (default SCALESCOPE_K).")
    @click.option("--T", "T", type=int, default=None, help="Also compute this T (default SCALESCOPE_T).")
    @_hks_option
    @click.option("--retry-failed", is_flag=True, help="Try failed meshes again.")
    def compute(dataset: str | None, K: int | None, T: int | None, hks_c: str, retry_failed: bool) -> None:
        """Compute spectra and descriptors of every mesh that needs them (Celery if a broker is set, else local)."""
        summary = compute_dataset(dispatcher(), dataset, K=K, T=T, hks_c=hks_c, retry_failed=retry_failed)
        click.echo(f"{summary.submitted} mesh(es) computed via {summary.broker} in {summary.seconds:.1f} s, "
                   f"{summary.failed} failed")

    @group.command("analyze")
    @click.argument("name")
    @click.option("--use-finished", is_flag=True, help="Analyse the finished meshes even if others still compute.")
    @click.option("--out", "out_dir", type=click.Path(file_okay=False),
                  help="Also write results.json, report.md, report.html and figures/ here.")
    @click.option("--K", "K", type=int, default=None)
    @click.option("--T", "T", type=int, default=None)
    @_hks_option
    @click.option("--seed", type=int, default=0, show_default=True)
    @click.option("--n-random", type=int, default=50, show_default=True, help="Random weight vectors (Table 5).")
    @click.option("--descriptor", "descriptors", multiple=True,
                  help="Descriptor NAME to audit (repeatable): HKS, WKS, SIHKS, ShapeDNA, a full key "
                       "(SIHKS/K100/T16) or an imported set. Default: HKS and WKS.")
    @click.option("--primary", default=None,
                  help="The descriptor that gets fingerprints, overlap, robustness, interactions, Shapley "
                       "(default: WKS when listed, else the last --descriptor).")
    @click.option("--exact-budget", type=float, default=None,
                  help="Query x gallery x variant units up to which interactions and Shapley are exact "
                       "(beyond: estimated on a seeded query sample, with standard errors). Default 2e10.")
    @n_boot_option
    def analyze(name: str, use_finished: bool, out_dir: str | None, K, T, hks_c: str, seed: int,
                n_random: int, descriptors: tuple[str, ...], primary: str | None, exact_budget: float | None,
                n_boot: int) -> None:
        """Run the analysis of dataset NAME from the stored descriptors (progress: stage and fraction)."""
        if exact_budget is not None and exact_budget <= 0:
            raise click.BadParameter("must be a positive number of units", param_hint="--exact-budget")
        analysis_id = analyze_dataset(dispatcher(), name, K=K, T=T, hks_c=hks_c, seed=seed, n_random=n_random,
                                      use_finished=use_finished, n_boot=n_boot, descriptors=list(descriptors) or None,
                                      primary=primary, exact_budget=exact_budget)
        click.echo(f"analysis {analysis_id} done")
        if out_dir:
            click.echo(f"wrote {export_analysis(analysis_id, out_dir)}")

    @group.command("worker")
    @click.option("--concurrency", "-c", type=int, default=None, help="Worker processes (default SCALESCOPE_WORKERS).")
    @click.option("--loglevel", default=None, help="Celery log level (default SCALESCOPE_LOG_LEVEL).")
    @click.option("--queues", "-Q", "queues", default="all", show_default=True,
                  help="Kinds of task to consume, comma-separated: mesh, analysis, blocks (or all).")
    def worker(concurrency: int | None, loglevel: str | None, queues: str) -> None:
        """Start a Celery worker (prefork) on CELERY_BROKER_URL."""
        settings = get_settings()
        if not settings.broker_url:
            raise click.UsageError("CELERY_BROKER_URL is not set: without a broker the local pool needs no worker")
        from workers.celery_app import app, parse_queue_kinds

        try:
            names = parse_queue_kinds(queues)
        except ValueError as exc:
            raise click.BadParameter(str(exc), param_hint="--queues") from None
        ensure_schema(settings)
        app.worker_main(["worker", "--pool", "prefork", "-c", str(concurrency or settings.workers),
                         "-Q", ",".join(names), "--loglevel", loglevel or settings.log_level])

    @group.group("db")
    def db_group() -> None:
        """Database schema management."""

    @db_group.command("upgrade")
    def db_upgrade() -> None:
        """Run the Alembic migrations up to the newest revision (alembic upgrade head)."""
        from service.storage.db import upgrade

        settings = get_settings()
        upgrade(settings)
        click.echo(f"{backend_name(settings.database_url)} schema at head")
