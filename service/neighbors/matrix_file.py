"""The shared index file of one (database, dataset, descriptor key): its format, its mapping, its rows.

A 512-byte header of int64 slots, then page-aligned sections: descriptor ids, mesh ids, upload positions, alive
flags, the rows in float32 (memory-mapped, shared by every process of the host) and in float64 (never mapped: read
with ``os.pread``, so candidate rows cost page cache, not process memory).
"""

from __future__ import annotations

import mmap
import os
from pathlib import Path

import numpy as np

from service.errors import ScaleScopeError

MAGIC = 0x5353_4E4E_0001  # "SSNN" + format 1
HEADER_INTS = 64
HEADER_BYTES = HEADER_INTS * 8
# header slots
(H_MAGIC, H_D, H_CAP, H_N, H_VERSION, H_MAX_DESC, H_MAX_MESH, H_DEAD, H_SUPERSEDED, H_F32SAFE, H_DIRTY,
 H_CREATED) = range(12)


class NeighborError(ScaleScopeError):
    code = "neighbors_failed"
    http_status = 500


def _layout(D: int, cap: int) -> dict[str, tuple[int, int]]:
    """Byte (offset, length) of every section; sections start on 4 KiB pages."""
    def page(x: int) -> int:
        return (x + 4095) // 4096 * 4096

    sections, offset = {}, page(HEADER_BYTES)
    for name, nbytes in (("desc", 8 * cap), ("mesh", 8 * cap), ("pos", 8 * cap), ("alive", cap),
                         ("x32", 4 * cap * D), ("x64", 8 * cap * D)):
        sections[name] = (offset, nbytes)
        offset = page(offset + nbytes)
    sections["end"] = (offset, 0)
    return sections


