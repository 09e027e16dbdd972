"""``scalescope dataset ...``: make a labelled collection (synthetic, SHREC'11 archive, SHREC'11 .cla labels)."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import click


def _summary(items, where: Path) -> str:
    classes = Counter(item.label for item in items)
    return f"{len(items)} meshes in {len(classes)} classes; labels: {where / 'labels.csv'}"


@click.group("dataset")
def dataset() -> None:
    """Create a dataset folder with a labels.csv that `scalescope reproduce` reads; share a stored dataset
    (share, unshare, visibility, owner, access)."""


@dataset.command("synthetic")
@click.argument("out_dir", type=click.Path(file_okay=False, path_type=Path))
@click.option("--classes", "n_classes", type=click.IntRange(min=2), default=10, show_default=True,
              help="Number of classes.")
@click.option("--per-class", type=click.IntRange(min=2), default=10, show_default=True, help="Shapes per class.")
@click.option("--seed", type=int, default=0, show_default=True, help="Same seed, same meshes.")
def synthetic_command(out_dir: Path, n_classes: int, per_class: int, seed: int) -> None:
    """Generate the synthetic non-rigid benchmark (watertight OFF meshes, 2,562 vertices) in OUT_DIR."""
    from service.datasets import synthetic

    items = synthetic.generate(out_dir, n_classes=n_classes, per_class=per_class, seed=seed)
    click.echo(_summary(items, out_dir))


@dataset.group("fetch")
def fetch_group() -> None:
    """Download a public benchmark."""


@fetch_group.command("shrec11")
@click.argument("out_dir", type=click.Path(file_okay=False, path_type=Path))
@click.option("--archive", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="Use a local copy of shrec_16.tar.gz instead of downloading it.")
@click.option("--url", default=None, help="Download address (default: MeshCNN's public one).")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def fetch_shrec11_command(out_dir: Path, archive: Path | None, url: str | None, no_progress: bool) -> None:
    """Download MeshCNN's simplified SHREC'11 (shrec_16.tar.gz), verify its sha256, unpack it, write labels.csv."""
    from service.datasets import shrec11

    items = shrec11.fetch(out_dir, archive=archive, url=url or shrec11.DEFAULT_URL, progress=not no_progress)
    click.echo(_summary(items, out_dir))


@dataset.command("labels")
@click.argument("dataset_dir", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--cla", "cla_file", type=click.Path(exists=True, dir_okay=False, path_type=Path), required=True,
              help="The SHREC'11 (PSB) classification file.")
def labels_command(dataset_dir: Path, cla_file: Path) -> None:
    """Write labels.csv for a full-resolution SHREC'11 folder (T<id>.off files) from its .cla file."""
    from service.datasets import shrec11

    items = shrec11.labels_from_cla(dataset_dir, cla_file)
    click.echo(_summary(items, dataset_dir))


def register(group: click.Group) -> None:
    group.add_command(dataset)
