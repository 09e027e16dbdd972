"""``scalescope ingest | compute | analyze | worker | db upgrade``: the database-backed batch path.

The same functions back ``scalescope reproduce`` (service/cli/reproduce.py), so both run one code path.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from datetime import timedelta
from pathlib import Path

import click

from service.config import Settings, get_settings
from service.storage import repository as repo
from service.storage.db import backend_name, ensure_schema, session_scope

HKS_CONSTANTS = ("4pi2", "4ln10")


@dataclass
class IngestSummary:
    dataset: str
    added: list[int] = field(default_factory=list)
    duplicates: list[str] = field(default_factory=list)  # names whose bytes were already stored
    seconds: float = 0.0


def ingest_dataset(dataset_dir: str | Path, *, dataset: str | None = None,
                   settings: Settings | None = None) -> IngestSummary:
    """Store every file of ``DATASET_DIR/labels.csv`` (label, bytes, upload order) as a queued mesh.

    Files whose bytes are already in the dataset are skipped (re-running ingest adds nothing). A file over
    ``max_upload_bytes`` raises ``FileTooLargeError`` and nothing is stored (one transaction).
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
        for entry in entries:
            name = _mesh_name(Path(entry.path), root)
            size = Path(entry.path).stat().st_size
            if size > settings.max_upload_bytes:  # refuse before reading it into memory and the database
                from service.errors import FileTooLargeError

                raise FileTooLargeError(f"{name}: {size} bytes exceeds the limit of {settings.max_upload_bytes} "
                                        "(SCALESCOPE_MAX_UPLOAD_BYTES); nothing was ingested")
            data = Path(entry.path).read_bytes()
            try:
                mesh = repo.add_mesh(session, ds, data, name=name, fmt=Path(entry.path).suffix, label=entry.label)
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

    @property
    def failed(self) -> int:
        return sum(s == "failed" for s in self.statuses.values())


def compute_dataset(dataset: str | None = None, *, K: int | None = None, T: int | None = None,
                    hks_c: str = "4pi2", retry_failed: bool = False, settings: Settings | None = None,
                    progress: bool = True, timeout: float | None = None) -> ComputeSummary:
    """Compute every mesh that still needs work (all datasets when ``dataset`` is None); nothing twice."""
    from service.pipeline import descriptor_grid, descriptor_keys
    from service.storage.models import utcnow
    from workers.celery_app import visibility_timeout
    from workers.dispatch import broker_kind, submit_meshes

    settings = settings or get_settings()
    started = time.perf_counter()
    ensure_schema(settings)
    keys = descriptor_keys(descriptor_grid(K or settings.k, T or settings.t), hks_c)
    # Locally nothing else can be computing: a 'computing' mesh is a leftover of an interrupted run.
    # On Celery a 'computing' mesh belongs to a worker (or is redelivered after the visibility timeout).
    # A 'computing' mesh untouched for longer than the visibility timeout lost its message with the broker
    # (a Redis restart without persistence): its task cannot still be running, so it is sent again.
    local = broker_kind(settings) == "local"
    statuses = ["queued"] + (["computing"] if local else [])
    stale = None if local else utcnow() - timedelta(seconds=visibility_timeout(settings))
    if retry_failed:
        statuses.append("failed")
    with session_scope(settings) as session:
        datasets = [repo.require_dataset(session, dataset)] if dataset else repo.list_datasets(session)
        ids = [i for ds in datasets
               for i in repo.meshes_to_compute(session, ds.id, keys, statuses=statuses, stale_computing_before=stale)]
    result = submit_meshes(ids, settings=settings, progress=progress, timeout=timeout, hks_c=hks_c, K=K, T=T)
    return ComputeSummary(len(ids), result, time.perf_counter() - started, broker_kind(settings))


def _check_n_boot(ctx, param, value: int) -> int:
    if value != 0 and value < 10:
        raise click.BadParameter("must be 0 (no intervals) or at least 10")
    return value


n_boot_option = click.option(
    "--n-boot", "n_boot", type=int, default=1000, show_default=True, callback=_check_n_boot,
    help="Bootstrap resamples for the intervals and three-way claim verdicts (seeded from --seed; 0: none).")


