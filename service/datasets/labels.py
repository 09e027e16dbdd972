"""``DATASET_DIR/labels.csv`` (``file,class``, paths relative to the folder): the one index of a labelled collection."""

from __future__ import annotations

import csv
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

from service.errors import DatasetError

LABELS_FILE = "labels.csv"
FILE_COLUMN = "file"
CLASS_COLUMN = "class"
_SHOW = 5  # how many offending entries an error message lists


@dataclass(frozen=True)
class LabelledFile:
    """One mesh of a collection: its absolute ``path`` and its class ``label``."""

    path: Path
    label: str


def _first(items: list[str]) -> str:
    more = f" (and {len(items) - _SHOW} more)" if len(items) > _SHOW else ""
    return ", ".join(items[:_SHOW]) + more


def read_labels(dataset_dir: str | Path) -> list[LabelledFile]:
    """Read ``dataset_dir/labels.csv`` in file order; DatasetError on anything that would break a run later.

    Checked: the file exists and has ``file`` and ``class`` columns, at least one row, no empty value, no
    absolute, escaping (``..``) or duplicate path, no control character, and every mesh file exists (the first
    few missing ones are listed).
    """
    root = Path(dataset_dir).expanduser().resolve()
    if not root.is_dir():
        raise DatasetError(f"dataset folder not found: {root}")
    labels_path = root / LABELS_FILE
    if not labels_path.is_file():
        raise DatasetError(f"no {LABELS_FILE} in {root} (expected a CSV with columns '{FILE_COLUMN},{CLASS_COLUMN}')")
    try:
        with labels_path.open(newline="", encoding="utf-8-sig") as fh:  # -sig: tolerate a BOM from spreadsheets
            reader = csv.DictReader(fh)
            header = [h.strip() for h in (reader.fieldnames or [])]
            missing_cols = [c for c in (FILE_COLUMN, CLASS_COLUMN) if c not in header]
            if missing_cols:
                raise DatasetError(
                    f"{labels_path}: missing column(s) {', '.join(missing_cols)}; header is {header or 'empty'}"
                )
            reader.fieldnames = header
            rows = [(reader.line_num, row) for row in reader]
    except UnicodeDecodeError as exc:
        raise DatasetError(f"{labels_path} is not UTF-8 text: {exc}") from exc
    except csv.Error as exc:
        raise DatasetError(f"{labels_path} is not a valid CSV file: {exc}") from exc

    if not rows:
        raise DatasetError(f"{labels_path} lists no meshes")

    entries: list[LabelledFile] = []
    seen: dict[str, int] = {}
    empty, absolute, duplicates, missing, escaping, unprintable = [], [], [], [], [], []
    for line, row in rows:
        rel = (row.get(FILE_COLUMN) or "").strip()
        label = (row.get(CLASS_COLUMN) or "").strip()
        if not rel or not label:
            empty.append(f"line {line}")
            continue
        if PurePosixPath(rel).is_absolute() or Path(rel).is_absolute():
            absolute.append(rel)
            continue
        # '..' would read files outside the dataset folder (symlinks inside it stay allowed)
        if ".." in PurePosixPath(rel.replace("\\", "/")).parts:
            escaping.append(rel)
            continue
        if not label.isprintable() or not rel.isprintable():  # labels end up in reports, logs and the API
            unprintable.append(f"line {line}")
            continue
        path = (root / rel).resolve()
        key = str(path)
        if key in seen:
            duplicates.append(f"{rel} (lines {seen[key]} and {line})")
            continue
        seen[key] = line
        if not path.is_file():
            missing.append(rel)
        entries.append(LabelledFile(path, label))

    # The first kind of problem found, in this order, with its first few places.
    problems = [(empty, "empty file or class at {}"),
                (absolute, "paths must be relative to the dataset folder: {}"),
                (escaping, "paths must stay inside the dataset folder (no '..'): {}"),
                (unprintable, "control characters in a file or class at {}"),
                (duplicates, "duplicate paths: {}"),
                (missing, f"{len(missing)} mesh file(s) not found: {{}}")]
    for found, message in problems:
        if found:
            raise DatasetError(f"{labels_path}: " + message.format(_first(found)))
    return entries


def write_labels(dataset_dir: str | Path, rows: Iterable[tuple[str, str]]) -> Path:
    """Write ``dataset_dir/labels.csv`` from (relative path, class) pairs, in the given order; returns its path."""
    path = Path(dataset_dir) / LABELS_FILE
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh, lineterminator="\n")
        writer.writerow([FILE_COLUMN, CLASS_COLUMN])
        writer.writerows(rows)
    tmp.replace(path)  # never leave a half-written index behind
    return path
