"""Imported descriptor matrices: the ``.npz`` format and every check it must pass before anything is stored.

The file is a NumPy ``.npz`` (``np.savez`` / ``np.savez_compressed``) with

- ``names`` (N,) strings, unique, non-empty (<= 500 characters): matched to the dataset's stored meshes;
- ``labels`` (N,) strings (class of each shape; the empty string = unlabelled; <= 200 characters);
- ``X`` (N, D) float32 or float64, finite, N >= 2;
- optional ``scales`` (D,) integers in [0, S): the scale each dimension belongs to, every scale owning at least
  one dimension. S is ``n_scales`` when the file has that (0-d integer) array, else ``max(scales) + 1``. Without
  ``scales``, D must be even and the layout is the paper's pooled one: dimension d belongs to scale d mod (D / 2)
  (the [means, maxes] halves of :func:`service.descriptors.pool`).

:func:`read_descriptor_file` reads and checks a file (path, bytes or binary file object);
:func:`validate_descriptor_arrays` checks arrays already in memory (the repository calls it again, so nothing
invalid can be stored from any caller); :func:`check_set_name` checks the NAME. Every failure raises a
:class:`service.errors.DescriptorImportError` subclass with a stable ``code``.
"""

from __future__ import annotations

import io
import os
import re
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from service.descriptors import pooled_scale_map
from service.errors import (
    DescriptorArrayError,
    DescriptorDuplicateNamesError,
    DescriptorEmptyScaleError,
    DescriptorFileNotNpzError,
    DescriptorFileTooLargeError,
    DescriptorImportError,
    DescriptorLengthMismatchError,
    DescriptorMissingArrayError,
    DescriptorNameError,
    DescriptorNonFiniteError,
    DescriptorNpzTooLargeError,
    DescriptorOddDimensionError,
    DescriptorReservedNameError,
    DescriptorScalesError,
    DescriptorTooFewShapesError,
)

# Names of the built-in families: an imported set may not take them (nor anything with '/', the built-in key
# syntax such as ``HKS/K100/T32/c=4pi2``).
RESERVED_NAMES = ("HKS", "WKS", "SIHKS", "ShapeDNA", "HKS+WKS")
MAX_SET_NAME = 128  # descriptors.key / descriptor_sets.name column width
MAX_SHAPE_NAME = 500  # meshes.name
MAX_LABEL = 200  # meshes.label
REQUIRED_ARRAYS = ("names", "labels", "X")
_CONTROL = re.compile(r"[\x00-\x1f\x7f]")


@dataclass(frozen=True)
class DescriptorFile:
    """A checked descriptor matrix.

    ``names`` and ``labels`` (N,) unicode arrays, ``X`` (N, D) float32 or float64 (as given; C-contiguous,
    native byte order; storage converts it to float64 batch by batch, so a float32 file is never held twice as
    float64), ``scales`` (D,) int64 in [0, n_scales), ``pooled_default`` True when the file had no ``scales``
    (layout d mod (D / 2)).
    """

    names: np.ndarray
    labels: np.ndarray
    X: np.ndarray
    scales: np.ndarray
    n_scales: int
    pooled_default: bool

    @property
    def n_shapes(self) -> int:
        return int(self.X.shape[0])

    @property
    def n_dims(self) -> int:
        return int(self.X.shape[1])


def check_set_name(name: Any) -> str:
    """The NAME of an imported set, checked: non-empty printable text, no '/', not a built-in family."""
    if not isinstance(name, str) or not name or name != name.strip() or not name.isprintable():
        raise DescriptorNameError(f"descriptor name {name!r} must be non-empty printable text without leading or "
                                  "trailing blanks")
    if len(name) > MAX_SET_NAME:
        raise DescriptorNameError(f"descriptor name is {len(name)} characters long; at most {MAX_SET_NAME}")
    if "/" in name:
        raise DescriptorNameError(f"descriptor name {name!r} must not contain '/' (the syntax of built-in keys "
                                  "such as HKS/K100/T32/c=4pi2)")
    reserved = {r.lower(): r for r in RESERVED_NAMES}
    if name.lower() in reserved:
        raise DescriptorReservedNameError(f"{name!r} is the built-in descriptor {reserved[name.lower()]}; choose "
                                          f"another name (reserved: {', '.join(RESERVED_NAMES)})")
    return name


