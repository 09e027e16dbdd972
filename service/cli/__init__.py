"""The ``scalescope`` command: one click group, each family of subcommands in its own module."""

from __future__ import annotations

import importlib
import sys

import click

from service.errors import ScaleScopeError

# Each module defines ``register(group)``; kept as a list so that every family lives in its own file.
_COMMAND_MODULES = [
    "service.cli.reproduce",
    "service.cli.dataset",
    "service.cli.db",
    "service.cli.server",
    "service.cli.upload",
    "service.cli.bench",
    "service.cli.descriptors",
]


@click.group()
@click.version_option(package_name="scalescope")
def cli() -> None:
    """ScaleScope: frequency-scale saliency audits of HKS/WKS shape retrieval."""


for _name in _COMMAND_MODULES:
    try:
        _module = importlib.import_module(_name)
    except ModuleNotFoundError as exc:
        if exc.name != _name:  # a real missing dependency inside the module must surface
            raise
        continue
    _module.register(cli)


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
