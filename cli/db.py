"""``scalescope ingest | compute | worker | db upgrade``: the database-backed batch path.

The commands are shells over :mod:`service.usecases` (which ``scalescope reproduce`` runs too), with the work
dispatched by :func:`workers.dispatch.dispatcher` (Celery when a broker is configured, else the local pool).
"""

from __future__ import annotations

import click

from cli.options import HKS_CONSTANTS, hks_option, n_boot_option, repair_options  # noqa: F401  (re-exported)
from service.config import get_settings
from service.storage.db import backend_name, ensure_schema
from service.usecases import compute_dataset, ingest_dataset, repair_document
from workers.broker import broker_kind
from workers.dispatch import dispatcher

_hks_option = hks_option  # the one declaration lives in cli/options.py (shared with the remote commands)


def repair_choice(repair, weld_tolerance, min_component_share):
    """The repair policy the options ask for: ``...`` when none is given (each dataset's default), else
    :func:`service.usecases.repair_document` of them (overrides without --repair are refused there)."""
    if repair is None and weld_tolerance is None and min_component_share is None:
        return ...
    return repair_document(repair, weld_tolerance=weld_tolerance, min_component_share=min_component_share)


def echo_refusals(failures) -> None:
    """One line per failure code of the dataset(s): how many meshes, and an example reason."""
    for code, (n, example) in sorted((failures or {}).items()):
        click.echo(f"  {n} mesh(es) refused [{code}]: {example}", err=True)


def register(group: click.Group) -> None:
    @group.command("ingest")
    @click.argument("dataset_dir", type=click.Path(exists=True, file_okay=False))
    @click.option("--dataset", help="Dataset name (default: the folder's name).")
    @repair_options
    def ingest(dataset_dir: str, dataset: str | None, repair, weld_tolerance, min_component_share,
               laplacian) -> None:
        """Store the meshes listed in DATASET_DIR/labels.csv in the database (duplicates are skipped) and measure
        their quality; --repair / --laplacian say how their spectra will be computed."""
        summary = ingest_dataset(dataset_dir, dataset=dataset, laplacian=laplacian,
                                 repair=repair_choice(repair, weld_tolerance, min_component_share))
        click.echo(f"dataset {summary.dataset!r}: {len(summary.added)} mesh(es) added, "
                   f"{len(summary.duplicates)} already stored ({summary.seconds:.1f} s)")

    @group.command("compute")
    @click.option("--dataset", help="Only this dataset (default: every dataset).")
    @click.option("--K", "K", type=int, default=None, help="Also compute this K (default SCALESCOPE_K).")
    @click.option("--T", "T", type=int, default=None, help="Also compute this T (default SCALESCOPE_T).")
    @_hks_option
    @click.option("--retry-failed", is_flag=True, help="Try failed meshes again.")
    @repair_options
    def compute(dataset: str | None, K: int | None, T: int | None, hks_c: str, retry_failed: bool, repair,
                weld_tolerance, min_component_share, laplacian) -> None:
        """Compute spectra and descriptors of every mesh that needs them (Celery if a broker is set, else local).

        With --repair / --no-repair / --laplacian, meshes stored with other options are computed again."""
        summary = compute_dataset(dispatcher(), dataset, K=K, T=T, hks_c=hks_c, retry_failed=retry_failed,
                                  repair=repair_choice(repair, weld_tolerance, min_component_share),
                                  laplacian=laplacian)
        click.echo(f"{summary.submitted} mesh(es) computed via {summary.broker} in {summary.seconds:.1f} s, "
                   f"{summary.failed} failed")
        echo_refusals(summary.dataset_failures)

    @group.command("worker")
    @click.option("--concurrency", "-c", type=int, default=None, help="Worker processes (default SCALESCOPE_WORKERS).")
    @click.option("--loglevel", default=None, help="Celery log level (default SCALESCOPE_LOG_LEVEL).")
    @click.option("--queues", "-Q", "queues", default="all", show_default=True,
                  help="Kinds of task to consume, comma-separated: mesh, analysis, blocks (or all).")
    def worker(concurrency: int | None, loglevel: str | None, queues: str) -> None:
        """Start a Celery worker (prefork) on CELERY_BROKER_URL."""
        settings = get_settings()
        if broker_kind(settings) == "local":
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
