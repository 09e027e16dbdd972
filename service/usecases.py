"""The use cases every shell runs: ingest a folder, compute what is missing, analyse, export an analysis.

The CLI, the workers and the API call these functions; none of them is written twice. Where work runs (the
embedded process pool or Celery workers) is a shell's business: the functions that start work take a
:class:`Dispatcher` (``workers.dispatch.dispatcher(settings)`` is the project's), so the core imports no shell.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import timedelta
from pathlib import Path
from typing import Any, Protocol

from service.analysis.request import AnalysisRequest
from service.config import Settings, get_settings
from service.laplacian import LAPLACIANS
from service.storage import repository as repo
from service.storage.db import ensure_schema, session_scope


class Dispatcher(Protocol):
    """Where mesh and analysis jobs run. ``kind`` is ``"local"`` (the embedded pool) or ``"celery"``."""

    kind: str

    def redelivery_seconds(self) -> int:
        """Seconds after which an unacknowledged job is delivered again (a ``computing`` mesh older than this
        lost its message)."""

    def submit_meshes(self, mesh_ids: Sequence[int], *, progress: bool, timeout: float | None,
                      **options: Any) -> dict[int, str]:
        """Run the mesh jobs; returns each mesh's final status (waits until they end)."""

    def submit_analysis(self, analysis_id: int, *, progress: bool, timeout: float | None) -> None:
        """Run the analysis job (waits until it ends)."""


def analysis_parameters(**options: Any) -> dict[str, Any]:
    """The parameters document stored on an analysis row: :meth:`AnalysisRequest.to_params` of the request these
    keyword arguments make (:meth:`AnalysisRequest.create`; None means the default)."""
    return AnalysisRequest.create(**options).to_params()


# ---------------------------------------------------------------- repair and the Laplacian (issue 24)

ROBUST_SUFFIX = "/L=robust"  # the descriptor keys of the robust Laplacian end with it (cotan keys: unchanged)


def check_laplacian(laplacian: str) -> str:
    """``laplacian`` if it names one of :data:`LAPLACIANS` (``cotan`` | ``robust``), else ``laplacian_invalid``."""
    from service.laplacian import check_laplacian as check

    return check(laplacian)


def repair_document(repair: Any, *, weld_tolerance: float | None = None,
                    min_component_share: float | None = None) -> dict | None:
    """The stored repair policy: None (or False) = the paper's path, no processing; True = the default policy
    (``service.repair.DEFAULT_REPAIR``) with the given overrides; a dict or ``RepairPolicy`` = that policy
    (a bad one raises ``repair_invalid``). Overrides without repair are refused (they would do nothing)."""
    from service.repair import DEFAULT_REPAIR, RepairPolicy

    overrides = {k: v for k, v in (("weld_tolerance", weld_tolerance), ("min_component_share", min_component_share))
                 if v is not None}
    if repair is None or repair is False:
        if overrides:
            from service.errors import DatasetError

            raise DatasetError(f"{', '.join('--' + k.replace('_', '-') for k in overrides)} change the repair "
                               "policy: add --repair (repair=true)")
        return None
    if isinstance(repair, RepairPolicy):
        base = repair.to_dict()
    elif repair is True:
        base = DEFAULT_REPAIR.to_dict()
    elif isinstance(repair, dict):  # the fields it names over the default policy
        base = RepairPolicy.from_dict({**DEFAULT_REPAIR.to_dict(), **repair}).to_dict()
    else:
        from service.errors import DatasetError

        raise DatasetError(f"repair must be true, false or a policy object, got {type(repair).__name__}")
    return RepairPolicy.from_dict({**base, **overrides}).to_dict()


def repair_policy(document: dict | None):
    """The ``RepairPolicy`` of a stored document (None: no repair)."""
    from service.repair import RepairPolicy

    return None if document is None else RepairPolicy.from_dict(document)


def laplacian_keys(keys: Sequence[str], laplacian: str) -> list[str]:
    """The storage keys of ``keys`` (cotan keys, ``pipeline.descriptor_keys``) under ``laplacian``."""
    return list(keys) if laplacian == "cotan" else [k + ROBUST_SUFFIX for k in keys]


def file_quality(data: bytes, fmt: str) -> dict | None:
    """The defect measurement of a stored file, None when it cannot even be parsed (its job says why)."""
    from service.errors import MeshError
    from service.pipeline import measure_file_quality

    try:
        return measure_file_quality(data, fmt)
    except MeshError:
        return None