def _strings(value: Any, what: str) -> np.ndarray:
    if isinstance(value, (list, tuple)) and not all(isinstance(x, str) for x in value):
        raise DescriptorArrayError(f"{what} must hold strings only")  # NumPy would turn 1 into '1' silently
    arr = np.asarray(value)
    if arr.dtype.kind == "S":  # bytes written by Python 2-era code or np.bytes_: UTF-8 text
        try:
            arr = np.char.decode(arr, "utf-8")
        except UnicodeDecodeError as exc:
            raise DescriptorArrayError(f"{what} must be UTF-8 text: {exc}") from exc
    if arr.dtype.kind == "O":  # in-memory callers (a list of str): accepted when every item is a str
        if not all(isinstance(x, str) for x in arr.ravel()):
            raise DescriptorArrayError(f"{what} must hold strings only (save it with dtype=str)")
        arr = arr.astype(str) if arr.size else np.zeros(arr.shape, dtype="<U1")
    if arr.dtype.kind != "U" and not (arr.size == 0 and arr.dtype.kind == "f"):
        raise DescriptorArrayError(f"{what} must be an array of strings (dtype str), got dtype {arr.dtype}")
    if arr.ndim != 1:
        raise DescriptorArrayError(f"{what} must be 1-D (N,), got shape {arr.shape}")
    return arr.astype(str)


def _scales(scales: Any, D: int, n_scales: Any) -> tuple[np.ndarray, int, bool]:
    if scales is None:
        if D % 2:
            raise DescriptorOddDimensionError(
                f"X has an odd number of dimensions (D = {D}) and the file has no 'scales': the default pooled "
                "layout (dimension d belongs to scale d mod D/2) needs an even D; add a (D,) 'scales' array")
        return pooled_scale_map(D), D // 2, True
    s = np.asarray(scales)
    if s.dtype.kind not in "iu":
        raise DescriptorScalesError(f"'scales' must hold integers, got dtype {s.dtype}")
    if s.shape != (D,):
        raise DescriptorScalesError(f"'scales' must have one entry per dimension of X, shape ({D},); got {s.shape}")
    s = s.astype(np.int64)
    if n_scales is not None:
        S_arr = np.asarray(n_scales)
        if S_arr.shape != () or S_arr.dtype.kind not in "iu" or int(S_arr) < 1:
            raise DescriptorScalesError(f"'n_scales' must be one positive integer, got {S_arr!r}")
        S = int(S_arr)
    else:
        S = int(s.max()) + 1 if D else 0
    bad = np.flatnonzero((s < 0) | (s >= S))
    if bad.size:
        raise DescriptorScalesError(
            f"'scales' must lie in [0, {S}): dimension {int(bad[0])} has scale {int(s[bad[0]])} "
            f"({bad.size} dimension(s) out of range)")
    counts = np.bincount(s, minlength=S)
    empty = np.flatnonzero(counts == 0)
    if empty.size:
        raise DescriptorEmptyScaleError(
            f"scale {int(empty[0])} has no dimension (scales must cover 0..{S - 1}; {empty.size} empty: "
            f"{', '.join(str(int(e)) for e in empty[:10])}{' ...' if empty.size > 10 else ''})")
    return s, S, False


