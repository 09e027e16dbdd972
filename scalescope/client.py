"""``scalescope.Client``: the REST API of a ScaleScope server from Python (HTTP only: no database, no broker).

    client = scalescope.Client("http://host:8000", key)
    client.upload("shrec11", "data/shrec11")              # resumable (sha256), 4 files in flight
    a = client.analyze("shrec11", descriptors=["HKS", "WKS"], seed=0)
    client.wait(a["id"]); doc = client.results(a["id"]); client.download_report(a["id"], "out/")

Connection errors, 429 (honouring ``Retry-After``) and 502/503/504 are retried with backoff for every method:
a repeated POST is safe because the server deduplicates meshes by sha256 (a repeat earns a 409). Every failure is
a :class:`ClientError` with one readable line (method, URL, HTTP status and the problem's ``detail`` and code).
"""

from __future__ import annotations

import hashlib
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor, as_completed
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import requests
from requests.adapters import HTTPAdapter
from urllib3.util.retry import Retry

from service.datasets.labels import parse_labels
from service.errors import DatasetError

MESH_SUFFIXES = (".off", ".obj", ".ply", ".stl", ".glb")  # service.mesh.SUPPORTED_FORMATS
ANALYSIS_FINAL = ("done", "failed")
PAGE_SIZE = 500  # the largest page the API serves
DEFAULT_JOBS = 4  # upload requests in flight
DEFAULT_BATCH = 10  # files per upload request (the API takes up to 100 of one label)
MAX_BATCH_BYTES = 8 * 1024 * 1024  # per request, well under the server's default body limit (50 MiB)
# the analysis options the API takes (api/schemas.py AnalysisCreate), all optional here: the server's defaults
ANALYSIS_OPTIONS = ("K", "T", "hks_c", "seed", "n_random", "n_boot", "use_finished", "descriptors", "primary",
                    "exact_budget")


class ClientError(Exception):
    """A request the server refused, or a server that could not be reached: ``message`` is one readable line,
    ``status`` the HTTP status (None: no answer), ``code`` the problem document's stable code (if any)."""

    def __init__(self, message: str, *, status: int | None = None, code: str | None = None):
        super().__init__(message)
        self.message, self.status, self.code = message, status, code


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
    failed: list[tuple[str, str]] = field(default_factory=list)  # (file, reason)
    seconds: float = 0.0


def problem_detail(response: requests.Response) -> tuple[str, str | None]:
    """(``detail [code]`` of an RFC 9457 problem document or the start of the body, the code)."""
    try:
        body = response.json()
    except ValueError:
        return response.text.strip()[:300] or response.reason, None
    if isinstance(body, dict):
        code = body.get("code")
        detail = body.get("detail") or body.get("title") or str(body)[:300]
        return (f"{detail} [{code}]" if code else str(detail)), code
    return str(body)[:300], None