class SharedMatrix:
    """One mapped index file (everything but the float64 section is mapped, MAP_SHARED)."""

    def __init__(self, path: Path):
        self.path = path
        self.fd = os.open(path, os.O_RDWR)
        try:
            head = np.frombuffer(os.pread(self.fd, HEADER_BYTES, 0), dtype="<i8")
            if head.shape[0] != HEADER_INTS or head[H_MAGIC] != MAGIC:
                raise NeighborError(f"{path} is not a ScaleScope neighbour index")
            self.D, self.cap = int(head[H_D]), int(head[H_CAP])
            self.sections = _layout(self.D, self.cap)
            mapped = self.sections["x64"][0]
            self._mm = mmap.mmap(self.fd, mapped, mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE)
        except BaseException:
            os.close(self.fd)
            raise
        buf = memoryview(self._mm)
        self.header = np.frombuffer(buf[:HEADER_BYTES], dtype="<i8")

        def view(name, dtype, shape):
            off, n = self.sections[name]
            return np.frombuffer(buf[off:off + n], dtype=dtype).reshape(shape)

        self.desc_ids = view("desc", "<i8", (self.cap,))
        self.mesh_ids = view("mesh", "<i8", (self.cap,))
        self.positions = view("pos", "<i8", (self.cap,))
        self.alive = view("alive", np.uint8, (self.cap,))
        self.X32 = view("x32", "<f4", (self.cap, self.D))
        self.x64_offset = self.sections["x64"][0]

    # header fields (the file is the truth: other processes write it under the lock)
    @property
    def n(self) -> int:
        return int(self.header[H_N])

    @property
    def version(self) -> int:
        return int(self.header[H_VERSION])

    @property
    def superseded(self) -> bool:
        return bool(self.header[H_SUPERSEDED])

    @property
    def n_live(self) -> int:
        return self.n - int(self.header[H_DEAD])

    @property
    def mapped_bytes(self) -> int:
        return self.sections["x64"][0]

    def read_rows64(self, rows: np.ndarray) -> np.ndarray:
        """Float64 rows (m, D) by ``pread`` (sorted for locality; page cache, not this process's memory).

        Each run of consecutive distinct rows is one ``preadv`` straight into its place in a buffer of the distinct
        rows, which is then indexed back to ``rows``' order and repeats: a re-rank can read thousands of scattered
        rows (replicated data keeps every copy of a shape), and per-row bytes objects and fancy-index stores cost
        ~5x the system calls."""
        rows = np.asarray(rows, dtype=np.int64)
        if rows.size == 0:
            return np.empty((0, self.D), dtype=np.float64)
        width = 8 * self.D
        distinct, inverse = np.unique(rows, return_inverse=True)
        buf = np.empty((distinct.size, self.D), dtype="<f8")
        starts = np.concatenate([[0], np.flatnonzero(np.diff(distinct) > 1) + 1, [distinct.size]]).tolist()
        first = distinct[starts[:-1]].tolist()
        for i, j, row in zip(starts[:-1], starts[1:], first, strict=True):
            got = os.preadv(self.fd, [memoryview(buf[i:j]).cast("B")], self.x64_offset + width * row)
            if got != width * (j - i):
                raise NeighborError(f"{self.path}: short read of rows {row}..{row + j - i - 1}")
        return np.asarray(buf[inverse.reshape(-1)], dtype=np.float64)

    def write_rows(self, start: int, desc_ids, mesh_ids, positions, X64: np.ndarray) -> None:
        """Rows [start, start + m) (the caller holds the build lock and publishes n afterwards)."""
        m = X64.shape[0]
        self.desc_ids[start:start + m] = desc_ids
        self.mesh_ids[start:start + m] = mesh_ids
        self.positions[start:start + m] = positions
        self.alive[start:start + m] = 1
        with np.errstate(over="ignore"):  # |x| > 3.4e38 is inf in float32: such a file is not float32_safe
            self.X32[start:start + m] = X64.astype(np.float32)
        os.pwrite(self.fd, np.ascontiguousarray(X64, dtype="<f8").tobytes(), self.x64_offset + 8 * self.D * start)

    def tombstone(self, rows: np.ndarray) -> int:
        """Mark rows dead (shared: every process stops ranking them). Returns how many were alive."""
        rows = np.asarray(rows, dtype=np.int64)
        rows = rows[self.alive[rows] == 1]
        if rows.size:
            self.alive[rows] = 0
            self.header[H_DEAD] += rows.size  # racing writers may double count: only a rebuild hint
        return int(rows.size)

    def close(self) -> None:
        """Unmap once no query uses the mapping. Another thread's in-flight query may still hold this object (it
        was dropped or replaced while that query ran), so the views stay valid and the descriptor is closed only
        when the last reference goes (``__del__``). A superseded file was renamed over: its blocks go with it."""
        try:
            self._mm.close()
        except BufferError:  # a view still referenced by an in-flight query: the mapping dies with it
            pass

    def __del__(self) -> None:
        fd, self.fd = getattr(self, "fd", None), None
        if fd is not None:
            os.close(fd)


def create_file(path: Path, D: int, cap: int, version: int, created: int) -> None:
    """An empty index file of capacity ``cap`` (sparse until rows are written)."""
    sections = _layout(D, cap)
    head = np.zeros(HEADER_INTS, dtype="<i8")
    head[[H_MAGIC, H_D, H_CAP, H_VERSION, H_F32SAFE, H_CREATED]] = [MAGIC, D, cap, version, 1, created]
    with open(path, "wb") as f:
        f.truncate(sections["end"][0])
        f.write(head.tobytes())


def vectors(blobs: list[bytes] | np.ndarray, D: int) -> np.ndarray:
    """(n, D) float64 from a repository chunk (blobs, or already a matrix)."""
    if isinstance(blobs, np.ndarray):
        X = blobs.reshape(blobs.shape[0], -1)
    else:
        X = np.frombuffer(b"".join(blobs), dtype="<f8").reshape(len(blobs), -1)
    if X.shape[1] != D:
        raise NeighborError(f"stored descriptor vectors have {X.shape[1]} values, expected {D}")
    return X