@dataclass
class IngestSummary:
    dataset: str
    added: list[int] = field(default_factory=list)
    duplicates: list[str] = field(default_factory=list)  # names whose bytes were already stored
    seconds: float = 0.0


def ingest_dataset(dataset_dir: str | Path, *, dataset: str | None = None,
                   settings: Settings | None = None, repair: Any = ..., laplacian: str | None = None) -> IngestSummary:
    """Store every file of ``DATASET_DIR/labels.csv`` (label, bytes, upload order) as a queued mesh.

    Files whose bytes are already in the dataset are skipped (re-running ingest adds nothing). A file over
    ``max_upload_bytes`` raises ``FileTooLargeError`` and nothing is stored (one transaction). Each file's
    quality is measured (``meshes.quality``). ``repair`` (see :func:`repair_document`; ``...`` = the dataset's
    default) and ``laplacian`` (None = the dataset's default) are what its mesh job will use.
    """
    from service.datasets.labels import read_labels

    settings = settings or get_settings()
    started = time.perf_counter()
    root = Path(dataset_dir).expanduser().resolve()
    entries = read_labels(root)
    summary = IngestSummary(dataset=dataset or root.name)
    ensure_schema(settings)
    with session_scope(settings) as session:
        ds = repo.get_or_create_dataset(session, summary.dataset)
        policy = ds.repair if repair is ... else repair_document(repair)
        lap = check_laplacian(laplacian or ds.laplacian or "cotan")
        for entry in entries:
            name = _mesh_name(Path(entry.path), root)
            size = Path(entry.path).stat().st_size
            if size > settings.max_upload_bytes:  # refuse before reading it into memory and the database
                from service.errors import FileTooLargeError

                raise FileTooLargeError(f"{name}: {size} bytes exceeds the limit of {settings.max_upload_bytes} "
                                        "(SCALESCOPE_MAX_UPLOAD_BYTES); nothing was ingested")
            data = Path(entry.path).read_bytes()
            try:
                mesh = repo.add_mesh(session, ds, data, name=name, fmt=Path(entry.path).suffix, label=entry.label,
                                     quality=file_quality(data, Path(entry.path).suffix.lower().lstrip(".")),
                                     repair=policy, laplacian=lap)
            except repo.DuplicateMeshError:
                summary.duplicates.append(name)
                continue
            summary.added.append(mesh.id)
    summary.seconds = time.perf_counter() - started
    return summary


def _mesh_name(path: Path, root: Path) -> str:
    """The file's path inside the dataset folder (just its name when labels.csv points through a symlink)."""
    try:
        return path.relative_to(root).as_posix()
    except ValueError:
        return path.name


@dataclass
class ComputeSummary:
    submitted: int
    statuses: dict[int, str]
    seconds: float
    broker: str
    dataset_failures: dict[str, tuple[int, str]] = field(default_factory=dict)  # code -> (n, example message)

    @property
    def failed(self) -> int:
        return sum(s == "failed" for s in self.statuses.values())


