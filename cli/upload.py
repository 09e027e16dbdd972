"""``scalescope upload`` and ``scalescope remote ...``: a command-line client of a ScaleScope server's REST API.

It talks HTTP only (``requests``), so it runs on any machine that can reach the API: no database, no broker.
Uploads are resumable: files whose sha256 the dataset already holds are skipped without sending them, and a
``409`` duplicate answer counts as done, so re-running the same command after an interruption sends only what
is missing. Paths used: ``/api/v1/datasets``, ``/api/v1/datasets/{id}/meshes``,
``/api/v1/datasets/{id}/analyses``, ``/api/v1/analyses/{id}[/report]``.
"""

from __future__ import annotations

import csv
import hashlib
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import click
import requests
from requests.adapters import HTTPAdapter
from tqdm import tqdm
from urllib3.util.retry import Retry

# The formats the server loads (service.mesh.SUPPORTED_FORMATS); anything else would only earn a 415.
MESH_SUFFIXES = (".off", ".obj", ".ply", ".stl", ".glb")
ANALYSIS_FINAL = ("done", "failed")
PAGE_SIZE = 500  # the largest page the API serves: 600 meshes in two requests


class RemoteError(click.ClickException):
    """The server refused a request or could not be reached: one line with the method, path and reason."""


@dataclass(frozen=True)
class LocalMesh:
    """One file to upload: its path, the class label (or None) and the sha256 hex of its bytes."""

    path: Path
    label: str | None
    sha256: str


@dataclass
class UploadSummary:
    uploaded: int = 0
    already_present: int = 0  # skipped (sha256 listed by the server) or answered 409 duplicate
    failed: list[tuple[str, str]] | None = None  # (file, reason)

    def __post_init__(self) -> None:
        self.failed = self.failed or []


def _problem_detail(response: requests.Response) -> str:
    """The ``detail`` of an RFC 9457 problem document, else the start of the body."""
    try:
        body = response.json()
    except ValueError:
        return response.text.strip()[:300] or response.reason
    if isinstance(body, dict):
        code = body.get("code")
        detail = body.get("detail") or body.get("title") or str(body)[:300]
        return f"{detail} [{code}]" if code else str(detail)
    return str(body)[:300]


class ApiClient:
    """A ``requests.Session`` bound to one server and key, retrying transient failures.

    Connection errors, 429 (honouring ``Retry-After``) and 502/503/504 are retried with backoff for every
    method: POSTs are safe to repeat because the server deduplicates meshes by sha256 (a repeat earns a 409).
    """

    def __init__(self, url: str, key: str | None = None, *, timeout: float = 60.0, retries: int = 5):
        self.base = url.rstrip("/")
        self.timeout = timeout
        self.session = requests.Session()
        retry = Retry(
            total=retries,
            connect=2,  # a refused connection is rarely transient: fail within seconds with a clear message
            backoff_factor=0.5,
            status_forcelist=(429, 502, 503, 504),
            allowed_methods=None,
            respect_retry_after_header=True,
            raise_on_status=False,
        )
        self.session.mount("http://", HTTPAdapter(max_retries=retry))
        self.session.mount("https://", HTTPAdapter(max_retries=retry))
        self.session.headers["User-Agent"] = "scalescope-upload"
        if key:
            self.session.headers["Authorization"] = f"Bearer {key}"

    def request(self, method: str, path: str, *, ok: tuple[int, ...] = (200,), **kwargs: Any) -> requests.Response:
        """Send and return the response when its status is in ``ok``; otherwise raise :class:`RemoteError`."""
        url = path if path.startswith(("http://", "https://")) else self.base + path
        try:
            response = self.session.request(method, url, timeout=self.timeout, **kwargs)
        except requests.RequestException as exc:
            raise RemoteError(f"{method} {url}: cannot reach the server ({exc.__class__.__name__}: {exc})") from exc
        if response.status_code not in ok:
            hint = " (check --key / SCALESCOPE_API_KEY)" if response.status_code in (401, 403) else ""
            raise RemoteError(f"{method} {url}: HTTP {response.status_code}: {_problem_detail(response)}{hint}")
        return response

    def iter_items(self, path: str, params: dict[str, Any] | None = None) -> Iterator[dict[str, Any]]:
        """Every item of a listing, following its keyset pages (``limit``, then ``after`` = ``next_after``)."""
        query = {**(params or {}), "limit": PAGE_SIZE}
        while True:
            body = self.request("GET", path, params=query).json()
            yield from body.get("items", [])
            next_after = body.get("next_after")
            if next_after is None:
                return
            query["after"] = next_after


