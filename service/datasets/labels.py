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


@dataclass(frozen=True)
class LabelRow:
    """One checked row of a labels file: ``file`` as written (relative to the folder), its ``label`` and the
    resolved ``path``."""

    file: str
    label: str
    path: Path


# What can be wrong with a labels file's rows, in the order it is reported ({} = the first few places, {n} = how many).
_PROBLEMS = {
    "empty": "empty file or class at {}",
    "absolute": "paths must be relative to the dataset folder: {}",
    "escaping": "paths must stay inside the dataset folder (no '..'): {}",
    "unprintable": "control characters in a file or class at {}",
    "duplicate": "duplicate paths: {}",
    "missing": "{n} mesh file(s) not found: {}",
}


def read_labels(dataset_dir: str | Path) -> list[LabelledFile]:
    """Read ``dataset_dir/labels.csv`` in file order; DatasetError on anything that would break a run later
    (the checks of :func:`parse_labels`)."""
    root = Path(dataset_dir).expanduser().resolve()
    if not root.is_dir():
        raise DatasetError(f"dataset folder not found: {root}")
    labels_path = root / LABELS_FILE
    if not labels_path.is_file():
        raise DatasetError(f"no {LABELS_FILE} in {root} (expected a CSV with columns '{FILE_COLUMN},{CLASS_COLUMN}')")
    return [LabelledFile(row.path, row.label) for row in parse_labels(labels_path, root)]


def parse_labels(labels_path: Path, root: Path) -> list[LabelRow]:
    """The rows of a ``file,class`` CSV whose paths are relative to ``root``, in file order: the one parser of
    labels files (``ingest`` and the upload client alike). DatasetError on anything that would break a run later.

    Checked: the file reads as UTF-8 CSV and has ``file`` and ``class`` columns, at least one row, no empty value,
    no absolute, escaping (``..``) or duplicate path, no control character, and every mesh file exists (the first
    few offending entries are listed).
    """
    entries: list[LabelRow] = []
    seen: dict[str, int] = {}
    found: dict[str, list[str]] = {kind: [] for kind in _PROBLEMS}
    for line, row in _read_rows(labels_path):
        rel = (row.get(FILE_COLUMN) or "").strip()
        label = (row.get(CLASS_COLUMN) or "").strip()
        problem = _row_problem(line, rel, label)
        if problem is not None:
            found[problem[0]].append(problem[1])
            continue
        path = (root / rel).resolve()
        if str(path) in seen:
            found["duplicate"].append(f"{rel} (lines {seen[str(path)]} and {line})")
            continue
        seen[str(path)] = line
        if not path.is_file():
            found["missing"].append(rel)
        entries.append(LabelRow(rel, label, path))
    for kind, message in _PROBLEMS.items():  # the first kind of problem found, with its first few places
        if found[kind]:
            raise DatasetError(f"{labels_path}: " + message.format(_first(found[kind]), n=len(found[kind])))
    return entries


def _read_rows(labels_path: Path) -> list[tuple[int, dict[str, str | None]]]:
    """(line number, row) of every row of the CSV, its header checked; at least one row."""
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
    except OSError as exc:
        raise DatasetError(f"cannot read {labels_path}: {exc}") from exc
    except UnicodeDecodeError as exc:
        raise DatasetError(f"{labels_path} is not UTF-8 text: {exc}") from exc
    except csv.Error as exc:
        raise DatasetError(f"{labels_path} is not a valid CSV file: {exc}") from exc
    if not rows:
        raise DatasetError(f"{labels_path} lists no meshes")
    return rows


def _row_problem(line: int, rel: str, label: str) -> tuple[str, str] | None:
    """(kind, place) of what is wrong with one row by itself, or None."""
    if not rel or not label:
        return "empty", f"line {line}"
    if PurePosixPath(rel).is_absolute() or Path(rel).is_absolute():
        return "absolute", rel
    if ".." in PurePosixPath(rel.replace("\\", "/")).parts:  # would read files outside the folder (symlinks stay)
        return "escaping", rel
    if not label.isprintable() or not rel.isprintable():  # labels end up in reports, logs and the API
        return "unprintable", f"line {line}"
    return None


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