def analyze_dataset(dataset: str, *, K: int | None = None, T: int | None = None, hks_c: str = "4pi2",
                    seed: int = 0, n_random: int = 50, use_finished: bool = False, n_boot: int = 1000,
                    descriptors: list[str] | tuple[str, ...] | None = None, primary: str | None = None,
                    exact_budget: float | None = None,
                    settings: Settings | None = None, progress: bool = True, timeout: float | None = None) -> int:
    """Create and run one analysis of ``dataset``; returns its id (AnalysisError if it cannot run).

    ``descriptors``: the descriptor NAMEs to audit (default HKS and WKS, WKS primary); ``primary`` the one that
    gets fingerprints, overlap, robustness, per-class, interactions and Shapley (default WKS if listed, else the
    last one); ``exact_budget``: query x gallery x variant units up to which interactions and Shapley are exact.
    """
    from workers.dispatch import submit_analysis
    from workers.tasks import analysis_parameters

    settings = settings or get_settings()
    ensure_schema(settings)
    if primary and not descriptors:
        descriptors = ["HKS", "WKS"]
    if primary and primary not in descriptors:
        from service.errors import AnalysisError

        raise AnalysisError(f"--primary {primary!r} is not among the --descriptor names ({', '.join(descriptors)})")
    params = analysis_parameters(K=K or settings.k, T=T or settings.t, hks_c=hks_c, seed=seed,
                                 n_random=n_random, use_finished=use_finished, n_boot=n_boot,
                                 descriptors=descriptors or None, primary=primary, exact_budget=exact_budget)
    with session_scope(settings) as session:
        analysis_id = repo.create_analysis(session, repo.require_dataset(session, dataset), params).id
    submit_analysis(analysis_id, settings=settings, progress=progress, timeout=timeout)
    return analysis_id


def export_analysis(analysis_id: int, out_dir: str | Path, *, settings: Settings | None = None,
                    extra_timings: dict | None = None) -> Path:
    """Write ``results.json``, ``report.md``, ``figures/*.png`` and ``report.html`` (the same report with the
    figures embedded, one file that opens offline) of a finished analysis from the database."""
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
            results["timings"] = {**results.get("timings", {}), **extra_timings}
            analysis.results = results
        report = analysis.report or ""
        figures = {name: repo.figure_png(session, analysis_id, name) for name in
                   repo.figure_names(session, analysis_id)}
    (out / "results.json").write_text(json.dumps(results, indent=2, sort_keys=False, default=float) + "\n")
    (out / "report.md").write_text(report, encoding="utf-8")
    for name, png in figures.items():
        (out / "figures" / name).write_bytes(png)
    write_html_report(out / "report.md")
    return out / "results.json"


def _hks_option(f):
    return click.option("--hks-c", "hks_c", type=click.Choice(HKS_CONSTANTS), default="4pi2", show_default=True,
                        help="HKS time-range constant: the paper's 4 pi^2 or Sun et al.'s 4 ln 10.")(f)