def unreachable(exc: requests.RequestException, url: str, timeout: float) -> str:
    """A readable reason for a request that got no answer (not urllib3's retry chain)."""
    text = str(exc)
    if isinstance(exc, requests.Timeout):
        reason = f"no answer within {timeout:.0f} s"
    elif isinstance(exc, requests.exceptions.SSLError):
        reason = "TLS handshake failed (https to a plain-http server, or an untrusted certificate)"
    elif "Name or service not known" in text or "NameResolutionError" in text or "getaddrinfo" in text:
        reason = "host name not found"
    elif "Connection refused" in text or "ConnectionRefused" in text:
        reason = "connection refused: is the server running on that host and port?"
    elif "Max retries exceeded" in text and "ResponseError" in text:
        reason = "the server kept answering 429/502/503/504 (overloaded or restarting); try again later"
    else:
        reason = type(exc).__name__
    return f"cannot reach the server at {url} ({reason}; check --url / SCALESCOPE_URL)"


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with Path(path).open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def local_meshes(folder: Path, labels_file: Path | None = None) -> list[LocalMesh]:
    """The files to upload, in upload order (the order defines the collection order and the analysis folds).

    With a labels file (``file,class``, paths relative to the folder, checked as ``ingest`` checks labels.csv:
    :func:`service.datasets.labels.parse_labels`): exactly its rows, in its order.
    Without: every mesh file under ``folder`` (recursively), sorted by path, unlabelled.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise ClientError(f"{folder} is not a directory")
    if labels_file is None:
        paths = sorted(p for p in folder.rglob("*") if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)
        if not paths:
            raise ClientError(f"no mesh files ({', '.join(MESH_SUFFIXES)}) under {folder}")
        return [LocalMesh(p, None, sha256_file(p)) for p in paths]
    try:
        rows = parse_labels(Path(labels_file), folder)
    except DatasetError as exc:
        raise ClientError(exc.detail) from None
    return [LocalMesh(folder / row.file, row.label, sha256_file(folder / row.file)) for row in rows]


class Client:
    """One server and key. ``timeout`` seconds per request; ``retries`` for transient failures.

    Thread-safe: each thread gets its own ``requests.Session`` (the upload pool uses several)."""

    def __init__(self, url: str, key: str | None = None, *, timeout: float = 60.0, retries: int = 5,
                 user_agent: str = "scalescope-client"):
        if not url or not url.startswith(("http://", "https://")):
            raise ClientError(f"the server URL must start with http:// or https://, got {url!r}")
        self.base = url.rstrip("/")
        self.key, self.timeout, self.retries, self.user_agent = key, timeout, retries, user_agent
        self._local = threading.local()

    @property
    def session(self) -> requests.Session:
        session = getattr(self._local, "session", None)
        if session is None:
            session = self._local.session = self._new_session()
        return session

    def _new_session(self) -> requests.Session:
        session = requests.Session()
        retry = Retry(total=self.retries, connect=2,  # a refused connection is rarely transient: fail in seconds
                      backoff_factor=0.5, status_forcelist=(429, 502, 503, 504), allowed_methods=None,
                      respect_retry_after_header=True, raise_on_status=False)
        for scheme in ("http://", "https://"):
            session.mount(scheme, HTTPAdapter(max_retries=retry))
        session.headers["User-Agent"] = self.user_agent
        if self.key:
            session.headers["Authorization"] = f"Bearer {self.key}"
        return session

    # ---- transport -------------------------------------------------------------------------------------------

    def request(self, method: str, path: str, *, ok: tuple[int, ...] = (200,), **kwargs: Any) -> requests.Response:
        """Send and return the response when its status is in ``ok``; otherwise raise :class:`ClientError`."""
        url = path if path.startswith(("http://", "https://")) else self.base + path
        try:
            response = self.session.request(method, url, timeout=self.timeout, **kwargs)
        except requests.RequestException as exc:
            raise ClientError(f"{method} {url}: {unreachable(exc, self.base, self.timeout)}") from None
        if response.status_code not in ok:
            detail, code = problem_detail(response)
            hint = " (check --key / SCALESCOPE_API_KEY)" if response.status_code in (401, 403) else ""
            raise ClientError(f"{method} {url}: HTTP {response.status_code}: {detail}{hint}",
                              status=response.status_code, code=code)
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

    # ---- datasets and meshes ---------------------------------------------------------------------------------

    def datasets(self) -> list[dict[str, Any]]:
        """Every dataset the key may read."""
        return list(self.iter_items("/api/v1/datasets"))

    def dataset(self, name: str) -> dict[str, Any] | None:
        """The dataset called ``name``, or None (one filtered request)."""
        return next(self.iter_items("/api/v1/datasets", {"name": name}), None)

    def require_dataset(self, name: str) -> dict[str, Any]:
        found = self.dataset(name)
        if found is None:
            raise ClientError(f"no dataset named {name!r} on {self.base} (upload into it first)", status=404,
                              code="dataset_not_found")
        return found

    def ensure_dataset(self, name: str) -> dict[str, Any]:
        """The dataset ``name``, created when missing (a concurrent creation's 409 is resolved by looking again)."""
        found = self.dataset(name)
        if found is not None:
            return found
        response = self.request("POST", "/api/v1/datasets", json={"name": name}, ok=(200, 201, 409))
        if response.status_code != 409:
            return response.json()
        found = self.dataset(name)
        if found is None:
            raise ClientError(f"dataset {name!r}: the server says it exists but does not list it")
        return found

    def meshes(self, dataset_id: Any, status: str | None = None) -> list[dict[str, Any]]:
        """Every mesh item of a dataset (``status``: queued, computing, done, failed)."""
        return list(self.iter_items(f"/api/v1/datasets/{dataset_id}/meshes", {"status": status} if status else {}))

    def server_hashes(self, dataset_id: Any) -> dict[str, dict[str, Any]]:
        """sha256 -> mesh item for every mesh the dataset already holds."""
        return {m["sha256"]: m for m in self.iter_items(f"/api/v1/datasets/{dataset_id}/meshes") if m.get("sha256")}

    def upload_file(self, dataset_id: Any, path: Path, label: str | None = None,
                    extra: dict[str, str] | None = None) -> bool:
        """POST one mesh file; True when stored now, False when the server already had it (409)."""
        data = {**(extra or {}), **({"label": label} if label is not None else {})}
        with Path(path).open("rb") as handle:
            response = self.request("POST", f"/api/v1/datasets/{dataset_id}/meshes",
                                    files={"file": (Path(path).name, handle, "application/octet-stream")},
                                    data=data, ok=(200, 201, 202, 409))
        return response.status_code != 409

    def upload_files(self, dataset_id: Any, paths: list[Path], label: str | None = None,
                     extra: dict[str, str] | None = None) -> list[dict[str, Any]]:
        """POST several files of one label in ONE request (all stored or none: one bad file, a duplicate or a
        body over the server's limit refuses the request); returns their mesh items."""
        data = {**(extra or {}), **({"label": label} if label is not None else {})}
        with ExitStack() as stack:
            parts = [("file", (Path(p).name, stack.enter_context(Path(p).open("rb")), "application/octet-stream"))
                     for p in paths]
            response = self.request("POST", f"/api/v1/datasets/{dataset_id}/meshes", files=parts, data=data,
                                    ok=(200, 201, 202))
        return response.json().get("meshes", [])

    def upload(self, dataset: str, source: str | Path | Iterable[LocalMesh], *, labels: str | Path | None = None,
               jobs: int = DEFAULT_JOBS, batch: int = DEFAULT_BATCH, extra: dict[str, str] | None = None,
               on_file: Callable[[LocalMesh, str], None] | None = None) -> UploadSummary:
        """Upload every file of ``source`` (a folder, with ``labels`` or its ``labels.csv``, or LocalMesh items)
        that dataset ``dataset`` (created when missing) does not hold yet. See :func:`upload_all`."""
        if isinstance(source, (str, Path)):
            folder = Path(source)
            if labels is None and (folder / "labels.csv").is_file():
                labels = folder / "labels.csv"
            files = local_meshes(folder, Path(labels) if labels else None)
        else:
            files = list(source)
        return upload_all(self, self.ensure_dataset(dataset)["id"], files, jobs=jobs, batch=batch, extra=extra,
                          on_file=on_file)

    # ---- analyses --------------------------------------------------------------------------------------------

    def analyze(self, dataset: str, **options: Any) -> dict[str, Any]:
        """Start an analysis of dataset ``dataset``; returns the analysis document (``id``, ``status``, ...).
        ``options``: any of :data:`ANALYSIS_OPTIONS` (None: the server's default)."""
        unknown = sorted(set(options) - set(ANALYSIS_OPTIONS))
        if unknown:
            raise ClientError(f"unknown analysis option(s) {unknown}; expected {', '.join(ANALYSIS_OPTIONS)}")
        body = {k: (list(v) if k == "descriptors" else v) for k, v in options.items() if v not in (None, (), [])}
        found = self.require_dataset(dataset)
        return self.request("POST", f"/api/v1/datasets/{found['id']}/analyses", json=body, ok=(200, 201, 202)).json()

    def analysis(self, analysis_id: Any) -> dict[str, Any]:
        return self.request("GET", f"/api/v1/analyses/{analysis_id}").json()

    def wait(self, analysis_id: Any, *, timeout: float = 3600.0, poll: float = 1.0,
             on_progress: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
        """Poll until the analysis is done or failed; returns its last document (ClientError on timeout)."""
        deadline = time.monotonic() + timeout
        while True:
            state = self.analysis(analysis_id)
            if on_progress is not None:
                on_progress(state)
            if state.get("status") in ANALYSIS_FINAL:
                return state
            if time.monotonic() > deadline:
                raise ClientError(f"timed out after {timeout:.0f} s; analysis {analysis_id} goes on "
                                  f"({state.get('status')}, {state.get('stage')})")
            time.sleep(poll)

    def results(self, analysis_id: Any) -> dict[str, Any]:
        """The results document (``results.json``) of a finished analysis."""
        return self.request("GET", f"/api/v1/analyses/{analysis_id}/results").json()

    def report(self, analysis_id: Any) -> str:
        """report.md of a finished analysis (its links: ``figures/...``, ``tables/...``)."""
        return self.request("GET", f"/api/v1/analyses/{analysis_id}/report").text

    def report_files(self, analysis_id: Any) -> list[dict[str, Any]]:
        """Every stored report file: ``{"path": "figures/fig2_pr.png" | "tables/table1.csv" | ..., "size",
        "media_type", "url"}``. Servers without ``/files`` list the analysis document's PNG figures."""
        try:
            body = self.request("GET", f"/api/v1/analyses/{analysis_id}/files").json()
        except ClientError as exc:
            if exc.status not in (404, 405) or exc.code not in (None, "not_found"):
                raise
            names = self.analysis(analysis_id).get("figures") or []
            return [{"path": f"figures/{_png(n)}", "size": None, "media_type": "image/png",
                     "url": f"/api/v1/analyses/{analysis_id}/figures/{_png(n)}"} for n in names]
        items = body.get("items", body) if isinstance(body, dict) else body
        return [{**item, "url": item.get("url") or f"/api/v1/analyses/{analysis_id}/files/{item['path']}"}
                for item in items]

    def download_report(self, analysis_id: Any, out_dir: str | Path, *, jobs: int = DEFAULT_JOBS) -> Path:
        """Write report.md and every file it may link to (figures/, tables/) under ``out_dir``; returns report.md.
        Paths are checked to stay inside ``out_dir``."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "report.md").write_text(self.report(analysis_id), encoding="utf-8")
        files = self.report_files(analysis_id)
        root = out.resolve()

        def fetch(item: dict[str, Any]) -> None:
            target = (out / item["path"]).resolve()
            if root not in target.parents:
                raise ClientError(f"refusing report file path {item['path']!r} outside {out}")
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(self.request("GET", item["url"]).content)

        with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
            for future in as_completed([pool.submit(fetch, item) for item in files]):
                future.result()
        return out / "report.md"

    def neighbours(self, mesh_id: Any, k: int = 10, **params: Any) -> dict[str, Any]:
        """The ``k`` nearest shapes of a stored mesh in its dataset (``params``: descriptor, weights, K, T, ...:
        the API's ``NeighborsQuery``)."""
        return self.request("GET", f"/api/v1/meshes/{mesh_id}/neighbors", params={"k": k, **params}).json()

    neighbors = neighbours


def _png(name: str) -> str:
    return name if name.endswith(".png") else f"{name}.png"


def plan_lanes(files: list[LocalMesh], *, jobs: int, batch: int, max_bytes: int) -> list[list[list[LocalMesh]]]:
    """Lanes of batches: each lane is sent batch after batch, lanes run ``jobs`` at a time.

    ``jobs <= 1``: one lane in file order (the server's positions are exactly the file order). Otherwise one lane
    per class label, so that the positions within each class keep the file order (the class-balanced folds of an
    analysis depend only on that order); classes interleave. A batch holds consecutive files of one label, at most
    ``batch`` files and ``max_bytes`` bytes (one file alone may exceed it)."""
    groups: dict[Any, list[LocalMesh]] = {}
    for item in files:
        groups.setdefault(0 if jobs <= 1 else item.label, []).append(item)
    lanes = []
    for members in groups.values():
        batches: list[list[LocalMesh]] = []
        size = 0
        for item in members:
            nbytes = item.path.stat().st_size
            current = batches[-1] if batches else None
            if (current is None or len(current) >= batch or current[0].label != item.label
                    or size + nbytes > max_bytes):
                batches.append([item])
                size = nbytes
            else:
                current.append(item)
                size += nbytes
        lanes.append(batches)
    return lanes


def upload_all(client: Client, dataset_id: Any, files: list[LocalMesh], *, jobs: int = DEFAULT_JOBS,
               batch: int = DEFAULT_BATCH, max_batch_bytes: int = MAX_BATCH_BYTES,
               extra: dict[str, str] | None = None,
               on_file: Callable[[LocalMesh, str], None] | None = None) -> UploadSummary:
    """Upload every file the dataset does not hold yet; failures do not stop the rest.

    Resumable: the dataset's sha256s are listed first and those files skipped. Files go ``batch`` to a request
    (one label per request, as the API takes them) in the lanes of :func:`plan_lanes`, ``jobs`` requests in
    flight. A refused batch (one bad file rejects the whole request, nothing of it is stored) is sent again file
    by file, so each file gets its own outcome. ``on_file(item, outcome)`` is called per file with ``uploaded`` |
    ``present`` | ``failed``.
    """
    started = time.perf_counter()
    present = client.server_hashes(dataset_id)
    run = _Upload(client, dataset_id, extra, on_file)
    for item in files:
        if item.sha256 in present:
            run.record(item, "present")
    todo = [item for item in files if item.sha256 not in present]
    lanes = plan_lanes(todo, jobs=jobs, batch=max(1, batch), max_bytes=max_batch_bytes)
    if jobs <= 1 or len(lanes) <= 1:
        for lane in lanes:
            run.send_lane(lane)
    else:
        with ThreadPoolExecutor(max_workers=jobs, thread_name_prefix="upload") as pool:
            for future in as_completed([pool.submit(run.send_lane, lane) for lane in lanes]):
                future.result()
    run.summary.seconds = time.perf_counter() - started
    return run.summary


class _Upload:
    """The requests of one :func:`upload_all` and the outcome of each file (recorded thread-safely)."""

    def __init__(self, client: Client, dataset_id: Any, extra: dict[str, str] | None,
                 on_file: Callable[[LocalMesh, str], None] | None):
        self.client, self.dataset_id, self.extra, self.on_file = client, dataset_id, extra, on_file
        self.summary = UploadSummary()
        self.lock = threading.Lock()

    def record(self, item: LocalMesh, outcome: str, reason: str = "") -> None:
        with self.lock:
            if outcome == "uploaded":
                self.summary.uploaded += 1
            elif outcome == "present":
                self.summary.already_present += 1
            else:
                self.summary.failed.append((str(item.path), reason))
        if self.on_file is not None:
            self.on_file(item, outcome)

    def send_one(self, item: LocalMesh) -> None:
        try:
            stored = self.client.upload_file(self.dataset_id, item.path, item.label, self.extra)
        except ClientError as exc:  # this file only: reported at the end, the others go on
            self.record(item, "failed", exc.message)
            return
        self.record(item, "uploaded" if stored else "present")

    def send_lane(self, batches: list[list[LocalMesh]]) -> None:
        for chunk in batches:
            if len(chunk) == 1:
                self.send_one(chunk[0])
            else:
                self.send_batch(chunk)

    def send_batch(self, chunk: list[LocalMesh]) -> None:
        try:
            self.client.upload_files(self.dataset_id, [item.path for item in chunk], chunk[0].label, self.extra)
        except ClientError as exc:
            if exc.status is None or exc.status >= 500 or exc.status in (401, 403, 404):
                for item in chunk:  # the server or the key is the problem, not a file: no retry per file
                    self.record(item, "failed", exc.message)
                return
            for item in chunk:  # 409 / 413 / 415 / 422: find the file(s) refused, store the others
                self.send_one(item)
            return
        for item in chunk:
            self.record(item, "uploaded")
