"""``scalescope upload``: a command-line client of a ScaleScope server's REST API, built on
:class:`scalescope.Client` (HTTP only: no database, no broker; the ``remote`` commands are in cli/remote.py).

Uploads are resumable: files whose sha256 the dataset already holds are skipped without sending them, and a
``409`` duplicate answer counts as done, so re-running the same command after an interruption sends only what
is missing. ``--jobs`` requests are in flight (default 4), each carrying up to ``--batch`` files of one class; the
positions within each class follow the file order (``--jobs 1``: the whole dataset in file order).
"""

from __future__ import annotations

import json
import time
from collections import Counter
from pathlib import Path
from typing import Any

import click

from cli.options import repair_options
from cli.remote import (
    RemoteError,
    call,
    client_for,
    jobs_option,
    url_option,
    write_key_option,
)
from scalescope.client import DEFAULT_BATCH, MESH_SUFFIXES, Client, LocalMesh, UploadSummary, upload_all
from scalescope.client import local_meshes as _local_meshes

__all__ = ["MESH_SUFFIXES", "LocalMesh", "RemoteError", "UploadSummary", "client_for", "local_meshes",
           "upload_command", "wait_for_meshes"]


def local_meshes(folder: Path, labels_file: Path | None) -> list[LocalMesh]:
    """The files to upload, in upload order (see :func:`scalescope.client.local_meshes`)."""
    if not folder.is_dir():
        raise click.BadParameter(f"{folder} is not a directory", param_hint="DIR")
    return call(_local_meshes, folder, labels_file)


def upload_with_progress(client: Client, dataset_id: Any, files: list[LocalMesh], *, jobs: int, batch: int,
                         fields: dict[str, str], progress: bool) -> UploadSummary:
    from tqdm import tqdm

    bar = tqdm(total=len(files), desc="upload", unit="mesh", disable=not progress)
    counts: Counter = Counter()

    def on_file(item: LocalMesh, outcome: str) -> None:
        counts[outcome] += 1
        bar.update(1)
        bar.set_postfix(new=counts["uploaded"], present=counts["present"], failed=counts["failed"], refresh=False)

    try:
        return call(upload_all, client, dataset_id, files, jobs=jobs, batch=batch, extra=fields, on_file=on_file)
    finally:
        bar.close()


def wait_for_meshes(client: Client, dataset_id: Any, hashes: set[str], *, timeout: float,
                    progress: bool = True) -> Counter:
    """Poll until every mesh in ``hashes`` is done or failed; return the status counts.

    Each poll lists only the dataset's unfinished meshes (``status=queued`` and ``status=computing``), so it gets
    cheaper as the work proceeds instead of re-reading the whole dataset every second.
    """
    from tqdm import tqdm

    deadline = time.monotonic() + timeout
    bar = tqdm(total=len(hashes), desc="compute", unit="mesh", disable=not progress)
    try:
        while True:
            pending = Counter(m["status"] for status in ("queued", "computing")
                              for m in call(client.meshes, dataset_id, status) if m.get("sha256") in hashes)
            failed = sum(1 for m in call(client.meshes, dataset_id, "failed") if m.get("sha256") in hashes)
            finished = len(hashes) - sum(pending.values())
            statuses = +Counter({**pending, "failed": failed, "done": finished - failed})  # drop zero counts
            bar.n = finished
            bar.set_postfix(done=statuses["done"], failed=statuses["failed"])
            bar.refresh()
            if finished >= len(hashes):
                return statuses
            if time.monotonic() > deadline:
                raise RemoteError(
                    f"timed out after {timeout:.0f} s: {len(hashes) - finished} mesh(es) not finished "
                    f"({dict(statuses)}); the workers go on, re-run with --wait to follow them"
                )
            time.sleep(1.0)
    finally:
        bar.close()


# ---- click commands ----------------------------------------------------------------------------------------