def register(group: click.Group) -> None:
    @group.command("ingest")
    @click.argument("dataset_dir", type=click.Path(exists=True, file_okay=False))
    @click.option("--dataset", help="Dataset name (default: the folder's name).")
    def ingest(dataset_dir: str, dataset: str | None) -> None:
        """Store the meshes listed in DATASET_DIR/labels.csv in the database (duplicates are skipped)."""
        summary = ingest_dataset(dataset_dir, dataset=dataset)
        click.echo(f"dataset {summary.dataset!r}: {len(summary.added)} mesh(es) added, "
                   f"{len(summary.duplicates)} already stored ({summary.seconds:.1f} s)")

    @group.command("compute")
    @click.option("--dataset", help="Only this dataset (default: every dataset).")
    @click.option("--K", "K", type=int, default=None, help="Also compute this K (default SCALESCOPE_K).")
    @click.option("--T", "T", type=int, default=None, help="Also compute this T (default SCALESCOPE_T).")
    @_hks_option
    @click.option("--retry-failed", is_flag=True, help="Try failed meshes again.")
    def compute(dataset: str | None, K: int | None, T: int | None, hks_c: str, retry_failed: bool) -> None:
        """Compute spectra and descriptors of every mesh that needs them (Celery if a broker is set, else local)."""
        summary = compute_dataset(dataset, K=K, T=T, hks_c=hks_c, retry_failed=retry_failed)
        click.echo(f"{summary.submitted} mesh(es) computed via {summary.broker} in {summary.seconds:.1f} s, "
                   f"{summary.failed} failed")

    @group.command("analyze")
    @click.argument("name")
    @click.option("--use-finished", is_flag=True, help="Analyse the finished meshes even if others still compute.")
    @click.option("--out", "out_dir", type=click.Path(file_okay=False),
                  help="Also write results.json, report.md, report.html and figures/ here.")
    @click.option("--K", "K", type=int, default=None)
    @click.option("--T", "T", type=int, default=None)
    @_hks_option
    @click.option("--seed", type=int, default=0, show_default=True)
    @click.option("--n-random", type=int, default=50, show_default=True, help="Random weight vectors (Table 5).")
    @click.option("--descriptor", "descriptors", multiple=True,
                  help="Descriptor NAME to audit (repeatable): HKS, WKS or an imported set. Default: HKS and WKS.")
    @click.option("--primary", default=None,
                  help="The descriptor that gets fingerprints, overlap, robustness, interactions, Shapley "
                       "(default: WKS when listed, else the last --descriptor).")
    @click.option("--exact-budget", type=float, default=None,
                  help="Query x gallery x variant units up to which interactions and Shapley are exact "
                       "(beyond: estimated on a seeded query sample, with standard errors). Default 2e10.")
    @n_boot_option
    def analyze(name: str, use_finished: bool, out_dir: str | None, K, T, hks_c: str, seed: int,
                n_random: int, descriptors: tuple[str, ...], primary: str | None, exact_budget: float | None,
                n_boot: int) -> None:
        """Run the analysis of dataset NAME from the stored descriptors (progress: stage and fraction)."""
        if exact_budget is not None and exact_budget <= 0:
            raise click.BadParameter("must be a positive number of units", param_hint="--exact-budget")
        analysis_id = analyze_dataset(name, K=K, T=T, hks_c=hks_c, seed=seed, n_random=n_random,
                                      use_finished=use_finished, n_boot=n_boot, descriptors=list(descriptors) or None,
                                      primary=primary, exact_budget=exact_budget)
        click.echo(f"analysis {analysis_id} done")
        if out_dir:
            click.echo(f"wrote {export_analysis(analysis_id, out_dir)}")

    @group.command("worker")
    @click.option("--concurrency", "-c", type=int, default=None, help="Worker processes (default SCALESCOPE_WORKERS).")
    @click.option("--loglevel", default=None, help="Celery log level (default SCALESCOPE_LOG_LEVEL).")
    @click.option("--queues", "-Q", "queues", default="all", show_default=True,
                  help="Kinds of task to consume, comma-separated: mesh, analysis, blocks (or all).")
    def worker(concurrency: int | None, loglevel: str | None, queues: str) -> None:
        """Start a Celery worker (prefork) on CELERY_BROKER_URL."""
        settings = get_settings()
        if not settings.broker_url:
            raise click.UsageError("CELERY_BROKER_URL is not set: without a broker the local pool needs no worker")
        from workers.celery_app import app, parse_queue_kinds

        try:
            names = parse_queue_kinds(queues)
        except ValueError as exc:
            raise click.BadParameter(str(exc), param_hint="--queues") from None
        ensure_schema(settings)
        app.worker_main(["worker", "--pool", "prefork", "-c", str(concurrency or settings.workers),
                         "-Q", ",".join(names), "--loglevel", loglevel or settings.log_level])

    @group.group("db")
    def db_group() -> None:
        """Database schema management."""

    @db_group.command("upgrade")
    def db_upgrade() -> None:
        """Run the Alembic migrations up to the newest revision (alembic upgrade head)."""
        from service.storage.db import upgrade

        settings = get_settings()
        upgrade(settings)
        click.echo(f"{backend_name(settings.database_url)} schema at head")
