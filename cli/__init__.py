"""The ``scalescope`` command: one click group, each family of subcommands in its own module (a shell over
:mod:`service.usecases` and the core, beside ``api`` and ``workers``; options that have an environment variable
show it in ``--help``)."""

from __future__ import annotations

import sys

import click

from cli.options import CONTEXT_SETTINGS
from service.errors import ScaleScopeError


@click.group(context_settings=CONTEXT_SETTINGS)
@click.version_option(package_name="scalescope")
def cli() -> None:
    """ScaleScope: frequency-scale saliency audits of HKS/WKS shape retrieval."""


def _register_commands(group: click.Group) -> None:
    """Every family of subcommands, each from its own module, in the order ``scalescope --help`` lists them."""
    from cli import access, analyses, bench, dataset, db, descriptors, recover, reproduce, server, upload

    for module in (reproduce, dataset, access, db, analyses, descriptors, server, upload, recover, bench):
        module.register(group)


_register_commands(cli)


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
