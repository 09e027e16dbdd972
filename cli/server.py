"""``scalescope serve`` (the API for local use) and ``scalescope apikey create|revoke|list|role``."""

from __future__ import annotations

import click


def register(group: click.Group) -> None:
    group.add_command(serve)
    group.add_command(apikey)


@click.command()
@click.option("--host", default="127.0.0.1", show_default=True, help="Interface to listen on.")
@click.option("--port", default=8000, show_default=True, type=click.IntRange(0, 65535))
@click.option("--debug", is_flag=True, help="Flask's debugger and reloader (never in deployment).")
def serve(host: str, port: int, debug: bool) -> None:
    """Run the REST API locally (threaded Werkzeug server; deployments use `gunicorn api.wsgi:app`)."""
    from api import create_app
    from service.config import get_settings
    from service.storage.db import ensure_schema

    settings = get_settings()
    ensure_schema(settings)  # a fresh SQLite file or database works without a separate migrate step
    app = create_app(settings)
    click.echo(f"ScaleScope on http://{host}:{port}/ (dashboard; API under /api/v1, OpenAPI at /openapi.json)",
               err=True)
    app.run(host=host, port=port, debug=debug, threaded=True, use_reloader=debug)


ROLES = ("reader", "writer", "admin")  # service.storage.models.ROLES (not imported here: --help stays fast)


@click.group()
def apikey() -> None:
    """Manage API keys (stored as sha256; the key itself is printed once, at creation).

    Roles: a reader reads; a writer also creates datasets (it owns them) and writes into its own datasets and
    those shared with it; an admin does everything (README "Security model")."""


def operator_session():
    """One unit of work on the database of DATABASE_URL (schema brought up to date): the operator's access."""
    from service.config import get_settings
    from service.storage.db import ensure_schema, session_scope

    settings = get_settings()
    ensure_schema(settings)
    return session_scope(settings)


@apikey.command("create")
@click.argument("name")
@click.option("--role", type=click.Choice(ROLES), default="writer", show_default=True,
              help="reader: reads only; writer: creates datasets and writes into its own and shared ones; "
                   "admin: everything.")
def apikey_create(name: str, role: str) -> None:
    """Create a key called NAME and print it (only now: it cannot be shown again)."""
    from service.storage import repository as repo

    name = name.strip()
    if not name or len(name) > 200 or not name.isprintable():
        raise click.BadParameter("a key name is 1 to 200 printable characters", param_hint="NAME")
    with operator_session() as session:
        _, plaintext = repo.create_api_key(session, name, role)
    click.echo(plaintext)  # alone on standard output: KEY=$(scalescope apikey create NAME)
    click.echo(f"key {name!r} ({role}) created; store it now, it is not shown again", err=True)


@apikey.command("role")
@click.argument("name")
@click.argument("role", type=click.Choice(ROLES))
def apikey_role(name: str, role: str) -> None:
    """Give the key NAME the role ROLE (from its next request on; the datasets it owns stay its own)."""
    from service.storage import repository as repo

    with operator_session() as session:
        before = repo.require_api_key(session, name).role
        repo.set_api_key_role(session, name, role)
    click.echo(f"key {name!r}: {before} -> {role}")


@apikey.command("revoke")
@click.argument("name")
def apikey_revoke(name: str) -> None:
    """Revoke the key NAME (requests with it get 401 from now on)."""
    from service.storage import repository as repo

    with operator_session() as session:
        row = repo.revoke_api_key(session, name)
        when = row.revoked_at
    click.echo(f"key {name!r} revoked at {when.isoformat()}")


@apikey.command("list")
def apikey_list() -> None:
    """Name, prefix, role, creation time and state of every key (never the key itself)."""
    from service.storage import repository as repo

    with operator_session() as session:
        rows = [(k.name, k.prefix, k.role, k.created_at, k.revoked_at) for k in repo.list_api_keys(session)]
    if not rows:
        click.echo("no API keys")
        return
    for name, prefix, role, created, revoked in rows:
        state = f"revoked {revoked:%Y-%m-%d %H:%M}" if revoked else "active"
        click.echo(f"{name}\t{prefix}...\t{role}\tcreated {created:%Y-%m-%d %H:%M}\t{state}")
