"""SHREC'11 non-rigid: MeshCNN's simplified archive (``fetch``) and the official ``.cla`` labels (``labels_from_cla``).

``shrec_16.tar.gz`` holds ``shrec_16/<class>/{train,test}/T<id>.obj`` (600 meshes, 30 classes x 20, ~250
vertices each). Two of its folder names differ from the SHREC'11 track's class names: ``laptop`` is ``paper``
and ``myScissor`` is ``scissor``; ``labels.csv`` uses the track's names, ordered by SHREC id.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import tarfile
import tempfile
from collections.abc import Mapping
from pathlib import Path, PurePosixPath

from service.datasets.labels import LABELS_FILE, LabelledFile, read_labels, write_labels
from service.errors import DatasetError

DEFAULT_URL = "https://www.dropbox.com/s/w16st84r6wc57u7/shrec_16.tar.gz?dl=1"
ARCHIVE_NAME = "shrec_16.tar.gz"
ARCHIVE_SHA256 = "fed18e701e1d3b4e7882b6eaca8640421e23e3ef9443fa6058dfaf9d704f18ae"
ARCHIVE_ROOT = "shrec_16"
# Archive folder name -> SHREC'11 class name (every other folder is already the track's name).
ARCHIVE_CLASS_NAMES = {"laptop": "paper", "myScissor": "scissor"}
# The shipped shrec11.cla also carries two working names; labels use the track's names everywhere.
CLA_CLASS_NAMES = {**ARCHIVE_CLASS_NAMES, "man_test": "man", "snake_test": "snake"}
MESH_SUFFIXES = (".off", ".obj", ".ply", ".stl", ".glb")
_ID_RE = re.compile(r"^T(\d+)$")
_CHUNK = 1 << 20


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with Path(path).open("rb") as fh:
        for block in iter(lambda: fh.read(_CHUNK), b""):
            digest.update(block)
    return digest.hexdigest()


def _download(url: str, target: Path, *, progress: bool, timeout: float = 60.0) -> None:
    """Stream ``url`` into ``target`` (a temporary path the caller renames); DatasetError on any network failure."""
    import requests
    from tqdm import tqdm

    try:
        with requests.get(url, stream=True, timeout=timeout) as response:
            response.raise_for_status()
            total = int(response.headers.get("content-length") or 0) or None
            with target.open("wb") as fh, tqdm(
                total=total, unit="B", unit_scale=True, desc=ARCHIVE_NAME, disable=not progress
            ) as bar:
                for block in response.iter_content(chunk_size=_CHUNK):
                    fh.write(block)
                    bar.update(len(block))
    except requests.RequestException as exc:
        raise DatasetError(f"could not download {url}: {exc}") from exc
    except OSError as exc:
        raise DatasetError(f"could not write {target}: {exc}") from exc


def _safe_members(tar: tarfile.TarFile) -> list[tarfile.TarInfo]:
    """Every member, after rejecting anything that could write outside the target folder or is not plain data."""
    members = tar.getmembers()
    for m in members:
        path = PurePosixPath(m.name)
        if (path.is_absolute() or m.name.startswith(("/", "\\")) or ".." in path.parts
                or re.match(r"^[A-Za-z]:", m.name)):
            raise DatasetError(f"unsafe path in archive: {m.name!r}")
        if not (m.isfile() or m.isdir()):
            raise DatasetError(f"archive member {m.name!r} is a link or special file: refusing to unpack")
    return members


def _unpack(archive: Path, out_dir: Path) -> None:
    try:
        with tarfile.open(archive, "r:gz") as tar:
            members = _safe_members(tar)
            kwargs = {"filter": "data"} if hasattr(tarfile, "data_filter") else {}
            tar.extractall(out_dir, members=members, **kwargs)
    except (tarfile.TarError, EOFError, OSError) as exc:
        raise DatasetError(f"could not unpack {archive}: {exc}") from exc


def _shrec_id(path: Path) -> int | None:
    match = _ID_RE.match(path.stem)
    return int(match.group(1)) if match else None


def _archive_labels(out_dir: Path) -> list[tuple[str, str]]:
    """(relative path, SHREC'11 class) for every ``shrec_16/<class>/<split>/T<id>.obj``, ordered by id."""
    root = out_dir / ARCHIVE_ROOT
    by_id: dict[int, tuple[str, str]] = {}
    for mesh in root.glob("*/*/T*.obj"):
        shrec_id = _shrec_id(mesh)
        if shrec_id is None:
            continue
        folder = mesh.parent.parent.name
        rel = mesh.relative_to(out_dir).as_posix()
        if shrec_id in by_id:
            raise DatasetError(f"SHREC id T{shrec_id} appears twice in the archive: {by_id[shrec_id][0]} and {rel}")
        by_id[shrec_id] = (rel, ARCHIVE_CLASS_NAMES.get(folder, folder))
    if not by_id:
        raise DatasetError(f"no {ARCHIVE_ROOT}/<class>/<split>/T<id>.obj meshes found in {out_dir}")
    return [by_id[i] for i in sorted(by_id)]


def _obtain_archive(out_dir: Path, archive: str | Path | None, url: str, progress: bool) -> Path:
    """Put a verified copy of the archive at ``out_dir/shrec_16.tar.gz`` (reusing a verified one already there)."""
    final = out_dir / ARCHIVE_NAME
    if archive is None and final.is_file() and sha256_of(final) == ARCHIVE_SHA256:
        return final
    fd, tmp_name = tempfile.mkstemp(prefix=".shrec_16.", suffix=".part", dir=out_dir)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        if archive is None:
            _download(url, tmp, progress=progress)
        else:
            source = Path(archive).expanduser()
            if not source.is_file():
                raise DatasetError(f"archive not found: {source}")
            shutil.copyfile(source, tmp)
        digest = sha256_of(tmp)
        if digest != ARCHIVE_SHA256:
            raise DatasetError(
                f"sha256 mismatch for {ARCHIVE_NAME} from {archive or url}: got {digest}, expected {ARCHIVE_SHA256}"
            )
        tmp.replace(final)
        return final
    finally:
        tmp.unlink(missing_ok=True)


def fetch(
    out_dir: str | Path,
    *,
    archive: str | Path | None = None,
    url: str = DEFAULT_URL,
    progress: bool = True,
) -> list[LabelledFile]:
    """Download (or copy ``archive``), verify, unpack ``shrec_16.tar.gz`` into ``out_dir`` and write labels.csv.

    The archive must have sha256 :data:`ARCHIVE_SHA256`; on a mismatch or a network failure a DatasetError is
    raised and nothing is left behind (a folder this call created is removed again). Returns the collection.
    """
    out = Path(out_dir).expanduser()
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    try:
        path = _obtain_archive(out, archive, url, progress)
    except BaseException:
        if created and not any(out.iterdir()):
            out.rmdir()
        raise
    _unpack(path, out)
    write_labels(out, _archive_labels(out))
    return read_labels(out)


# ---------------------------------------------------------------------------------------------------------------
# Full-resolution SHREC'11: T<id>.off files plus the PSB classification file


def parse_cla(cla_file: str | Path) -> dict[int, str]:
    """Model id -> class name from a Princeton Shape Benchmark ``.cla`` file.

    Format: ``PSB 1``, then ``n_classes n_models``, then for each class a line ``name parent n`` followed by n
    model ids (blank lines anywhere). Counts are checked against the header.
    """
    path = Path(cla_file)
    try:
        lines = [line.split() for line in path.read_text(encoding="utf-8").splitlines()]
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"cannot read classification file {path}: {exc}") from exc
    tokens = [t for t in lines if t]
    if not tokens or tokens[0][0] != "PSB":
        raise DatasetError(f"{path}: not a PSB .cla file (first line must be 'PSB 1')")

    def _ints(row: list[str], what: str) -> list[int]:
        try:
            return [int(x) for x in row]
        except ValueError:
            raise DatasetError(f"{path}: expected {what}, got {' '.join(row)!r}") from None

    if len(tokens) < 2 or len(tokens[1]) != 2:
        raise DatasetError(f"{path}: second line must be 'n_classes n_models'")
    n_classes, n_models = _ints(tokens[1], "'n_classes n_models'")
    labels: dict[int, str] = {}
    i, classes = 2, 0
    while i < len(tokens):
        row = tokens[i]
        if len(row) != 3:
            raise DatasetError(f"{path}: expected a class line 'name parent n', got {' '.join(row)!r}")
        name, (count,) = row[0], _ints(row[2:], "a model count")
        ids = tokens[i + 1:i + 1 + count]
        if len(ids) != count or any(len(r) != 1 for r in ids):
            raise DatasetError(f"{path}: class {name!r} announces {count} models but lists {len(ids)} single ids")
        for (model_id,) in (_ints(r, "a model id") for r in ids):
            if model_id in labels:
                raise DatasetError(f"{path}: model {model_id} is in both {labels[model_id]!r} and {name!r}")
            labels[model_id] = name
        classes += 1
        i += 1 + count
    if classes != n_classes or len(labels) != n_models:
        raise DatasetError(
            f"{path}: header announces {n_classes} classes and {n_models} models, file has {classes} and {len(labels)}"
        )
    return labels