def upload_fields(repair: bool | None, weld_tolerance: float | None, min_component_share: float | None,
                  laplacian: str | None) -> dict[str, str]:
    """The upload form's ``repair`` (absent = the dataset's default; "false"; "true"; or the changed policy
    fields as a JSON object, the server fills in the rest) and ``laplacian``."""
    overrides = {k: v for k, v in (("weld_tolerance", weld_tolerance), ("min_component_share", min_component_share))
                 if v is not None}
    if overrides and not repair:
        raise click.UsageError("--weld-tolerance and --min-component-share change the repair policy: add --repair")
    fields: dict[str, str] = {}
    if repair is not None:
        fields["repair"] = json.dumps(overrides) if overrides else ("true" if repair else "false")
    if laplacian is not None:
        fields["laplacian"] = laplacian
    return fields


def upload_repair_options(f):
    """The repair options of ``scalescope ingest`` (:func:`cli.options.repair_options`), here sent as form fields
    of every upload."""
    return repair_options(f, repair_help="Ask the server to repair each mesh before its spectrum (the stored file "
                                         "stays as it is); --no-repair: the paper's path. Default: the dataset's "
                                         "default.")


@click.command("upload")
@click.argument("folder", metavar="DIR", type=click.Path(path_type=Path, file_okay=False))
@url_option
@write_key_option
@click.option("--dataset", "dataset_name", default=None, help="Dataset name (default: the folder's name).")
@click.option(
    "--labels",
    "labels_file",
    type=click.Path(path_type=Path, dir_okay=False, exists=True),
    default=None,
    help="file,class CSV (paths relative to DIR); default DIR/labels.csv when present.",
)
@jobs_option
@click.option("--batch", type=click.IntRange(min=1, max=100), default=DEFAULT_BATCH, show_default=True,
              help="Files of one class per request (a refused request is sent again file by file).")
@click.option("--wait/--no-wait", default=False, help="Wait until every mesh is computed (done or failed).")
@click.option("--timeout", type=float, default=3600.0, show_default=True, help="Seconds to wait with --wait.")
@click.option("--quiet", is_flag=True, help="No progress bars.")
@upload_repair_options
def upload_command(
    folder: Path, url: str, key: str, dataset_name: str | None, labels_file: Path | None, jobs: int, batch: int,
    wait: bool, timeout: float, quiet: bool, repair: bool | None = None, weld_tolerance: float | None = None,
    min_component_share: float | None = None, laplacian: str | None = None,
) -> None:
    """Upload every mesh of DIR into a dataset of a ScaleScope server (resumable: re-run to finish).

    --repair / --laplacian go with every upload (default: the dataset's defaults on the server)."""
    folder = folder.resolve() if folder.exists() else folder
    if labels_file is None and (folder / "labels.csv").is_file():
        labels_file = folder / "labels.csv"
    files = local_meshes(folder, labels_file)
    fields = upload_fields(repair, weld_tolerance, min_component_share, laplacian)
    client = client_for(url, key)
    dataset = call(client.ensure_dataset, dataset_name or folder.name)
    summary = upload_with_progress(client, dataset["id"], files, jobs=jobs, batch=batch, fields=fields,
                                   progress=not quiet)
    click.echo(
        f"dataset {dataset['name']!r} (id {dataset['id']}): {summary.uploaded} uploaded, "
        f"{summary.already_present} already on the server, {len(summary.failed)} failed"
    )
    for name, reason in summary.failed:
        click.echo(f"  failed: {name}: {reason}", err=True)
    statuses: Counter = Counter()
    if wait:
        not_stored = {name for name, _ in summary.failed}
        statuses = wait_for_meshes(
            client, dataset["id"], {f.sha256 for f in files if str(f.path) not in not_stored}, timeout=timeout,
            progress=not quiet,
        )
        click.echo(f"computed: {statuses['done']} done, {statuses['failed']} failed")
        if statuses["failed"]:
            for mesh in call(client.meshes, dataset["id"], "failed"):
                click.echo(f"  failed: {mesh.get('name')}: {mesh.get('error')}", err=True)
    if summary.failed or statuses["failed"]:
        raise SystemExit(1)


def register(group: click.Group) -> None:
    group.add_command(upload_command)