def validate_descriptor_arrays(names: Any, labels: Any, X: Any, scales: Any = None, *,
                               n_scales: Any = None) -> DescriptorFile:
    """Check in-memory arrays against the format (see the module docstring); returns them normalised."""
    names_arr = _strings(names, "'names'")
    labels_arr = _strings(labels, "'labels'")
    X_arr = np.asarray(X)
    if X_arr.dtype.kind != "f" or X_arr.dtype.itemsize not in (4, 8):
        raise DescriptorArrayError(f"'X' must be float32 or float64, got dtype {X_arr.dtype}")
    if X_arr.ndim != 2:
        raise DescriptorArrayError(f"'X' must be 2-D (N, D), got shape {X_arr.shape}")
    N, D = X_arr.shape
    if names_arr.shape[0] != N or labels_arr.shape[0] != N:
        raise DescriptorLengthMismatchError(
            f"'X' has {N} rows but 'names' has {names_arr.shape[0]} and 'labels' {labels_arr.shape[0]} entries; "
            "all three need one entry per shape")
    if N < 2:
        raise DescriptorTooFewShapesError(f"the file holds {N} shape(s); retrieval needs at least 2")
    if D < 1:
        raise DescriptorArrayError("'X' has no dimension (D = 0)")
    lengths = np.char.str_len(names_arr)
    if np.any(lengths == 0):
        raise DescriptorArrayError(f"'names' entry {int(np.flatnonzero(lengths == 0)[0])} is empty; every shape "
                                   "needs a name")
    if int(lengths.max()) > MAX_SHAPE_NAME:
        raise DescriptorArrayError(f"'names' entry {int(np.argmax(lengths))} is longer than {MAX_SHAPE_NAME} "
                                   "characters")
    if int(np.char.str_len(labels_arr).max()) > MAX_LABEL:
        raise DescriptorArrayError(f"a label is longer than {MAX_LABEL} characters")
    for what, arr in (("'names'", names_arr), ("'labels'", labels_arr)):
        # one regex over the joined text: names and labels end up in reports, logs and COPY streams
        if _CONTROL.search("".join(arr.tolist())):
            bad = next(i for i, v in enumerate(arr.tolist()) if _CONTROL.search(v))
            raise DescriptorArrayError(f"{what} entry {bad} contains a control character (tab, newline, ...)")
    unique, counts = np.unique(names_arr, return_counts=True)
    if unique.size != N:
        dups = unique[counts > 1]
        shown = ", ".join(repr(str(d)) for d in dups[:5])
        raise DescriptorDuplicateNamesError(
            f"'names' must be unique: {dups.size} name(s) repeat ({shown}{' ...' if dups.size > 5 else ''})")
    X64 = np.ascontiguousarray(X_arr, dtype=X_arr.dtype.newbyteorder("="))  # no copy when already so
    finite_rows = np.isfinite(X64).all(axis=1)
    if not finite_rows.all():
        bad = np.flatnonzero(~finite_rows)
        raise DescriptorNonFiniteError(
            f"'X' has NaN or infinite values in {bad.size} row(s), first {str(names_arr[bad[0]])!r} (row "
            f"{int(bad[0])})")
    scale_arr, S, pooled = _scales(scales, D, n_scales)
    return DescriptorFile(names=names_arr, labels=labels_arr, X=X64, scales=scale_arr, n_scales=S,
                          pooled_default=pooled)


def _open_source(source: str | os.PathLike | bytes | BinaryIO, max_bytes: int | None) -> BinaryIO:
    if isinstance(source, (bytes, bytearray, memoryview)):
        data = bytes(source)
        if max_bytes is not None and len(data) > max_bytes:
            raise DescriptorFileTooLargeError(f"the file is {len(data)} bytes, larger than the upload limit of "
                                              f"{max_bytes} bytes")
        return io.BytesIO(data)
    if isinstance(source, (str, os.PathLike)):
        path = Path(source)
        if not path.is_file():
            raise DescriptorFileNotNpzError(f"{path}: no such file")
        size = path.stat().st_size
        if max_bytes is not None and size > max_bytes:
            raise DescriptorFileTooLargeError(f"{path.name} is {size} bytes, larger than the limit of {max_bytes} "
                                              "bytes")
        return open(path, "rb")
    if max_bytes is not None:
        data = source.read(max_bytes + 1)
        if len(data) > max_bytes:
            raise DescriptorFileTooLargeError(f"the file is larger than the upload limit of {max_bytes} bytes")
        return io.BytesIO(data)
    return source


MAX_MEMBERS = 64  # an .npz of this format has at most 5 members: the central directory is read only below this
DEFAULT_MAX_UNCOMPRESSED = 1024**3  # bytes, all members decompressed (SCALESCOPE_MAX_NPZ_UNCOMPRESSED_BYTES)


def _npy_header(member, name: str) -> tuple[tuple[int, ...], np.dtype, int]:
    """(shape, dtype, header bytes) of a member's .npy header, read from the first bytes of its stream only."""
    try:
        version = np.lib.format.read_magic(member)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(member)
        else:
            shape, _, dtype = np.lib.format.read_array_header_2_0(member)
    except Exception as exc:  # noqa: BLE001 - not an npy header: a corrupt or foreign member
        raise DescriptorFileNotNpzError(f"member {name!r} of the .npz is not a NumPy array: {exc}") from exc
    return shape, dtype, member.tell()