# ---- datasets and the local folder -------------------------------------------------------------------------


def find_dataset(client: ApiClient, name: str) -> dict[str, Any] | None:
    """The server's dataset called ``name``, or None (one filtered request, whatever the number of datasets)."""
    return next(client.iter_items("/api/v1/datasets", {"name": name}), None)


def ensure_dataset(client: ApiClient, name: str) -> dict[str, Any]:
    """The dataset ``name``, created when missing (a concurrent creation's 409 is resolved by looking again)."""
    found = find_dataset(client, name)
    if found is not None:
        return found
    response = client.request("POST", "/api/v1/datasets", json={"name": name}, ok=(200, 201, 409))
    if response.status_code != 409:
        return response.json()
    found = find_dataset(client, name)
    if found is None:
        raise RemoteError(f"dataset {name!r}: the server says it exists but does not list it")
    return found


def require_dataset(client: ApiClient, name: str) -> dict[str, Any]:
    found = find_dataset(client, name)
    if found is None:
        raise RemoteError(f"no dataset named {name!r} on {client.base} (upload into it first)")
    return found


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def local_meshes(folder: Path, labels_file: Path | None) -> list[LocalMesh]:
    """The files to upload, in upload order (the order defines the collection order and the analysis folds).

    With a labels file (``file,class``, paths relative to the folder): exactly its rows, in its order.
    Without: every mesh file under ``folder`` (recursively), sorted by path, unlabelled.
    """
    if not folder.is_dir():
        raise click.BadParameter(f"{folder} is not a directory", param_hint="DIR")
    if labels_file is None:
        paths = sorted(p for p in folder.rglob("*") if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)
        if not paths:
            raise click.ClickException(f"no mesh files ({', '.join(MESH_SUFFIXES)}) under {folder}")
        return [LocalMesh(p, None, sha256_file(p)) for p in paths]
    rows = _read_labels(labels_file)
    missing = [name for name, _ in rows if not (folder / name).is_file()]
    if missing:
        raise click.ClickException(
            f"{labels_file}: {len(missing)} listed file(s) not found under {folder}, e.g. {missing[0]!r}"
        )
    return [LocalMesh(folder / name, label, sha256_file(folder / name)) for name, label in rows]


def _read_labels(labels_file: Path) -> list[tuple[str, str]]:
    try:
        with labels_file.open(newline="", encoding="utf-8") as handle:
            reader = csv.DictReader(handle)
            if not reader.fieldnames or not {"file", "class"} <= set(reader.fieldnames):
                raise click.ClickException(f"{labels_file}: the header must name the columns 'file,class'")
            rows = [(row["file"].strip(), row["class"].strip()) for row in reader]
    except OSError as exc:
        raise click.ClickException(f"cannot read {labels_file}: {exc}") from exc
    bad = [i + 2 for i, (name, label) in enumerate(rows) if not name or not label]
    if bad:
        raise click.ClickException(f"{labels_file}: empty file or class on line(s) {bad[:5]}")
    if not rows:
        raise click.ClickException(f"{labels_file} lists no file")
    return rows


# ---- upload ------------------------------------------------------------------------------------------------


def server_hashes(client: ApiClient, dataset_id: Any) -> dict[str, dict[str, Any]]:
    """sha256 -> mesh item for every mesh the dataset already holds."""
    return {m["sha256"]: m for m in client.iter_items(f"/api/v1/datasets/{dataset_id}/meshes") if m.get("sha256")}


