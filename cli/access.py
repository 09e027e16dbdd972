"""``scalescope dataset share|unshare|visibility|owner|access``: the operator's side of ``service.access``.

These commands use the database directly (``DATABASE_URL``), so they act as the operator, who may change any
dataset (README "Security model"); through the API the same changes are its owner's or an admin's.
"""

from __future__ import annotations

import click

from cli.server import operator_session


@click.command("share")
@click.argument("name")
@click.argument("key_name")
def share(name: str, key_name: str) -> None:
    """Share the dataset NAME with the key KEY_NAME: it reads it (even when private) and, as a writer, writes
    into it."""
    from service.storage import repository as repo

    with operator_session() as session:
        dataset = repo.require_dataset(session, name)
        key = repo.require_api_key(session, key_name)
        added = repo.grant_dataset(session, dataset.id, key.id)
    click.echo(f"dataset {name!r} {'shared' if added else 'was already shared'} with {key_name!r} ({key.role})")


@click.command("unshare")
@click.argument("name")
@click.argument("key_name")
def unshare(name: str, key_name: str) -> None:
    """Stop sharing the dataset NAME with the key KEY_NAME."""
    from service.storage import repository as repo

    with operator_session() as session:
        dataset = repo.require_dataset(session, name)
        removed = repo.revoke_grant(session, dataset.id, repo.require_api_key(session, key_name).id)
    click.echo(f"dataset {name!r} {'no longer shared' if removed else 'was not shared'} with {key_name!r}")


@click.command("visibility")
@click.argument("name")
@click.argument("visibility", type=click.Choice(("team", "private")))
def visibility(name: str, visibility: str) -> None:
    """Make the dataset NAME readable by every key (team) or by its owner, grantees and admins only (private)."""
    from service.storage import repository as repo

    with operator_session() as session:
        repo.set_dataset_access(session, repo.require_dataset(session, name), visibility=visibility)
    click.echo(f"dataset {name!r} is {visibility}")


@click.command("owner")
@click.argument("name")
@click.argument("key_name", required=False)
@click.option("--operator", is_flag=True, help="Give it back to the operator (no owning key).")
def owner(name: str, key_name: str | None, operator: bool) -> None:
    """Give the dataset NAME to the key KEY_NAME (e.g. a folder ingested through the CLI, which the operator
    owns), or to the operator with --operator."""
    from service.storage import repository as repo

    if operator == (key_name is not None):
        raise click.UsageError("give either KEY_NAME or --operator")
    with operator_session() as session:
        dataset = repo.require_dataset(session, name)
        key_id = None if operator else repo.require_api_key(session, key_name).id
        repo.set_dataset_access(session, dataset, owner_key_id=key_id)
    click.echo(f"dataset {name!r} now belongs to {'the operator' if operator else repr(key_name)}")


@click.command("access")
@click.argument("name")
def show_access(name: str) -> None:
    """Owner, visibility and grants of the dataset NAME."""
    from service.storage import repository as repo

    with operator_session() as session:
        dataset = repo.require_dataset(session, name)
        owner_name = repo.key_names(session, [dataset.owner_key_id]).get(dataset.owner_key_id)
        lines = [f"owner\t{owner_name or '(operator)'}", f"visibility\t{dataset.visibility}"]
        lines += [f"shared with\t{key}\t{role}" for key, role, _ in repo.dataset_grants(session, dataset.id)]
    click.echo("\n".join(lines))


def register(group: click.Group) -> None:
    """Add the commands to ``scalescope dataset`` (registered before this module)."""
    for command in (share, unshare, visibility, owner, show_access):
        group.commands["dataset"].add_command(command)