def check_npz_members(handle: BinaryIO, max_uncompressed: int) -> None:
    """Refuse an archive that would decompress to more than ``max_uncompressed`` bytes, before decompressing.

    Checked from the headers only: the member count (end of central directory), each member's declared size
    (``file_size``) and their sum, and for every ``.npy`` member its header's ``shape`` x ``itemsize`` against
    both (a member whose header promises more data than its declared size is corrupt). Reading then cannot
    exceed the declared sizes: ``zipfile`` stops a member's stream at its ``file_size`` and NumPy reads exactly
    ``shape`` x ``itemsize`` bytes. Object (pickled) arrays are refused here, before any of their bytes is read.
    """
    handle.seek(0)
    end = zipfile._EndRecData(handle)  # noqa: SLF001 - the record's entry count, before ZipFile reads them all
    if end is None:
        raise DescriptorFileNotNpzError("not an .npz file (no zip directory)")
    if end[zipfile._ECD_ENTRIES_TOTAL] > MAX_MEMBERS:  # noqa: SLF001
        raise DescriptorFileNotNpzError(f"the .npz has {end[zipfile._ECD_ENTRIES_TOTAL]} members; this format has "  # noqa: SLF001
                                        f"at most {MAX_MEMBERS}")
    handle.seek(0)
    with zipfile.ZipFile(handle) as archive:
        infos = archive.infolist()
        total = sum(info.file_size for info in infos)
        if total > max_uncompressed:
            raise DescriptorNpzTooLargeError(
                f"the .npz decompresses to {total} bytes, more than the limit of {max_uncompressed} bytes")
        for info in infos:
            with archive.open(info) as member:
                shape, dtype, header = _npy_header(member, info.filename)
            if dtype.hasobject:
                raise DescriptorArrayError(f"array {info.filename.removesuffix('.npy')!r} holds Python objects, "
                                           "which cannot be read without pickle; save strings with dtype=str and "
                                           "numbers as numeric arrays")
            data = int(np.prod(shape, dtype=object)) * dtype.itemsize
            if data > max_uncompressed:
                raise DescriptorNpzTooLargeError(
                    f"array {info.filename!r} of the .npz holds {data} bytes, more than the limit of "
                    f"{max_uncompressed} bytes")
            if header + data != info.file_size:
                raise DescriptorFileNotNpzError(
                    f"member {info.filename!r} of the .npz is corrupt: its header promises {header + data} bytes, "
                    f"the archive declares {info.file_size}")


def read_descriptor_file(source: str | os.PathLike | bytes | BinaryIO, *, max_bytes: int | None = None,
                         max_uncompressed_bytes: int | None = DEFAULT_MAX_UNCOMPRESSED) -> DescriptorFile:
    """Read and check an ``.npz`` descriptor file (path, bytes or binary file object).

    ``max_bytes``: the size limit of the file itself (the API's upload limit). ``max_uncompressed_bytes``: the
    limit of its decompressed members, checked before anything is decompressed (:func:`check_npz_members`;
    None: no limit, for an operator's own files). Pickled (object) arrays are never loaded; a corrupt or
    truncated member is ``descriptor_not_npz``.
    """
    handle = _open_source(source, max_bytes)
    try:
        if not zipfile.is_zipfile(handle):
            raise DescriptorFileNotNpzError("not an .npz file (a NumPy zip archive from np.savez); got something "
                                            "else")
        try:
            check_npz_members(handle, max_uncompressed_bytes if max_uncompressed_bytes is not None else 2**63)
        except DescriptorImportError:
            raise
        except Exception as exc:  # noqa: BLE001 - a damaged directory or header (zipfile raises many kinds)
            raise DescriptorFileNotNpzError(f"not a readable .npz file: {exc}") from exc
        handle.seek(0)
        try:
            archive = np.load(handle, allow_pickle=False)
        except Exception as exc:  # noqa: BLE001 - a zip that NumPy cannot read is not an npz
            raise DescriptorFileNotNpzError(f"not a readable .npz file: {exc}") from exc
        if not isinstance(archive, np.lib.npyio.NpzFile):
            raise DescriptorFileNotNpzError("not an .npz file")
        with archive:
            arrays = _load_arrays(archive)
    finally:
        if handle is not source:
            handle.close()
    return validate_descriptor_arrays(arrays["names"], arrays["labels"], arrays["X"], arrays.get("scales"),
                                      n_scales=arrays.get("n_scales"))


def _load_arrays(archive) -> dict[str, np.ndarray]:
    missing = [key for key in REQUIRED_ARRAYS if key not in archive.files]
    if missing:
        raise DescriptorMissingArrayError(
            f"the .npz has no {', '.join(repr(m) for m in missing)} array (it has "
            f"{', '.join(repr(f) for f in archive.files) or 'none'}); required: names, labels, X")
    arrays = {}
    for key in (*REQUIRED_ARRAYS, "scales", "n_scales"):
        if key not in archive.files:
            continue
        try:
            arrays[key] = archive[key]
        except Exception as exc:  # noqa: BLE001 - object arrays were refused from the header: a corrupt member
            raise DescriptorFileNotNpzError(f"array {key!r} of the .npz is unreadable (corrupt or truncated): "
                                            f"{exc}") from exc
    return arrays