def upload_all(client: ApiClient, dataset_id: Any, files: list[LocalMesh], *, progress: bool = True) -> UploadSummary:
    """Upload every file the dataset does not hold yet, one at a time in order; failures do not stop the rest."""
    present = server_hashes(client, dataset_id)
    summary = UploadSummary()
    bar = tqdm(files, desc="upload", unit="mesh", disable=not progress)
    for item in bar:
        if item.sha256 in present:
            summary.already_present += 1
            continue
        data = {"label": item.label} if item.label is not None else {}
        try:
            with item.path.open("rb") as handle:
                response = client.request(
                    "POST",
                    f"/api/v1/datasets/{dataset_id}/meshes",
                    files={"file": (item.path.name, handle, "application/octet-stream")},
                    data=data,
                    ok=(200, 201, 202, 409),
                )
        except RemoteError as exc:  # this file only: report it at the end, go on with the others
            summary.failed.append((str(item.path), exc.message))
            continue
        if response.status_code == 409:
            summary.already_present += 1
        else:
            summary.uploaded += 1
        bar.set_postfix(new=summary.uploaded, present=summary.already_present, failed=len(summary.failed))
    bar.close()
    return summary


def wait_for_meshes(
    client: ApiClient, dataset_id: Any, hashes: set[str], *, timeout: float, progress: bool = True
) -> Counter:
    """Poll until every mesh in ``hashes`` is done or failed; return the status counts.

    Each poll lists only the dataset's unfinished meshes (``status=queued`` and ``status=computing``), so it gets
    cheaper as the work proceeds instead of re-reading the whole dataset every second.
    """
    deadline = time.monotonic() + timeout
    bar = tqdm(total=len(hashes), desc="compute", unit="mesh", disable=not progress)
    path = f"/api/v1/datasets/{dataset_id}/meshes"
    try:
        while True:
            pending = Counter(m["status"] for status in ("queued", "computing")
                              for m in client.iter_items(path, {"status": status}) if m.get("sha256") in hashes)
            failed = sum(1 for m in client.iter_items(path, {"status": "failed"}) if m.get("sha256") in hashes)
            finished = len(hashes) - sum(pending.values())
            statuses = Counter({**pending, "failed": failed, "done": finished - failed})
            statuses = +statuses  # drop zero counts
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

_url_option = click.option(
    "--url", envvar="SCALESCOPE_URL", show_envvar=True, required=True,
    help="Base URL of the API, e.g. http://host:8000."
)
_key_option = click.option(
    "--key", envvar="SCALESCOPE_API_KEY", show_envvar=True, default=None, help="API key (Bearer)."
)


@click.command("upload")
@click.argument("folder", metavar="DIR", type=click.Path(path_type=Path, file_okay=False))
@_url_option
@click.option("--key", envvar="SCALESCOPE_API_KEY", show_envvar=True, required=True, help="API key with write access.")
@click.option("--dataset", "dataset_name", default=None, help="Dataset name (default: the folder's name).")
@click.option(
    "--labels",
    "labels_file",
    type=click.Path(path_type=Path, dir_okay=False, exists=True),
    default=None,
    help="file,class CSV (paths relative to DIR); default DIR/labels.csv when present.",
)
@click.option("--wait/--no-wait", default=False, help="Wait until every mesh is computed (done or failed).")
@click.option("--timeout", type=float, default=3600.0, show_default=True, help="Seconds to wait with --wait.")
@click.option("--quiet", is_flag=True, help="No progress bars.")
def upload_command(
    folder: Path, url: str, key: str, dataset_name: str | None, labels_file: Path | None, wait: bool,
    timeout: float, quiet: bool,
) -> None:
    """Upload every mesh of DIR into a dataset of a ScaleScope server (resumable: re-run to finish)."""
    folder = folder.resolve() if folder.exists() else folder
    if labels_file is None and (folder / "labels.csv").is_file():
        labels_file = folder / "labels.csv"
    files = local_meshes(folder, labels_file)
    client = ApiClient(url, key)
    dataset = ensure_dataset(client, dataset_name or folder.name)
    summary = upload_all(client, dataset["id"], files, progress=not quiet)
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
            for mesh in client.iter_items(f"/api/v1/datasets/{dataset['id']}/meshes", {"status": "failed"}):
                click.echo(f"  failed: {mesh.get('name')}: {mesh.get('error')}", err=True)
    if summary.failed or statuses["failed"]:
        raise SystemExit(1)