def compute_dataset(dispatcher: Dispatcher, dataset: str | None = None, *, K: int | None = None,
                    T: int | None = None,
                    hks_c: str = "4pi2", retry_failed: bool = False, settings: Settings | None = None,
                    progress: bool = True, timeout: float | None = None, repair: Any = ...,
                    laplacian: str | None = None) -> ComputeSummary:
    """Compute every mesh that still needs work (all datasets when ``dataset`` is None); nothing twice.

    ``repair`` (:func:`repair_document`; ``...`` = as stored per mesh) and ``laplacian`` (None = as stored):
    meshes stored with other options are set to these and computed again (a changed repair policy replaces
    their spectra; the other Laplacian's descriptors stay beside the new ones)."""
    from service.pipeline import descriptor_grid, descriptor_keys, required_k_max
    from service.storage.models import utcnow

    settings = settings or get_settings()
    started = time.perf_counter()
    ensure_schema(settings)
    keys = descriptor_keys(descriptor_grid(K or settings.k, T or settings.t), hks_c, families=settings.families)
    # Locally nothing else can be computing: a 'computing' mesh is a leftover of an interrupted run.
    # On Celery a 'computing' mesh belongs to a worker (or is redelivered after the visibility timeout).
    # A 'computing' mesh untouched for longer than the visibility timeout lost its message with the broker
    # (a Redis restart without persistence): its task cannot still be running, so it is sent again.
    local = dispatcher.kind == "local"
    statuses = ["queued"] + (["computing"] if local else [])
    stale = None if local else utcnow() - timedelta(seconds=dispatcher.redelivery_seconds())
    if retry_failed:
        statuses.append("failed")
    policy = repair if repair is ... else repair_document(repair)
    if laplacian is not None:
        check_laplacian(laplacian)
    with session_scope(settings) as session:
        datasets = [repo.require_dataset(session, dataset)] if dataset else repo.list_datasets(session)
        for ds in datasets if policy is not ... or laplacian is not None else ():
            repo.set_compute_options(session, repo.mesh_ids(session, ds.id), repair=policy, laplacian=laplacian)
        ids = sorted({i for ds in datasets for lap in LAPLACIANS
                      for i in repo.meshes_to_compute(session, ds.id, laplacian_keys(keys, lap), statuses=statuses,
                                                      stale_computing_before=stale, laplacian=lap)})
        dataset_ids = [ds.id for ds in datasets]
        # the same bytes already computed with these parameters in any dataset: copied, not solved again
        reused = repo.reuse_computations(
            session, ids, k_max=required_k_max(descriptor_grid(K or settings.k, T or settings.t), settings),
            keys_by_laplacian={lap: set(laplacian_keys(keys, lap)) for lap in LAPLACIANS})
    todo = sorted(set(ids) - set(reused))
    result = {**{i: "done" for i in reused},
              **dispatcher.submit_meshes(todo, progress=progress, timeout=timeout, hks_c=hks_c, K=K, T=T)}
    with session_scope(settings) as session:
        failures = repo.failures_by_code(session, dataset_ids)
    return ComputeSummary(len(ids), result, time.perf_counter() - started, dispatcher.kind, failures)


def analyze_dataset(dispatcher: Dispatcher, dataset: str, request: AnalysisRequest | None = None, *,
                    settings: Settings | None = None, progress: bool = True, timeout: float | None = None) -> int:
    """Create and run one analysis of ``dataset`` with ``request`` (None: every default at the settings' K and T);
    returns its id (AnalysisError if it cannot run)."""
    settings = settings or get_settings()
    ensure_schema(settings)
    request = request or AnalysisRequest.create(settings)
    with session_scope(settings) as session:
        analysis_id = repo.create_analysis(session, repo.require_dataset(session, dataset), request.to_params()).id
    dispatcher.submit_analysis(analysis_id, progress=progress, timeout=timeout)
    return analysis_id


def export_analysis(analysis_id: int, out_dir: str | Path, *, settings: Settings | None = None,
                    extra_timings: dict | None = None) -> Path:
    """Write ``results.json``, ``report.md``, ``figures/*.png|pdf|svg``, ``tables/*.tex|csv`` and ``report.html``
    (the same report with the figures embedded, one file that opens offline) of a finished analysis from the
    database."""
    from service.report import stored_name_path
    from service.report.html import write_html_report

    settings = settings or get_settings()
    out = Path(out_dir).expanduser()
    (out / "figures").mkdir(parents=True, exist_ok=True)
    with session_scope(settings) as session:
        analysis = repo.require_analysis(session, analysis_id)
        if analysis.status != "done":
            from service.errors import AnalysisError

            raise AnalysisError(f"analysis {analysis_id} is {analysis.status}: {analysis.error or 'not finished'}")
        results = dict(analysis.results)
        if extra_timings:  # whole-pipeline timings (ingest, compute) belong to the stored document too
            results = repo.add_result_timings(session, analysis_id, extra_timings)
        report = analysis.report or ""
        figures = {name: repo.figure_png(session, analysis_id, name) for name in
                   repo.figure_names(session, analysis_id)}
    (out / "results.json").write_text(json.dumps(results, indent=2, sort_keys=False, default=float) + "\n")
    (out / "report.md").write_text(report, encoding="utf-8")
    for name, data in figures.items():  # figures/<name>.png|pdf|svg and tables/<name>.tex|csv
        target = out / stored_name_path(name)
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(data)
    write_html_report(out / "report.md")
    return out / "results.json"
