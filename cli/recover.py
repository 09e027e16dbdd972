"""``scalescope recover``: one look of the reconciler (workers/reconcile.py), for an operator."""

from __future__ import annotations

import click

from workers.broker import broker_kind


def register(group: click.Group) -> None:
    group.add_command(recover)


@click.command()
@click.option("--dry-run", is_flag=True, help="Only list what would be sent again.")
def recover(dry_run: bool) -> None:
    """Send again the work nobody runs: computing meshes and running analyses whose worker is gone (lease expired),
    and queued ones whose message the broker lost. Every worker does this by itself every
    SCALESCOPE_RECONCILE_SECONDS; this is the same look once, and it prints what it sent."""
    from service.config import get_settings
    from service.storage.db import ensure_schema

    settings = get_settings()
    ensure_schema(settings)
    if broker_kind(settings) == "local":
        _local(settings)
        return
    from workers.celery_app import app
    from workers.reconcile import reconcile_once

    report = reconcile_once(settings, app=app, dry_run=dry_run)
    if report.skipped:
        raise click.ClickException("a worker's reconciler is looking right now (it holds the lock): try again")
    verb = "would send again" if dry_run else "sent again"
    for line in report.lines():
        click.echo(f"{verb}: {line}")
    note = "" if report.broker_inspected else " (queued work not compared with the broker: none old enough, " \
                                              "or the broker is not Redis)"
    click.echo(f"{report.total} job(s) {verb}{note}")
    if report.publish_errors:
        raise click.ClickException(f"{report.publish_errors} message(s) could not be sent (is the broker up?); "
                                   f"they stay queued and the next look sends them")


def _local(settings) -> None:
    """Without a broker work runs inside the process that asked for it and ends with it: nothing to re-send."""
    from service.storage import leases
    from service.storage.db import session_scope

    with session_scope(settings) as session:
        meshes = [r.id for r in leases.active_rows(session, "mesh")]
        analyses = [r.id for r in leases.active_rows(session, "analysis")]
    click.echo("no broker (CELERY_BROKER_URL unset): the embedded pool runs work in the process that asked for it, "
               "so there is nothing to send again.")
    if meshes or analyses:
        click.echo(f"left computing by an interrupted run: meshes {meshes or 'none'}, analyses {analyses or 'none'};"
                   f" `scalescope compute` computes such meshes again, `scalescope analyze` starts a new analysis")