@click.group("remote")
def remote_group() -> None:
    """Start analyses and read reports on a ScaleScope server over its REST API."""


@remote_group.command("analyze")
@click.argument("name")
@_url_option
@click.option("--key", envvar="SCALESCOPE_API_KEY", show_envvar=True, required=True, help="API key with write access.")
@click.option("--descriptor", type=click.Choice(["HKS", "WKS"]), default="WKS", show_default=True,
              help="The descriptor whose saliency drives the weighting.")
@click.option("--K", "k", type=int, default=None, help="Eigenpairs (server default when omitted).")
@click.option("--T", "t", type=int, default=None, help="Scales (server default when omitted).")
@click.option("--use-finished", is_flag=True, help="Run on the finished meshes while others still compute.")
@click.option("--wait/--no-wait", default=True, show_default=True, help="Follow the analysis until it ends.")
@click.option("--timeout", type=float, default=3600.0, show_default=True)
def remote_analyze(
    name: str, url: str, key: str, descriptor: str, k: int | None, t: int | None, use_finished: bool, wait: bool,
    timeout: float,
) -> None:
    """Start an analysis of dataset NAME; print its id (and, with --wait, follow it to the end)."""
    client = ApiClient(url, key)
    dataset = require_dataset(client, name)
    params: dict[str, Any] = {"descriptor": descriptor, "use_finished": use_finished}
    params.update({field: value for field, value in (("K", k), ("T", t)) if value is not None})
    response = client.request("POST", f"/api/v1/datasets/{dataset['id']}/analyses", json=params, ok=(200, 201, 202))
    analysis = response.json()
    click.echo(f"analysis {analysis['id']} started on dataset {name!r}")
    if not wait:
        return
    location = response.headers.get("Location") or f"/api/v1/analyses/{analysis['id']}"
    final = _follow_analysis(client, location, timeout)
    if final.get("status") != "done":
        raise RemoteError(f"analysis {analysis['id']} {final.get('status')}: {final.get('error')}")
    click.echo(f"analysis {analysis['id']} done: scalescope remote report {analysis['id']} --url {client.base}")


def _follow_analysis(client: ApiClient, location: str, timeout: float) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    with tqdm(total=100, desc="analysis", unit="%") as bar:
        while True:
            state = client.request("GET", location).json()
            progress = float(state.get("progress") or 0.0)
            bar.n = round(100 * progress if progress <= 1.0 else progress)
            bar.set_postfix(stage=state.get("stage") or state.get("status"))
            bar.refresh()
            if state.get("status") in ANALYSIS_FINAL:
                return state
            if time.monotonic() > deadline:
                raise RemoteError(f"timed out after {timeout:.0f} s; the analysis goes on: {state}")
            time.sleep(1.0)


@remote_group.command("report")
@click.argument("analysis_id")
@_url_option
@_key_option
@click.option("--out", type=click.Path(path_type=Path, dir_okay=False), default=None, help="Write here, not stdout.")
def remote_report(analysis_id: str, url: str, key: str | None, out: Path | None) -> None:
    """Print the Markdown report of analysis ANALYSIS_ID (or write it to --out)."""
    text = ApiClient(url, key).request("GET", f"/api/v1/analyses/{analysis_id}/report").text
    if out is None:
        click.echo(text)
    else:
        out.write_text(text, encoding="utf-8")
        click.echo(f"wrote {out}")


def register(group: click.Group) -> None:
    group.add_command(upload_command)
    group.add_command(remote_group)
