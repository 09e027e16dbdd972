"""``scalescope descriptors import | list``: bring your own descriptor matrices (.npz) into a dataset.

The format and its checks are :mod:`service.descriptor_files`; storage is
:func:`service.storage.repository.import_descriptor_set` (the API's import calls the same two functions).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import click

from service.config import Settings, get_settings
from service.storage import repository as repo
from service.storage.db import ensure_schema, session_scope


@dataclass(frozen=True)
class ImportSummary:
    dataset: str
    name: str
    n_shapes: int
    n_dims: int
    n_scales: int
    matched: int  # rows attached to meshes already stored
    created: int  # new descriptor-only shapes
    removed: int  # descriptor-only shapes of the replaced set no longer in the file
    replaced: bool
    read_seconds: float
    store_seconds: float

    @property
    def seconds(self) -> float:
        return self.read_seconds + self.store_seconds

    @property
    def rows_per_second(self) -> float:
        return self.n_shapes / self.seconds if self.seconds > 0 else float("inf")

    def line(self) -> str:
        verb = "replaced" if self.replaced else "imported"
        removed = f", {self.removed} dropped" if self.removed else ""
        return (f"{verb} {self.name!r} in dataset {self.dataset!r}: {self.n_shapes} shapes x {self.n_dims} dims, "
                f"{self.n_scales} scales ({self.matched} matched to stored shapes, {self.created} new descriptor-only"
                f"{removed}) in {self.seconds:.1f} s, {self.rows_per_second:,.0f} rows/s")


def import_descriptor_file(dataset: str, path: str | Path, name: str, *, settings: Settings | None = None,
                           progress: bool = True, max_bytes: int | None = None,
                           max_uncompressed_bytes: int | None = -1) -> ImportSummary:
    """Read, check and store ``path`` as descriptor set ``name`` of ``dataset`` (created when missing).

    One transaction: any error (a :class:`service.errors.DescriptorImportError` from the checks, a database
    error) stores nothing and leaves an earlier set ``name`` as it was. ``max_bytes`` limits the file size (the
    API passes its upload limit; local files have none by default). ``max_uncompressed_bytes`` limits the
    decompressed members (-1: ``settings.max_npz_uncompressed_bytes``; None: no limit, the operator's choice).
    """
    from tqdm import tqdm

    from service.descriptor_files import check_set_name, read_descriptor_file

    settings = settings or get_settings()
    check_set_name(name)  # before reading a large file
    started = time.perf_counter()
    if max_uncompressed_bytes == -1:
        max_uncompressed_bytes = settings.max_npz_uncompressed_bytes
    checked = read_descriptor_file(Path(path).expanduser(), max_bytes=max_bytes,
                                   max_uncompressed_bytes=max_uncompressed_bytes)
    read_seconds = time.perf_counter() - started
    ensure_schema(settings)
    stats: dict = {}
    started = time.perf_counter()
    bar = tqdm(total=None, unit="row", unit_scale=True, desc=f"import {name}", disable=not progress,
               leave=False)

    def report(done: int, total: int) -> None:
        if bar.total != total:
            bar.total = total
        bar.update(done - bar.n)

    try:
        with session_scope(settings) as session:
            ds = repo.get_or_create_dataset(session, dataset)
            row = repo.import_descriptor_set(session, ds, name, checked.names, checked.labels, checked.X,
                                             checked.scales, n_scales=checked.n_scales, progress=report,
                                             stats=stats)
            n_shapes, n_dims, n_scales = row.n_shapes, row.n_dims, row.n_scales
    finally:
        bar.close()
    return ImportSummary(dataset=dataset, name=name, n_shapes=n_shapes, n_dims=n_dims, n_scales=n_scales,
                         matched=stats["matched"], created=stats["created"], removed=stats["removed"],
                         replaced=stats["replaced"], read_seconds=read_seconds,
                         store_seconds=time.perf_counter() - started)


@click.group("descriptors")
def descriptors() -> None:
    """Imported descriptor matrices (.npz with names, labels, X and optional scales)."""


@descriptors.command("import")
@click.argument("dataset")
@click.argument("file", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--name", required=True, help="The descriptor's NAME (replaces an earlier import of that NAME).")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
@click.option("--max-uncompressed-bytes", type=click.IntRange(min=0), default=None,
              help="Largest decompressed size of the .npz (default SCALESCOPE_MAX_NPZ_UNCOMPRESSED_BYTES; 0: no "
                   "limit, for a file you trust).")
def import_command(dataset: str, file: Path, name: str, no_progress: bool,
                   max_uncompressed_bytes: int | None) -> None:
    """Import FILE.npz as descriptor NAME of DATASET (created when missing); names match stored meshes.

    FILE holds `names` (N,) str, `labels` (N,) str ('' = unlabelled), `X` (N, D) float32/float64 and optionally
    `scales` (D,) int (default: dimension d belongs to scale d mod D/2).
    """
    limit = -1 if max_uncompressed_bytes is None else (max_uncompressed_bytes or None)
    summary = import_descriptor_file(dataset, file, name, progress=not no_progress, max_uncompressed_bytes=limit)
    click.echo(summary.line())


@descriptors.command("list")
@click.argument("dataset")
def list_command(dataset: str) -> None:
    """The imported descriptor sets of DATASET: name, shapes N, dimensions D, scales S, source."""
    settings = get_settings()
    ensure_schema(settings)
    with session_scope(settings) as session:
        ds = repo.require_dataset(session, dataset)
        rows = [(r.name, r.n_shapes, r.n_dims, r.n_scales, r.source, r.updated_at)
                for r in repo.list_descriptor_sets(session, ds.id)]
    if not rows:
        click.echo(f"dataset {dataset!r} has no imported descriptor sets")
        return
    width = max(len("NAME"), *(len(r[0]) for r in rows))
    click.echo(f"{'NAME':<{width}}  {'N':>9}  {'D':>5}  {'S':>4}  SOURCE  UPDATED")
    for name, n, d, s, source, updated in rows:
        click.echo(f"{name:<{width}}  {n:>9}  {d:>5}  {s:>4}  {source:<6}  {updated:%Y-%m-%d %H:%M:%S}")


def register(group: click.Group) -> None:
    group.add_command(descriptors)