def labels_from_cla(
    dataset_dir: str | Path,
    cla_file: str | Path,
    *,
    class_names: Mapping[str, str] = CLA_CLASS_NAMES,
) -> list[LabelledFile]:
    """Write ``dataset_dir/labels.csv`` for a folder of ``T<id>.<ext>`` meshes classified by ``cla_file``.

    Meshes are found anywhere under ``dataset_dir`` (``T<id>.off`` for the original SHREC'11; other mesh
    suffixes are accepted too); every id of the ``.cla`` file must have exactly one mesh. Rows are ordered by id.
    ``class_names`` renames .cla classes (default: the SHREC'11 track's names for ``laptop``, ``myScissor``,
    ``man_test``, ``snake_test``; pass ``{}`` to keep the file's names).
    """
    root = Path(dataset_dir).expanduser().resolve()
    if not root.is_dir():
        raise DatasetError(f"dataset folder not found: {root}")
    labels = parse_cla(cla_file)
    found: dict[int, Path] = {}
    for mesh in root.rglob("T*"):
        shrec_id = _shrec_id(mesh)
        if shrec_id is None or mesh.suffix.lower() not in MESH_SUFFIXES or not mesh.is_file():
            continue
        if shrec_id in found:
            raise DatasetError(f"two meshes for T{shrec_id}: {found[shrec_id]} and {mesh}")
        found[shrec_id] = mesh
    missing = [f"T{i}" for i in sorted(labels) if i not in found]
    if missing:
        more = f" (and {len(missing) - 5} more)" if len(missing) > 5 else ""
        raise DatasetError(
            f"{len(missing)} of the {len(labels)} meshes of {Path(cla_file).name} are not in {root}: "
            f"{', '.join(missing[:5])}{more}"
        )
    rows = [(found[i].relative_to(root).as_posix(), class_names.get(labels[i], labels[i])) for i in sorted(labels)]
    write_labels(root, rows)
    return read_labels(root)


__all__ = [
    "ARCHIVE_CLASS_NAMES",
    "ARCHIVE_SHA256",
    "CLA_CLASS_NAMES",
    "DEFAULT_URL",
    "LABELS_FILE",
    "fetch",
    "labels_from_cla",
    "parse_cla",
]
