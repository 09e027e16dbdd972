"""The ``scalescope`` command: one click group, each family of subcommands in its own module (a shell over
:mod:`service.usecases` and the core, beside ``api`` and ``workers``; options that have an environment variable
show it in ``--help``).

The group imports a command's module only when that command runs or shows its help (:class:`cli.lazy.LazyGroup`):
``scalescope --help`` lists every command from :data:`COMMANDS` and ``scalescope upload`` loads no database, queue,
web or SciPy module (tests/unit/test_cli_start.py)."""

from __future__ import annotations

import sys

import click

from cli.lazy import Lazy, LazyGroup
from cli.options import CONTEXT_SETTINGS
from service.errors import ScaleScopeError

# name -> the register function(s) of its module, and the first sentence of its help (``scalescope --help``)
COMMANDS: dict[str, Lazy] = {
    "reproduce": Lazy(("cli.reproduce:register",),
                      "Reproduce the paper's tables and figures on the labelled meshes of DATASET_DIR."),
    "dataset": Lazy(("cli.dataset:register", "cli.access:register"),
                    "Create a dataset folder with a labels.csv that `scalescope reproduce` reads; share a stored "
                    "dataset (share, unshare, visibility, owner, access)."),
    "ingest": Lazy(("cli.db:register",),
                   "Store the meshes listed in DATASET_DIR/labels.csv in the database (duplicates are skipped) and "
                   "measure their quality; --repair / --laplacian say how their spectra will be computed."),
    "compute": Lazy(("cli.db:register",),
                    "Compute spectra and descriptors of every mesh that needs them (Celery if a broker is set, else "
                    "local)."),
    "worker": Lazy(("cli.db:register",), "Start a Celery worker (prefork) on CELERY_BROKER_URL."),
    "db": Lazy(("cli.db:register",), "Database schema management."),
    "analyze": Lazy(("cli.analyses:register",),
                    "Run the analysis of dataset NAME from the stored descriptors (progress: stage and fraction)."),
    "analyses": Lazy(("cli.analyses:register",), "Analyses stored in the database."),
    "report": Lazy(("cli.analyses:register",),
                   "Write the stored report of analysis ANALYSIS_ID (as the database holds it) into --out."),
    "descriptors": Lazy(("cli.descriptors:register",),
                        "Imported descriptor matrices (.npz with names, labels, X and optional scales)."),
    "serve": Lazy(("cli.server:register",),
                  "Run the REST API locally (threaded Werkzeug server; deployments use `gunicorn api.wsgi:app`)."),
    "apikey": Lazy(("cli.server:register",),
                   "Manage API keys (stored as sha256; the key itself is printed once, at creation)."),
    "upload": Lazy(("cli.upload:register",),
                   "Upload every mesh of DIR into a dataset of a ScaleScope server (resumable: re-run to finish)."),
    "remote": Lazy(("cli.remote:register",),
                   "Start analyses and read results and reports on a ScaleScope server over its REST API."),
    "recover": Lazy(("cli.recover:register",),
                    "Send again the work nobody runs: computing meshes and running analyses whose worker is gone "
                    "(lease expired), and queued ones whose message the broker lost."),
    "bench": Lazy(("cli.bench:register",), "Run one benchmark, or all of them in turn."),
}


@click.group(cls=LazyGroup, lazy=COMMANDS, context_settings=CONTEXT_SETTINGS)
@click.version_option(package_name="scalescope")
def cli() -> None:
    """ScaleScope: frequency-scale saliency audits of HKS/WKS shape retrieval."""


def main() -> None:
    """Entry point: ScaleScope errors become one clear line and exit code 2, not a traceback."""
    try:
        cli.main(standalone_mode=False)
    except click.exceptions.Abort:
        click.echo("aborted", err=True)
        sys.exit(130)
    except click.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code)
    except ScaleScopeError as exc:
        click.echo(f"error [{exc.code}]: {exc.detail}", err=True)
        sys.exit(2)
