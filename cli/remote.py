"""``scalescope remote ...``: analyses on a ScaleScope server over its REST API (:class:`scalescope.Client`).

``remote analyze`` takes exactly the options of the local ``analyze`` (cli/options.py: the same names, meanings
and defaults), ``remote report`` downloads report.md with every figure and table it links to.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from cli.lazy import Lazy, LazyGroup
from cli.options import CONTEXT_SETTINGS
from scalescope.client import DEFAULT_JOBS, Client, ClientError

# ---- what every command that talks to a server shares (cli/upload.py too) --------------------------------------


class RemoteError(click.ClickException):
    """The server refused a request or could not be reached: one line with the method, path and reason."""


def client_for(url: str, key: str | None, **kwargs: Any) -> Client:
    try:
        return Client(url, key, user_agent="scalescope-cli", **kwargs)
    except ClientError as exc:
        raise click.BadParameter(exc.message, param_hint="--url") from None


def call(function, *args: Any, **kwargs: Any) -> Any:
    """``function(*args, **kwargs)`` with a :class:`ClientError` shown as one line (exit code 1)."""
    try:
        return function(*args, **kwargs)
    except ClientError as exc:
        raise RemoteError(exc.message) from None


url_option = click.option(
    "--url", envvar="SCALESCOPE_URL", show_envvar=True, required=True,
    help="Base URL of the API, e.g. http://host:8000."
)
key_option = click.option(
    "--key", envvar="SCALESCOPE_API_KEY", show_envvar=True, default=None, help="API key (Bearer)."
)
write_key_option = click.option("--key", envvar="SCALESCOPE_API_KEY", show_envvar=True, required=True,
                                help="API key with write access.")
jobs_option = click.option("--jobs", type=click.IntRange(min=1, max=32), default=DEFAULT_JOBS, show_default=True,
                           help="Requests in flight (1: one after the other, the dataset in exact file order).")


# ``remote analyze`` declares the analysis options (their defaults come from the analysis core, SciPy): it is
# registered when it is looked up, so ``remote --help``, ``remote report`` and ``upload`` do without that core.
REMOTE_COMMANDS = {
    "analyze": Lazy(("cli.remote:register_analyze",),
                    "Start an analysis of dataset NAME; print its id (and, with --wait, follow it to the end)."),
}


@click.group("remote", cls=LazyGroup, lazy=REMOTE_COMMANDS, context_settings=CONTEXT_SETTINGS)
def remote_group() -> None:
    """Start analyses and read results and reports on a ScaleScope server over its REST API."""


def register(group: click.Group) -> None:
    group.add_command(remote_group)


def register_analyze(group: click.Group) -> None:
    from cli.options import analysis_options, analysis_request

    @group.command("analyze")
    @click.argument("name")
    @url_option
    @write_key_option
    @analysis_options
    @click.option("--wait/--no-wait", default=True, show_default=True, help="Follow the analysis until it ends.")
    @click.option("--timeout", type=float, default=3600.0, show_default=True)
    def remote_analyze(name: str, url: str, key: str, wait: bool, timeout: float, quiet: bool,
                       **options: Any) -> None:
        """Start an analysis of dataset NAME; print its id (and, with --wait, follow it to the end)."""
        client = client_for(url, key)
        analysis = call(client.analyze, name, **analysis_request(options))
        click.echo(f"analysis {analysis['id']} started on dataset {name!r}")
        if not wait:
            return
        final = _follow(client, analysis["id"], timeout, progress=not quiet)
        if final.get("status") != "done":
            raise RemoteError(f"analysis {analysis['id']} {final.get('status')}: {final.get('error')}")
        click.echo(f"analysis {analysis['id']} done: scalescope remote report {analysis['id']} --url {client.base} "
                   "--out DIR")


def _follow(client, analysis_id: Any, timeout: float, *, progress: bool) -> dict[str, Any]:
    from tqdm import tqdm

    with tqdm(total=100, desc="analysis", unit="%", disable=not progress) as bar:
        def show(state: dict[str, Any]) -> None:
            fraction = float(state.get("progress") or 0.0)
            bar.n = round(100 * fraction if fraction <= 1.0 else fraction)
            bar.set_postfix_str(str(state.get("stage") or state.get("status")))
            bar.refresh()

        return call(client.wait, analysis_id, timeout=timeout, on_progress=show)


def _reads_analysis(name: str) -> Callable[[Callable], click.Command]:
    """``scalescope remote NAME ANALYSIS_ID --url --key``: a command that reads one analysis (its own options below)."""

    def decorate(f: Callable) -> click.Command:
        for declare in (key_option, url_option, click.argument("analysis_id")):
            f = declare(f)
        return remote_group.command(name)(f)

    return decorate


@_reads_analysis("report")
@click.option("--out", type=click.Path(path_type=Path, file_okay=False), default=None,
              help="Write report.md, figures/ and tables/ into this folder (default: print report.md).")
@jobs_option
def remote_report(analysis_id: str, url: str, key: str | None, out: Path | None, jobs: int) -> None:
    """Print the Markdown report of analysis ANALYSIS_ID, or download it with every file it links to (--out)."""
    client = client_for(url, key)
    if out is None:
        click.echo(call(client.report, analysis_id))
        return
    path = call(client.download_report, analysis_id, out, jobs=jobs)
    n_files = sum(1 for p in out.rglob("*") if p.is_file()) - 1
    click.echo(f"wrote {path} and {n_files} linked file(s)")


@_reads_analysis("results")
@click.option("--out", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="Write results.json here (default: print it).")
def remote_results(analysis_id: str, url: str, key: str | None, out: Path | None) -> None:
    """The results document (results.json) of analysis ANALYSIS_ID."""
    text = json.dumps(call(client_for(url, key).results, analysis_id), indent=2)
    if out is None:
        click.echo(text)
    else:
        out.write_text(text + "\n", encoding="utf-8")
        click.echo(f"wrote {out}")
