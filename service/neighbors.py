"""Exact weighted k nearest shapes over one shared, memory-mapped descriptor matrix per (dataset, descriptor).

The distance is the paper's weighted distance with one weight per *dimension* ``wd`` (D,):
d_w(x, y) = sum_d wd_d (x_d - y_d)^2. For the built-in pooled descriptors wd = [w, w] (scale i owns dims i and T + i,
the paper's d_w); for an imported set wd = w[scales]. Ranking: ascending distance, ties by upload position.

How a query is answered exactly without a float64 pass over the whole matrix
-----------------------------------------------------------------------------
The index file holds every row twice: float32 (scanned; memory-mapped and shared by every process of the host)
and float64 (never mapped: only candidate rows are read with ``os.pread``, so they cost page cache, not process
memory). With A = sum wd q^2 (float64) and B(x) = sum wd x32^2 (float32, in the same pass), one BLAS
product G = X32 (wd q) gives the approximation a(x) = A + B(x) - 2 G(x) of d_w(q, x). Rounding x to float32
moves sqrt(d_w) by at most u ||x||_w (u = 2^-24, triangle inequality in the w-norm), and the float32 products and
sums of D terms err by at most gamma_D (A + B) (Cauchy-Schwarz bounds |sum wd q x| by (A + B) / 2); the float64
reference itself errs by (D + 3) 2^-53 (A + B). All of it is below E(x) = kappa (A + B(x)) with
kappa = (4 D + 32) u, so a(x) - E(x) <= d(x) <= a(x) + E(x) for every row. Then:

1. tau0 = the k-th smallest upper bound a + E over a strided sample of rows (any k rows' upper bounds bound the
   true k-th smallest distance d_k from above);
2. candidates = rows with a - E <= tau0, then tau1 = the k-th smallest upper bound among them, candidates with
   a - E <= tau1. Every row with d <= d_k (the true top k, and every row tied with the k-th) is a candidate,
   because a - E <= d <= d_k <= tau1;
3. the candidates' float64 rows are read and ranked by :func:`exact_distances`, ties by position.

No fallback is ever needed for correctness (the bound always holds); when float32 cannot represent the data
(|x| > 1e18, where squares would overflow) the index scans the float64 rows instead (``float32_safe`` = 0).

Any weight scale: rankings do not change when all weights are multiplied by one number, so the index ranks with
the weights divided by a power of two that brings the largest into (2^-16, 1] (:func:`normalised_weights`) and
multiplies the distances back (exact: the same bits as in the original scale). E carries an absolute term
(ABS_MARGIN) for float32 products that underflow; a weight vector spanning more than 2^100 takes the float64 path.
A distance beyond float64's range (~1.8e308: values near 1e308, a query of 1e200) is +inf, ranked after every finite
one; an answer that would contain one is refused (``distance_out_of_range``, 422), never sent as Infinity.

Sharing and freshness
---------------------
One file per (database, dataset, descriptor key) under ``cache_dir``: the first process builds it under an
exclusive ``flock`` into a temporary file and renames it into place; the others map it. The file is sized with
spare capacity; when the dataset's version (``datasets.version``) moved on, the process that notices takes the
lock and appends the rows with a descriptor id above the file's watermark (a primary-key range scan: cost
proportional to the new rows). A replaced descriptor (a mesh recomputed, a set re-imported) appends its new row
and tombstones the old one. Deleted shapes are caught at answer time: the top rows of every answer are checked
against the database in the same query that fetches their names (one indexed look-up of k ids); a row that is
gone is tombstoned in the shared file and the query re-ranked, so a deleted shape never appears. A
reconciliation (``(count, sum of descriptor ids)`` in the database against the file's live rows, at most every
``reconcile_seconds`` after a change, after every change up to ``reconcile_rows`` rows) drops deleted rows from the
count of shapes compared and catches what an id watermark cannot see (a transaction that committed a lower id
after a higher one: its rows appear within ``reconcile_seconds``); a missed row triggers a rebuild. When the capacity is
exhausted, or a third of the rows are tombstones, the file is rebuilt and the old one marked superseded (every process
re-maps on its next query).

Reused weight vectors: a projection filter
------------------------------------------
Uniform weights and ``saliency:<id>`` are asked again and again; for them (``reuse``) a second shared file per
(index file, weight vector) holds every row projected on the top 16 principal axes of the weighted rows
(:class:`Projection`: 68 bytes per row, coordinate-major). The projections' squared distance bounds d_w from
below, with a rigorous float32 margin, so one GEMV (a GEMM for a batch) over 17 float32 per row instead of 64
finds every row that can be within the k-th distance; those rows' float32 bounds and float64 rows finish as
above. How much it prunes depends on the data: smooth, correlated descriptors (HKS/WKS) keep ~k rows;
structureless ones keep most rows, and then the query takes the full pass (the answer is exact either way).

Per process, attached matrices and their projection files are bounded in bytes (LRU).
"""

from __future__ import annotations

import ctypes
import fcntl
import hashlib
import logging
import mmap
import os
import sys
import threading
import time
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from sqlalchemy.orm import Session

from service.errors import DistanceRangeError, ScaleScopeError
from service.storage import repository as repo

log = logging.getLogger("service.neighbors")

MAGIC = 0x5353_4E4E_0001  # "SSNN" + format 1
HEADER_INTS = 64
HEADER_BYTES = HEADER_INTS * 8
# header slots
(H_MAGIC, H_D, H_CAP, H_N, H_VERSION, H_MAX_DESC, H_MAX_MESH, H_DEAD, H_SUPERSEDED, H_F32SAFE, H_DIRTY,
 H_CREATED) = range(12)
U32 = 2.0**-24
FLOAT32_SAFE_ABS = 1e18  # beyond this the float32 squares (and the bound) could overflow
# absolute part of the float32 bound: products and conversions that underflow err by <= 2^-150 each, which relative
# margins do not cover; with |x|, |q| < 1e18 and weights in [2^-100, 1] (see normalised_weights) the sum over D <= 2^10
# dimensions stays far below this
ABS_MARGIN = 2.0**-80
TINY_WEIGHT = 2.0**-100  # a positive weight below this (relative to the largest) is not trusted to float32
SAMPLE_STRIDE = 64  # tau0 from every 64th row: ~ the (64 k)-th distance, so step 2 keeps ~64 k rows
FUSED_BLOCK_ROWS = 8_192  # rows per block of the full pass: 2 MB at D = 64, still cached for the second product
# (measured at 1M x 64: 12 % faster than 16,384 rows, 4,096 no better, 1,024 20 % slower)
NORMS_BLOCK_ROWS = 65_536  # rows per block when the norms are known: one GEMV per block, ~1.05 x a whole GEMV


class _Overflow(Exception):
    """A build found more rows than its capacity (rows committed between the count and the scan)."""


class NeighborError(ScaleScopeError):
    code = "neighbors_failed"
    http_status = 500


def kappa(D: int) -> float:
    """The relative error bound of the float32 pass (see the module docstring): E(x) = kappa (A + B(x))."""
    return (4 * D + 32) * U32


def _upper(low: np.ndarray, A, Blow: np.ndarray, kap: float) -> np.ndarray:
    """a + E from a - E (float64): E = kappa (A + B(x)) + ABS_MARGIN, with ``Blow`` = (1 - kappa) B(x) as the
    float32 pass computes it, so a + E = (a - E) + 2 kappa (A + Blow / (1 - kappa)) + 2 ABS_MARGIN."""
    return low + 2 * kap * (A + Blow.astype(np.float64) / (1 - kap)) + 2 * ABS_MARGIN


def normalised_weights(wd: np.ndarray) -> tuple[np.ndarray, int]:
    """(wd 2^-e, e): rankings do not change when every weight is multiplied by one number, so the index ranks with
    weights whose largest is in (2^-16, 1] (1e39 overflows float32, 1e-45 underflows it) and multiplies the
    distances back by 2^e. A power of two keeps every product exact: the distances are the same bits as in the
    original scale. Weights already in that range (uniform, saliency) are kept as they are (e = 0)."""
    top = float(wd.max(initial=0.0))
    if top == 0.0 or 2.0**-16 < top <= 1.0:
        return wd, 0
    mant, e = np.frexp(top)
    e = int(e) - 1 if mant == 0.5 else int(e)  # top 2^-e in (0.5, 1]
    return np.ldexp(wd, -e), e


def dimension_weights(weights: np.ndarray | None, scales: np.ndarray) -> np.ndarray:
    """Per-scale weights (S,) (None: uniform) -> per-dimension weights wd (D,) = w[scales], float64."""
    scales = np.asarray(scales, dtype=np.int64)
    if weights is None:
        return np.ones(scales.shape[0], dtype=np.float64)
    return np.asarray(weights, dtype=np.float64)[scales]


def pooled_scales(D: int) -> np.ndarray:
    """The paper's pooled layout: dimension d belongs to scale d mod (D / 2) (scale i owns dims i and T + i)."""
    return np.arange(D, dtype=np.int64) % (D // 2)


def exact_distances(Q: np.ndarray, X: np.ndarray, wd: np.ndarray) -> np.ndarray:
    """d_w between queries Q (B, D) and rows X (M, D): float64 (B, M), sum_d wd_d (q_d - x_d)^2.

    The elementwise form, not the core's |x|^2 + |y|^2 - 2 x.y expansion (``retrieval.squared_distances``, equal
    to ~1e-16 (A + B)): each row's value depends on that row alone, so equal rows tie exactly whichever subset of
    rows is ranked (a BLAS product may sum the columns of one call in different orders).
    """
    Q = np.atleast_2d(np.asarray(Q, dtype=np.float64))
    X = np.asarray(X, dtype=np.float64)
    out = np.empty((Q.shape[0], X.shape[0]), dtype=np.float64)
    used = np.flatnonzero(wd)  # a zero weight times an overflowed square would be NaN, not the 0 it is
    if used.size < wd.shape[0]:
        Q, X, wd = Q[:, used], X[:, used], wd[used]
    step = max(1, (1 << 21) // max(X.shape[1], 1))  # 16 MB temporaries
    with np.errstate(over="ignore"):  # beyond ~1.8e308 a distance is +inf: ranked last, refused if answered
        for j in range(Q.shape[0]):
            for s in range(0, X.shape[0], step):
                diff = X[s:s + step] - Q[j]
                np.square(diff, out=diff)
                out[j, s:s + step] = (diff * wd).sum(axis=1)
    return out


def brute_force(Q: np.ndarray, X: np.ndarray, positions: np.ndarray, wd: np.ndarray, k: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """The reference: float64 distances to every row, ranked by (distance, position); (B, k) rows and distances."""
    D = exact_distances(Q, X, wd)
    k = min(k, X.shape[0])
    rows = np.empty((D.shape[0], k), dtype=np.int64)
    for j in range(D.shape[0]):
        rows[j] = np.lexsort((positions, D[j]))[:k]
    return rows, np.take_along_axis(D, rows, axis=1)


# ---------------------------------------------------------------------------------------------------------------
# the shared file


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
        """Float64 rows (m, D) by ``pread`` (sorted for locality; page cache, not this process's memory)."""
        rows = np.asarray(rows, dtype=np.int64)
        out = np.empty((rows.shape[0], self.D), dtype=np.float64)
        if rows.size == 0:
            return out
        width = 8 * self.D
        order = np.argsort(rows, kind="stable")
        sorted_rows = rows[order]
        # runs of consecutive (or repeated) rows are read in one call
        starts = np.concatenate([[0], np.flatnonzero(np.diff(sorted_rows) > 1) + 1, [sorted_rows.size]])
        for i, j in zip(starts[:-1].tolist(), starts[1:].tolist(), strict=True):
            start, stop = int(sorted_rows[i]), int(sorted_rows[j - 1]) + 1
            block = np.frombuffer(os.pread(self.fd, width * (stop - start), self.x64_offset + width * start),
                                  dtype="<f8").reshape(stop - start, self.D)
            out[order[i:j]] = block[sorted_rows[i:j] - start]
        return out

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


# ---------------------------------------------------------------------------------------------------------------
# the lower-bound filter of a reused weight vector (uniform, saliency:<id>)

PROJ_MAGIC = 0x5353_4E50_0001  # "SSNP" + format 1
PROJ_DIMS = 16  # projected coordinates m: (m + 1) float32 per row, 68 MB per million rows
PROJ_SAMPLE_ROWS = 65_536  # rows the principal axes are estimated from
PROJ_PROBE = 256  # rows of smallest projected distance whose float32 bounds give tau0
PROJ_FULL_ELEMENTS = 1 << 20  # queries x rows up to which every g of a request is formed at once (4 MB)
PROJ_SAMPLE_GROUP = 16  # queries per product over the sample (16 x 65,536 float32 = 4 MB)
PROJ_BLOCK_ELEMENTS = 1 << 20  # queries x rows of projected values per GEMM block (4 MB of float32)
PROJ_MIN_LIMIT = 4096  # the filter gives up on a query when it would keep more than max(this, n / 8) rows
PROJ_SKIP_RATE = 0.5  # a weight vector whose recent queries fell back more often than this skips the filter ...
PROJ_RETRY_EVERY = 16  # ... except every 16th request, which tries it again (the data may have changed)
BATCH_SPLIT_QUERIES = 16  # a batch is divided over threads only into parts of at least this many queries
ROW_SPLIT_MIN_ROWS = 262_144  # an undivided request's full float32 pass is divided over threads from this many rows
# (p_h slots)
(P_MAGIC, P_D, P_M, P_CAP, P_N) = range(5)
(P_S, P_BUNC, P_BC) = range(3)


def _proj_layout(D: int, m: int, cap: int) -> dict[str, tuple[int, int]]:
    sections, offset = {}, 4096
    for name, nbytes in (("mu", 8 * D), ("sw", 8 * D), ("basis", 8 * m * D), ("P", 4 * cap * (m + 1))):
        sections[name] = (offset, nbytes)
        offset = (offset + nbytes + 4095) // 4096 * 4096
    sections["end"] = (offset, 0)
    return sections


class Projection:
    """Rows projected on the top m principal axes of the w-weighted, centred rows, shared by the host's processes.

    With y(x) = sqrt(wd) (x - mu) and Pi the (m, D) basis (orthonormal rows up to round-off, spectral norm s),
    ||Pi (y(q) - y(x))||^2 <= s^2 d_w(q, x): the projections' squared distance bounds s^2 d_w from below and is
    scanned over m + 1 float32 per row instead of D. Row i holds p = fl32(Pi y(x32_i)) and fl32(|p|^2), stored
    coordinate-major ((m + 1, N)), so one GEMV with [-2 p_q, 1] gives g = |p|^2 - 2 p.p_q for every row.
    Rounding: x -> x32 moves Pi y by <= s u ||sqrt(wd) x||, p -> fl32 by <= u s ||y||, p_q by <= u s ||y(q)||,
    in all delta = 1.01 u s (sqrt(b_unc) + sqrt(b_c) + sqrt(A_c)), with b_unc, b_c the largest uncentred and
    centred weighted squared norms of the rows and A_c = ||y(q)||^2; the GEMV errs by <= kappa_{m+1} (|p_q|^2 +
    2 |p|^2). So a row with d_w <= tau has g <= thr(tau) := (s sqrt(tau) + delta)^2 + E - |p_q|^2, with
    E = 2 kappa_{m+1} s^2 (1 + 4u) (A_c + b_c). Rows appended later are projected on the same axes (still a
    bound; a rebuilt index file gets new axes).
    """

    def __init__(self, path: Path):
        self.path = path
        self.fd = os.open(path, os.O_RDWR)
        try:
            head = np.frombuffer(os.pread(self.fd, 64, 0), dtype="<i8")
            if head[P_MAGIC] != PROJ_MAGIC:
                raise NeighborError(f"{path} is not a ScaleScope projection file")
            self.D, self.m, self.cap = int(head[P_D]), int(head[P_M]), int(head[P_CAP])
            self.sections = _proj_layout(self.D, self.m, self.cap)
            self._mm = mmap.mmap(self.fd, self.sections["end"][0], mmap.MAP_SHARED,
                                 mmap.PROT_READ | mmap.PROT_WRITE)
        except BaseException:
            os.close(self.fd)
            raise
        buf = memoryview(self._mm)
        self.header = np.frombuffer(buf[:128], dtype="<i8")
        self.meta = np.frombuffer(buf[128:256], dtype="<f8")

        def view(name, dtype, shape):
            off, n = self.sections[name]
            return np.frombuffer(buf[off:off + n], dtype=dtype).reshape(shape)

        self.mu = view("mu", "<f8", (self.D,))
        self.sw = view("sw", "<f8", (self.D,))
        self.basis = view("basis", "<f8", (self.m, self.D))
        self.PT = view("P", "<f4", (self.m + 1, self.cap))  # coordinate-major: a GEMV streams m + 1 rows
        # process-local: the rows' (1 - kappa) B(x) for this weight vector (float32 (n,), 4 MB per million rows),
        # so a full pass is one GEMV per block; and the filter's recent fall-back rate (see NeighborIndex._rank)
        self.norms = np.empty(0, dtype=np.float32)
        self.fallback_rate = 0.0
        self.asked = 0

    @property
    def n(self) -> int:
        return int(self.header[P_N])

    @property
    def nbytes(self) -> int:
        return self.sections["end"][0]

    def write(self, X32: np.ndarray, start: int) -> None:
        """Project rows [start, start + len(X32)) (the caller holds the file's lock, then publishes n)."""
        step = 1 << 15
        for s in range(0, X32.shape[0], step):
            X = X32[s:s + step].astype(np.float64)
            b_unc = float((np.square(X) @ np.square(self.sw)).max(initial=0.0))
            Y = (X - self.mu) * self.sw
            b_c = float(np.square(Y).sum(axis=1).max(initial=0.0))
            p = (Y @ self.basis.T).astype(np.float32)
            cols = slice(start + s, start + s + p.shape[0])
            self.PT[:self.m, cols] = p.T
            self.PT[self.m, cols] = np.square(p.astype(np.float64)).sum(axis=1)
            self.meta[P_BUNC] = max(self.meta[P_BUNC], b_unc * (1 + 8 * U32))
            self.meta[P_BC] = max(self.meta[P_BC], b_c * (1 + 8 * U32))

    def query(self, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """For queries Q (B, D): the GEMV operand (m + 1, B) float32, |p_q|^2 (B,), delta (B,) and E (B,)."""
        Yq = (Q - self.mu) * self.sw
        Ac = np.square(Yq).sum(axis=1)
        pq = (Yq @ self.basis.T).astype(np.float32)  # (B, m)
        operand = np.empty((self.m + 1, Q.shape[0]), dtype=np.float32)
        operand[:self.m] = -2 * pq.T
        operand[self.m] = 1
        qn = np.square(pq.astype(np.float64)).sum(axis=1)
        s, b_unc, b_c = (float(x) for x in self.meta[[P_S, P_BUNC, P_BC]])
        delta = 1.01 * U32 * s * (np.sqrt(b_unc) + np.sqrt(b_c) + np.sqrt(Ac)) + ABS_MARGIN
        E = 2 * kappa(self.m + 1) * s * s * (1 + 4 * U32) * (Ac + b_c) + ABS_MARGIN
        return operand, qn, delta, E

    def close(self) -> None:
        """As :meth:`SharedMatrix.close`: an in-flight query may still hold this projection."""
        try:
            self._mm.close()
        except BufferError:
            pass

    def __del__(self) -> None:
        fd, self.fd = getattr(self, "fd", None), None
        if fd is not None:
            os.close(fd)


def sample_rows(n: int, size: int, run: int = 512) -> np.ndarray:
    """About ``size`` row indices of [0, n) in evenly spread runs of ``run`` consecutive rows (all rows when
    n <= size): a sample a coordinate-major scan reads run by run, not cache line by cache line."""
    if n <= size:
        return np.arange(n)
    starts = np.linspace(0, n - run, size // run).astype(np.int64)
    return (starts[:, None] + np.arange(run)).ravel()


def principal_axes(X32: np.ndarray, alive: np.ndarray, wd: np.ndarray, m: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mu (D,), sqrt(wd) (D,), basis (m, D)): the top m principal axes of the weighted live rows (a sample)."""
    live = np.flatnonzero(alive)
    if live.size > PROJ_SAMPLE_ROWS:
        live = live[np.linspace(0, live.size - 1, PROJ_SAMPLE_ROWS).astype(np.int64)]
    X = X32[live].astype(np.float64)
    mu = X.mean(axis=0) if X.shape[0] else np.zeros(X32.shape[1])
    sw = np.sqrt(wd)
    Y = (X - mu) * sw
    _, vectors = np.linalg.eigh(Y.T @ Y)
    return mu, sw, np.ascontiguousarray(vectors[:, ::-1][:, :m].T)


def create_projection(path: Path, m: SharedMatrix, wd: np.ndarray, n: int) -> None:
    """Build the projection file of rows [0, n) of ``m`` for ``wd`` into a temporary file, then rename it."""
    dims = min(PROJ_DIMS, m.D)
    mu, sw, basis = principal_axes(m.X32[:n], m.alive[:n] == 1, wd, dims)
    sections = _proj_layout(m.D, dims, m.cap)
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        f.truncate(sections["end"][0])
    try:
        head = np.zeros(8, dtype="<i8")
        head[[P_MAGIC, P_D, P_M, P_CAP]] = [PROJ_MAGIC, m.D, dims, m.cap]
        with open(tmp, "r+b") as f:
            f.write(head.tobytes())
        p = Projection(tmp)
        try:
            p.mu[:], p.sw[:], p.basis[:] = mu, sw, basis
            p.meta[P_S] = float(np.linalg.norm(basis, 2)) * (1 + 1e-9)
            p.write(m.X32[:n], 0)
            p.header[P_N] = n
            p._mm.flush()
        finally:
            p.close()
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


# ---------------------------------------------------------------------------------------------------------------
# per-process registry


@dataclass
class Attached:
    matrix: SharedMatrix
    key: tuple[int, str]
    lock: threading.Lock = field(default_factory=threading.Lock)
    projections: OrderedDict = field(default_factory=OrderedDict)  # weight key -> Projection (mapped, shared)
    last_reconcile: float = 0.0
    reconciled_version: int = -1

    @property
    def nbytes(self) -> int:
        return self.matrix.mapped_bytes + sum(p.nbytes for p in self.projections.values())

    def close(self) -> None:
        for p in self.projections.values():
            p.close()
        self.projections.clear()
        self.matrix.close()


@dataclass(frozen=True)
class Answer:
    """One query's neighbours, nearest first: rows of the index, mesh ids, distances, names, labels."""

    mesh_ids: list[int]
    distances: list[float]
    names: list[str]
    labels: list[str | None]


class NeighborIndex:
    """Exact weighted k-NN over shared index files; one instance per process (thread-safe)."""

    MAX_PROJECTIONS_PER_MATRIX = 4  # mapped per process
    MAX_PROJECTION_FILES = 6  # kept on disk per index file

    def __init__(self, cache_dir: str | os.PathLike, cache_bytes: int, *, namespace: str = "",
                 reconcile_seconds: float = 60.0, reconcile_rows: int = 20_000, sessions=None,
                 projection_min_rows: int = 20_000, batch_threads: int = 1):
        self.dir = Path(cache_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.cache_bytes = int(cache_bytes)
        self.namespace = hashlib.sha256(namespace.encode()).hexdigest()[:12]
        self.reconcile_seconds = reconcile_seconds
        self.reconcile_rows = reconcile_rows  # up to this many rows, reconcile after every change (cheap there)
        self.projection_min_rows = projection_min_rows  # below it the full float32 pass is as cheap
        # a batch's queries are ranked in up to this many threads (the request's own and a pool): NumPy and BLAS
        # release the GIL, so the parts run on separate cores; each part scans the matrix itself
        self.batch_threads = max(1, int(batch_threads))
        self._pool: ThreadPoolExecutor | None = None
        self._pool_pid = 0
        # with a session factory, reconciliations of large collections run in a background thread (an O(N)
        # aggregate: seconds at 1M rows on a loaded machine, not to be paid by a query)
        self.sessions = sessions
        self._entries: OrderedDict[tuple[int, str], Attached] = OrderedDict()
        self._lock = threading.Lock()
        self._local = threading.local()  # per-thread scratch buffers
        self.builds = 0  # files this process built (observable in tests and benchmarks)
        self.appended = 0  # rows this process appended to shared files
        self.rebuilds = 0
        self.projected = 0  # queries answered through a projection file
        self.full_passes = 0  # queries answered by the full float32 pass
        self.filter_skipped = 0  # requests of a reused weight vector that went straight to the full pass

    # ---- files and locks
    def path_of(self, dataset_id: int, key: str) -> Path:
        tag = hashlib.sha256(key.encode()).hexdigest()[:16]
        return self.dir / f"{self.namespace}-d{dataset_id}-{tag}.idx"

    def _exclusive(self, path: Path):
        fd = os.open(str(path) + ".lock", os.O_RDWR | os.O_CREAT, 0o600)
        fcntl.flock(fd, fcntl.LOCK_EX)
        return fd

    @staticmethod
    def _release(fd: int) -> None:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)

    def _build(self, session: Session, dataset_id: int, key: str, D: int, path: Path) -> None:
        """Write a complete index file next to ``path`` and rename it into place (the caller holds the lock)."""
        for _ in range(3):
            try:
                return self._build_once(session, dataset_id, key, D, path)
            except _Overflow:
                continue
        raise NeighborError(f"dataset {dataset_id} kept growing while its neighbour index was built")

    def _build_once(self, session: Session, dataset_id: int, key: str, D: int, path: Path) -> None:
        version, created = repo.neighbor_dataset_state(session, dataset_id) or (0, 0)
        n_expected = repo.neighbor_row_count(session, dataset_id)
        cap = max(1024, int(n_expected * 1.25) + 1024)
        tmp = path.with_suffix(f".tmp{os.getpid()}")
        create_file(tmp, D, cap, version, created)
        m = SharedMatrix(tmp)
        try:
            n, safe, max_desc, max_mesh = 0, True, 0, 0
            for desc_ids, mesh_ids, positions, blobs in repo.neighbor_rows_after(session, dataset_id, key, 0):
                if n + len(blobs) > cap:  # more rows than the count said (a concurrent import): the next
                    raise _Overflow()  # query rebuilds with the new count
                X = _vectors(blobs, D)
                safe = safe and bool(np.all(np.abs(X) < FLOAT32_SAFE_ABS))
                m.write_rows(n, desc_ids, mesh_ids, positions, X)
                n += len(blobs)
                max_desc, max_mesh = max(max_desc, int(desc_ids.max())), max(max_mesh, int(mesh_ids.max()))
            m.header[[H_N, H_MAX_DESC, H_MAX_MESH, H_F32SAFE]] = [n, max_desc, max_mesh, int(safe)]
            m._mm.flush()
        except BaseException:
            m.close()
            tmp.unlink(missing_ok=True)
            raise
        m.close()
        os.replace(tmp, path)
        self.builds += 1
        log.info("neighbour index built: dataset %s %s, %d rows (capacity %d) -> %s", dataset_id, key, n, cap, path)

    @staticmethod
    def _stale(m: SharedMatrix, D: int, version: int, created: int) -> bool:
        """Not this dataset's current file: superseded, another length, another dataset row with the same id
        (a recreated or restored database), or ahead of the database."""
        return (m.superseded or m.D != D or int(m.header[H_CREATED]) != created or m.version > version)

    def _stale_now(self, session: Session, m: SharedMatrix, dataset_id: int, D: int, version: int,
                   created: int) -> tuple[bool, int, int]:
        """:meth:`_stale`, with a file ahead of ``version`` checked against the dataset's state read again:
        ``version`` was read when the request began, and another process may have appended an upload committed
        since (the file is then current, not ahead of the database). Returns (stale, version, created)."""
        if m.version > version and not self._stale(m, D, m.version, created):  # stale only by being ahead
            version, created = repo.neighbor_dataset_state(session, dataset_id) or (0, 0)
        return self._stale(m, D, version, created), version, created

    def _open(self, session: Session, dataset_id: int, key: str, D: int, version: int, created: int) -> Attached:
        path = self.path_of(dataset_id, key)
        for _ in range(3):
            if not path.exists():
                fd = self._exclusive(path)
                try:
                    if not path.exists():
                        self._build(session, dataset_id, key, D, path)
                finally:
                    self._release(fd)
            try:
                m = SharedMatrix(path)
            except FileNotFoundError:  # replaced between exists() and open(): look again
                continue
            stale, version, created = self._stale_now(session, m, dataset_id, D, version, created)
            if stale:
                m.close()
                fd = self._exclusive(path)
                try:  # another process may already have put a fresh file in place
                    probe = SharedMatrix(path)
                    stale, version, created = self._stale_now(session, probe, dataset_id, D, version, created)
                    probe.close()
                    if stale:
                        self._build(session, dataset_id, key, D, path)
                finally:
                    self._release(fd)
                continue
            # the file was built or synced against the database: its first check can wait a period
            return Attached(m, (dataset_id, key), last_reconcile=time.monotonic())
        raise NeighborError(f"could not open the neighbour index {path}")

    def attached(self, session: Session, dataset_id: int, key: str, D: int,
                 state: tuple[int, int] | None = None) -> Attached:
        """The up-to-date index of (dataset, key): attach or build, then append what the database added.

        ``state``: the dataset's ``(version, created_us)`` when the caller read it already (saves a query).
        """
        state = state or repo.neighbor_dataset_state(session, dataset_id)
        if state is None:
            raise NeighborError(f"dataset {dataset_id} does not exist")
        version, created = state
        with self._lock:
            entry = self._entries.get((dataset_id, key))
            if entry is not None:
                self._entries.move_to_end((dataset_id, key))
        if entry is not None:
            stale, version, created = self._stale_now(session, entry.matrix, dataset_id, D, version, created)
            if stale:
                self._drop((dataset_id, key))
                entry = None
        if entry is None:
            entry = self._open(session, dataset_id, key, D, version, created)
            with self._lock:
                old = self._entries.pop((dataset_id, key), None)
                self._entries[(dataset_id, key)] = entry
            if old is not None:
                old.close()
        if entry.matrix.version < version or entry.matrix.header[H_DIRTY]:
            entry = self._sync(session, entry, dataset_id, key, D, version)
        self._reconcile_later(session, entry, dataset_id, key, version)
        self._evict()
        return entry

    def _sync(self, session: Session, entry: Attached, dataset_id: int, key: str, D: int, version: int) -> Attached:
        path = self.path_of(dataset_id, key)
        fd = self._exclusive(path)
        try:
            m = entry.matrix
            if m.superseded:  # rebuilt by another process while we waited
                rebuilt = True
            elif m.version >= version and not m.header[H_DIRTY]:
                return entry
            else:
                rebuilt = False
                new = list(repo.neighbor_rows_after(session, dataset_id, key, int(m.header[H_MAX_DESC])))
                n_new = sum(len(c[3]) for c in new)
                dead_after = int(m.header[H_DEAD])
                if m.header[H_DIRTY] or m.n + n_new > m.cap or 3 * dead_after > max(m.n, 3072):
                    self._build(session, dataset_id, key, D, path)  # atomic rename over the old file
                    m.header[H_SUPERSEDED] = 1  # every process re-maps on its next query
                    self.rebuilds += 1
                    rebuilt = True
                else:
                    self._append(m, new, D)
                    m.header[H_VERSION] = max(m.version, version)
        finally:
            self._release(fd)
        if rebuilt:
            self._drop((dataset_id, key))
            return self.attached(session, dataset_id, key, D)
        return entry

    def _append(self, m: SharedMatrix, chunks: list, D: int) -> None:
        for desc_ids, mesh_ids, positions, blobs in chunks:
            X = _vectors(blobs, D)
            if not np.all(np.abs(X) < FLOAT32_SAFE_ABS):
                m.header[H_F32SAFE] = 0
            n = m.n
            if mesh_ids.min() <= m.header[H_MAX_MESH]:
                # a replaced descriptor (recomputed mesh, re-imported set): its older row dies
                old = np.flatnonzero(np.isin(m.mesh_ids[:n], mesh_ids) & (m.alive[:n] == 1))
                m.tombstone(old)
            m.write_rows(n, desc_ids, mesh_ids, positions, X)
            m.header[H_MAX_DESC] = int(desc_ids[-1])
            m.header[H_MAX_MESH] = max(int(m.header[H_MAX_MESH]), int(mesh_ids.max()))
            m.header[H_N] = n + len(blobs)  # published last: readers see complete rows only
            self.appended += len(blobs)

    def _reconcile_later(self, session: Session, entry: Attached, dataset_id: int, key: str, version: int) -> None:
        """At most every ``reconcile_seconds`` after a change: compare (count, id sum) of the live rows with the
        database; on a mismatch, diff the descriptor ids: rows gone are tombstoned, rows the watermark could not
        see (a transaction that committed a lower id after a higher one) mark the file dirty, so the next query
        rebuilds it. O(N) in the database, but only after changes and at most once per period."""
        now = time.monotonic()
        if entry.reconciled_version == version:
            return
        large = entry.matrix.n > self.reconcile_rows
        if large and now - entry.last_reconcile < self.reconcile_seconds:
            return
        entry.last_reconcile = now
        if large and self.sessions is not None:  # at most one per period: last_reconcile is already set
            threading.Thread(target=self._reconcile_in_background, args=(entry, dataset_id, key, version),
                             name="neighbors-reconcile", daemon=True).start()
            return
        self._reconcile(session, entry, dataset_id, key, version)

    def _reconcile_in_background(self, entry: Attached, dataset_id: int, key: str, version: int) -> None:
        try:
            with self.sessions() as session:
                self._reconcile(session, entry, dataset_id, key, version)
        except Exception:  # noqa: BLE001 - a failed check is retried after the next period; answers stay exact
            log.exception("neighbour index reconciliation of dataset %s %s failed", dataset_id, key)

    def _reconcile(self, session: Session, entry: Attached, dataset_id: int, key: str, version: int) -> None:
        m = entry.matrix
        if m.header is None:  # evicted meanwhile
            return
        n = m.n
        watermark = int(m.header[H_MAX_DESC])
        live = np.flatnonzero(m.alive[:n] == 1)
        local_ids = m.desc_ids[live]
        if repo.neighbor_fingerprint(session, dataset_id, key) != (int(live.size), int(local_ids.sum())):
            db_ids = repo.neighbor_descriptor_ids(session, dataset_id, key)
            gone = ~np.isin(local_ids, db_ids)
            m.tombstone(live[gone])  # deleted or replaced: gone for good, safe even while appends race
            missing = db_ids[np.isin(db_ids, local_ids, invert=True)]
            # rows above the watermark are simply not appended yet; only older ones were missed
            if (missing <= watermark).any():
                m.header[H_DIRTY] = 1
                return
        entry.reconciled_version = version

    # ---- byte-bounded LRU
    def _drop(self, key: tuple[int, str]) -> None:
        with self._lock:
            entry = self._entries.pop(key, None)
        if entry is not None:
            entry.close()

    def _evict(self) -> None:
        with self._lock:
            victims = []
            while len(self._entries) > 1 and self.nbytes_locked() > self.cache_bytes:
                victims.append(self._entries.popitem(last=False)[1])
        for victim in victims:
            log.info("neighbour index of dataset %s %s evicted (cache over %d bytes)", *victim.key, self.cache_bytes)
            victim.close()

    def nbytes_locked(self) -> int:
        return sum(e.nbytes for e in self._entries.values())

    @property
    def nbytes(self) -> int:
        """Bytes this process holds mapped (matrices' mapped sections + projection files)."""
        with self._lock:
            return self.nbytes_locked()

    def cached_keys(self) -> list[tuple[int, str]]:
        with self._lock:
            return list(self._entries)

    def close(self) -> None:
        with self._lock:
            pool = self._pool if self._pool_pid == os.getpid() else None
            self._pool = None
            entries, self._entries = list(self._entries.values()), OrderedDict()
        if pool is not None:  # outside the lock: a running part takes it to count
            pool.shutdown(wait=True)
        for entry in entries:
            entry.close()

    # ---- search
    def search(self, session: Session, dataset_id: int, key: str, D: int, Q: np.ndarray, wd: np.ndarray, k: int,
               exclude_mesh_ids: list[int | None] | None = None, state: tuple[int, int] | None = None,
               reuse: bool = False) -> tuple[list[Answer], int]:
        """The k nearest live rows to every query of ``Q`` (B, D), nearest first, ties by position.

        ``exclude_mesh_ids[j]`` (a stored query's own mesh) is never returned; ``reuse``: the weight vector is
        one that will be asked again (see :meth:`_rank`). Returns the answers and the number of live shapes
        compared.
        """
        Q = np.ascontiguousarray(Q, dtype=np.float64)
        wd, e_w = normalised_weights(np.ascontiguousarray(wd, dtype=np.float64))
        B = Q.shape[0]
        exclude = list(exclude_mesh_ids) if exclude_mesh_ids is not None else [None] * B
        entry = self.attached(session, dataset_id, key, D, state)
        m = entry.matrix
        full_before = self.full_passes
        answers: list[Answer | None] = [None] * B
        pending = list(range(B))
        for _ in range(8):  # each round tombstones what the database no longer has; rarely more than one
            n = m.n
            kk = [min(k + (exclude[j] is not None), n) for j in pending]
            rows, dists = self._rank(entry, n, Q[pending], wd, max(kk) if kk else 0, reuse)
            dists = [np.ldexp(d, e_w) for d in dists]  # back to the weights' own scale (exact: a power of 2)
            flat = {int(r) for j in range(len(pending)) for r in rows[j]}
            desc = m.desc_ids[sorted(flat)] if flat else np.empty(0, dtype=np.int64)
            live = repo.neighbor_live_rows(session, desc.tolist())
            dead = {r for r in flat if int(m.desc_ids[r]) not in live}
            still = []
            for j, qi in enumerate(pending):
                if any(int(r) in dead for r in rows[j][:kk[j]]):
                    still.append(qi)
                    continue
                if not np.all(np.isfinite(dists[j][:kk[j]])):
                    raise DistanceRangeError(
                        "the distances of this query exceed the float64 range (~1.8e308; the ranking is defined, "
                        "its distances are not): scale the descriptor values or the weights down")
                ids, ds, names, labels = [], [], [], []
                for r, d in zip(rows[j][:kk[j]], dists[j][:kk[j]], strict=False):
                    mesh_id, name, label = live[int(m.desc_ids[r])]
                    if mesh_id == exclude[qi]:
                        continue
                    ids.append(mesh_id), ds.append(float(d)), names.append(name), labels.append(label)
                answers[qi] = Answer(ids[:k], ds[:k], names[:k], labels[:k])
            if dead:
                m.tombstone(np.asarray(sorted(dead), dtype=np.int64))
            pending = still
            if not pending:
                break
        if pending:
            raise NeighborError("the collection changed faster than the neighbour query could settle")
        if B > 1 or self.full_passes > full_before:
            # a batch's or a full pass's buffers are not kept for the next query (PSS), nor is the heap they left
            self._drop_scratch("squares", "lows", *(("g",) if B > 1 else ()))
            trim_heap()
        return answers, m.n_live

    def _rank(self, entry: Attached, n: int, Q: np.ndarray, wd: np.ndarray, kk: int, reuse: bool = False
              ) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Exact top-kk live rows of [0, n) per query: (rows, float64 distances) lists, ranked.

        ``reuse``: the weight vector will be asked again (uniform, a saliency): scan its shared projection file
        (:class:`Projection`) instead of the whole float32 matrix; queries it cannot narrow take the full pass.
        A batch of at least 2 x BATCH_SPLIT_QUERIES queries is divided into up to ``batch_threads`` contiguous
        parts ranked at once (each query's answer is the same whichever part ranks it).
        """
        parts = min(self.batch_threads, Q.shape[0] // BATCH_SPLIT_QUERIES)
        if parts < 2:
            return self._rank_part(entry, n, Q, wd, kk, reuse, split_rows=True)
        chunks = np.array_split(np.arange(Q.shape[0]), parts)
        futures = [self._executor().submit(self._pooled, self._rank_part, entry, n, Q[c], wd, kk, reuse)
                   for c in chunks[1:]]
        try:
            results = [self._rank_part(entry, n, Q[chunks[0]], wd, kk, reuse)]
        finally:
            wait(futures)  # no part outlives the request (the matrix may be closed after it)
        results += [f.result() for f in futures]
        return [r for rows, _ in results for r in rows], [d for _, ds in results for d in ds]

    def _executor(self) -> ThreadPoolExecutor:
        """The batch threads of this process (created after a fork: a pool's threads do not survive one)."""
        with self._lock:
            if self._pool is None or self._pool_pid != os.getpid():
                share_main_heap()
                self._pool = ThreadPoolExecutor(self.batch_threads - 1, thread_name_prefix="neighbors-batch")
                self._pool_pid = os.getpid()
            return self._pool

    def _pooled(self, fn, *args):
        """``fn(*args)`` in a pool thread, which then drops its scratch buffers (see :meth:`search`)."""
        try:
            return fn(*args)
        finally:
            self._drop_scratch("g", "squares", "lows")

    def _rank_part(self, entry: Attached, n: int, Q: np.ndarray, wd: np.ndarray, kk: int, reuse: bool,
                   split_rows: bool = False) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """:meth:`_rank` for queries Q (B, D) in the calling thread (``split_rows``: see :meth:`_candidates`)."""
        m = entry.matrix
        B = Q.shape[0]
        if kk == 0 or n == 0:
            return [np.empty(0, np.int64)] * B, [np.empty(0)] * B
        alive = m.alive[:n]
        has_dead = bool(m.header[H_DEAD])
        with np.errstate(over="ignore"):  # only the float32 path uses A, and only for |q| < 1e18
            A = (np.square(Q) * wd).sum(axis=1)  # (B,) float64
        safe = (bool(m.header[H_F32SAFE]) and bool(np.all(np.abs(Q) < FLOAT32_SAFE_ABS))
                and not np.any((wd > 0) & (wd < TINY_WEIGHT)))  # wd as normalised by search
        if not safe:
            candidates = [np.flatnonzero(alive == 1)] * B
        else:
            candidates: list[np.ndarray | None] = [None] * B
            p = self._projection(entry, wd, n) if reuse and n >= self.projection_min_rows else None
            filtered = p is not None and self._worth_filtering(p)
            if filtered:
                candidates = self._projected_candidates(entry, p, n, Q, wd, A, kk, alive if has_dead else None)
            rest = [j for j in range(B) if candidates[j] is None]
            if filtered:  # the weight vector's measured fall-back rate decides whether the next ones try it
                p.fallback_rate = 0.75 * p.fallback_rate + 0.25 * (len(rest) / B)
            with self._lock:  # batch parts count from several threads
                self.filter_skipped += p is not None and not filtered
                self.projected += B - len(rest)
                self.full_passes += len(rest)
            if rest:
                norms = self._norms(entry, p, wd, n) if p is not None else None
                full = self._candidates(entry, n, Q[rest], wd, A[rest], kk, alive if has_dead else None, split_rows,
                                        norms)
                for j, c in zip(rest, full, strict=True):
                    candidates[j] = c
        union = np.unique(np.concatenate(candidates)) if B > 1 else candidates[0]
        X64 = m.read_rows64(union)
        out_rows, out_d = [], []
        positions = m.positions[:n]
        for j in range(B):
            cand = candidates[j]
            sub = X64 if B == 1 else X64[np.searchsorted(union, cand)]
            d = exact_distances(Q[j:j + 1], sub, wd)[0] if cand.size else np.empty(0)
            order = np.lexsort((positions[cand], d))[:kk]
            out_rows.append(cand[order]), out_d.append(d[order])
        return out_rows, out_d

    # ---- the projection filter of a reused weight vector
    @staticmethod
    def _worth_filtering(p: Projection) -> bool:
        """Try the projection filter for this request? Not when most of the weight vector's recent queries fell
        back to the full pass (structureless data: the filter's pass would only add to it), except every
        PROJ_RETRY_EVERY-th request, which measures it again."""
        p.asked += 1
        return p.fallback_rate <= PROJ_SKIP_RATE or p.asked % PROJ_RETRY_EVERY == 0

    def _norms(self, entry: Attached, p: Projection, wd: np.ndarray, n: int) -> np.ndarray:
        """(1 - kappa) B(x) of rows [0, n) for the projection's weight vector, float32 (n,), as :meth:`_scan`
        computes them; kept beside the projection (rows are append-only, so only new rows are computed)."""
        have = p.norms
        if have.shape[0] >= n:
            return have[:n]
        w32 = (wd * (1 - kappa(entry.matrix.D))).astype(np.float32)
        X32 = entry.matrix.X32
        out = np.empty(n, dtype=np.float32)
        out[:have.shape[0]] = have
        squares = np.empty((FUSED_BLOCK_ROWS, X32.shape[1]), dtype=np.float32)
        for s0 in range(have.shape[0], n, FUSED_BLOCK_ROWS):
            e = min(n, s0 + FUSED_BLOCK_ROWS)
            np.matmul(np.square(X32[s0:e], out=squares[:e - s0]), w32, out=out[s0:e])
        with entry.lock:
            if p.norms.shape[0] < n:
                p.norms = out
        return out

    def _projection(self, entry: Attached, wd: np.ndarray, n: int) -> Projection:
        """The shared projection file of (this index file, wd), built or extended to cover rows [0, n)."""
        wkey = wd.tobytes()
        m = entry.matrix
        with entry.lock:
            p = entry.projections.get(wkey)
            if p is not None:
                entry.projections.move_to_end(wkey)
        if p is None:
            inode = os.fstat(m.fd).st_ino  # a rebuilt index file is another inode: its projections are new
            path = m.path.with_name(f"{m.path.name}.{inode}.{hashlib.sha256(wkey).hexdigest()[:16]}.proj")
            if not path.exists():
                fd = self._exclusive(path)
                try:
                    if not path.exists():
                        self._prune_projections(m.path, inode)
                        create_projection(path, m, wd, n)
                finally:
                    self._release(fd)
            p = Projection(path)
            with entry.lock:
                old = entry.projections.pop(wkey, None)
                entry.projections[wkey] = p
                victims = [old] if old is not None else []
                while len(entry.projections) > self.MAX_PROJECTIONS_PER_MATRIX:
                    victims.append(entry.projections.popitem(last=False)[1])
            for victim in victims:
                victim.close()
        if p.n < n:  # rows appended since: project them (cost proportional to the new rows)
            fd = self._exclusive(p.path)
            try:
                if p.n < n:
                    start = p.n
                    p.write(m.X32[start:n], start)
                    p.header[P_N] = n
            finally:
                self._release(fd)
        return p

    def _prune_projections(self, index_path: Path, inode: int) -> None:
        """Delete the projection files of superseded index files, and the oldest beyond MAX_PROJECTION_FILES
        (a process still mapping one keeps its pages until it lets go)."""
        files = []
        for f in index_path.parent.glob(index_path.name + ".*.proj"):
            try:
                if f.name.split(".")[-3] != str(inode):
                    f.unlink(missing_ok=True)
                else:
                    files.append((f.stat().st_mtime, f))
            except (OSError, IndexError):
                continue
        for _, f in sorted(files)[:max(0, len(files) + 1 - self.MAX_PROJECTION_FILES)]:
            f.unlink(missing_ok=True)

    def _projected_candidates(self, entry: Attached, p: Projection, n: int, Q: np.ndarray, wd: np.ndarray,
                              A: np.ndarray, kk: int, alive: np.ndarray | None) -> list[np.ndarray | None]:
        """Rows that may hold each query's top kk, from one pass over the projections (a GEMM over the batch);
        None: the filter would keep too many rows, that query takes the full pass.

        With g the projected values of the rows (:class:`Projection`), per query:
        1. on a sample of at most PROJ_SAMPLE_ROWS rows, the PROJ_PROBE * (sample / n) rows of smallest
           g; tau0 = the kk-th smallest of their float32 upper bounds a + E (any kk live rows' upper bounds bound
           the kk-th distance d_kk from above);
        2. one pass: rows with g <= thr(tau0), i.e. every row with d <= tau0;
           A query whose sample has more than n / 8 of its rows within thr(tau0) stops here (the full pass answers);
        3. tau1 = min(tau0, kk-th smallest upper bound of the 4 kk hits of smallest g); hits with g <= thr(tau1);
        4. their float32 bounds: tau2 = min(tau1, kk-th smallest upper bound), keep rows with a - E <= tau2.
        Every row with d <= d_kk (the top kk and every row tied with the kk-th) survives all four steps.
        """
        m = entry.matrix
        B = Q.shape[0]
        PT, X32 = p.PT[:, :n], m.X32[:n]
        operand, qn, delta, E = p.query(Q)  # (m + 1, B) float32
        s = float(p.meta[P_S])
        qw32 = (Q * wd).astype(np.float32)
        srows = sample_rows(n, PROJ_SAMPLE_ROWS)
        if alive is not None:
            srows = srows[alive[srows] == 1]
        # a few queries: their g for every row at once (the sample read from it); a large batch: the sample's
        # product first, then row blocks that stay in cache
        G = None
        if B * n <= PROJ_FULL_ELEMENTS:
            G = self._scratch("g", (B, n))
            if B == 1:  # a GEMV proper (BLAS takes the (1, m + 1) x (m + 1, n) product slower)
                np.matmul(operand[:, 0], PT, out=G[0])
            else:
                np.matmul(operand.T, PT, out=G)
        tau0 = np.full(B, np.inf)
        limit = max(PROJ_MIN_LIMIT, n // 8)
        hopeless = np.zeros(B, dtype=bool)
        c = max(6 * kk, PROJ_PROBE * srows.size // n)
        if srows.size >= c:
            Ps = PT[:, srows] if G is None else None  # (m + 1, s)
            for j in range(B):
                if G is not None:
                    gs = G[j, srows]
                else:
                    if j % PROJ_SAMPLE_GROUP == 0:
                        Gs = operand[:, j:j + PROJ_SAMPLE_GROUP].T @ Ps  # (<= group, s)
                    gs = Gs[j % PROJ_SAMPLE_GROUP]
                t = np.partition(gs, c - 1)[c - 1] if c < srows.size else np.inf
                probe = srows[gs <= t]
                _, up = self._bounds32(X32[probe], qw32[j], wd, A[j])
                tau0[j] = np.partition(up, kk - 1)[kk - 1]
                # the sample's share of rows within thr(tau0) predicts the pass's hits: too many, stop here
                share = np.count_nonzero(gs <= _projected_threshold(s, tau0[j], delta[j], E[j], qn[j])) / gs.size
                hopeless[j] = share * n > limit
        thr = _projected_threshold(s, tau0, delta, E, qn)[:, None]
        thr[hopeless] = -np.inf
        block = max(4096, PROJ_BLOCK_ELEMENTS // B)
        counts = np.where(hopeless, limit + 1, 0)
        found_r, found_c, found_g = [], [], []
        if G is not None:
            block = n
        else:
            buf = self._scratch("g", (B, min(block, n)))
        for s0 in range(0, n, block):
            e = min(n, s0 + block)
            g = G if G is not None else np.matmul(operand.T, PT[:, s0:e], out=buf[:, :e - s0])  # (B, bm)
            if alive is not None:
                g[:, alive[s0:e] == 0] = np.nan  # never <= any threshold
            hit = np.flatnonzero(g <= thr)  # flat (query, row) indices: one call for the block
            c_, r = np.divmod(hit, e - s0)
            found_r.append(r + s0), found_c.append(c_), found_g.append(g.ravel()[hit])
            counts += np.bincount(c_, minlength=B)
            thr[counts > limit] = -np.inf  # too many: stop collecting, the full pass answers it
        r, c_, gv = np.concatenate(found_r), np.concatenate(found_c), np.concatenate(found_g)
        order = np.argsort(c_, kind="stable")  # by query, rows ascending within each (blocks in order)
        bounds = np.searchsorted(c_[order], np.arange(B + 1))
        out: list[np.ndarray | None] = []
        for j in range(B):
            if counts[j] > limit:
                out.append(None)
                continue
            idx = order[bounds[j]:bounds[j + 1]]
            rows, gj = r[idx], gv[idx]
            tau = tau0[j]
            if rows.size > 8 * kk:  # a tighter tau from the hits' best rows by g: fewer float32 rows to read
                best = np.argpartition(gj, 4 * kk - 1)[:4 * kk]
                _, up = self._bounds32(X32[rows[best]], qw32[j], wd, A[j])
                tau = min(tau, np.partition(up, kk - 1)[kk - 1])
                rows = rows[gj <= _projected_threshold(s, tau, delta[j], E[j], qn[j])]
            if rows.size > kk:
                low, up = self._bounds32(X32[rows], qw32[j], wd, A[j])
                tau = min(tau, np.partition(up, kk - 1)[kk - 1])
                rows = rows[low <= tau * (1 + 4 * U32)]
            out.append(rows)
        return out

    def _drop_scratch(self, *names: str) -> None:
        """Forget this thread's scratch buffers ``names`` (see :meth:`_scratch`)."""
        for name in names:
            self._local.__dict__.pop(name, None)

    def _scratch(self, name: str, shape: tuple[int, ...]) -> np.ndarray:
        """A float32 buffer of ``shape`` reused by this thread's queries: a fresh multi-MB array page-faults on
        every use (a 4 MB GEMV output alone costs more than the GEMV). Single projected queries keep theirs;
        batches and full passes drop theirs afterwards (see :meth:`search`)."""
        size = int(np.prod(shape))
        have = getattr(self._local, name, None)
        if have is None or have.size < size:
            have = np.empty(size, dtype=np.float32)
            setattr(self._local, name, have)
        return have[:size].reshape(shape)

    @staticmethod
    def _bounds32(X: np.ndarray, qw32: np.ndarray, wd: np.ndarray, A: float) -> tuple[np.ndarray, np.ndarray]:
        """a - E and a + E (float64 (r,)) of the float32 rows X (r, D) for one query (the module docstring)."""
        kap = kappa(X.shape[1])
        Blow = np.square(X) @ (wd * (1 - kap)).astype(np.float32)
        low32 = X @ qw32
        low32 *= np.float32(-2.0)
        low32 += Blow
        low = low32.astype(np.float64) + A * (1 - kap) - ABS_MARGIN
        return low, _upper(low, A, Blow, kap)

    def _candidates(self, entry: Attached, n: int, Q: np.ndarray, wd: np.ndarray, A: np.ndarray, kk: int,
                    alive: np.ndarray | None, split_rows: bool = False, norms: np.ndarray | None = None
                    ) -> list[np.ndarray]:
        """Rows whose lower bound a - E is within the k-th upper bound (steps 1-2 of the module docstring): one
        pass over the float32 matrix, the weighted norms B(x) computed block by block in the same pass (a block
        is still in cache for its product), so a new weight vector costs no second pass and no stored norms.
        ``split_rows``: the pass over at least ROW_SPLIT_MIN_ROWS rows is divided into ``batch_threads``
        contiguous row ranges scanned at once (only from a request's own thread, never from a batch part).
        ``norms``: the rows' (1 - kappa) B(x) already known (:meth:`_norms`): the pass is then one GEMV (GEMM) per
        block and nothing else over the matrix."""
        m = entry.matrix
        kap = kappa(m.D)
        B = Q.shape[0]
        w32 = (wd * (1 - kap)).astype(np.float32)  # Blow = (1 - kappa) B(x) in float32
        Qw = (Q * wd).astype(np.float32)  # (B, D)
        X32 = m.X32[:n]
        up_scale = (1 + kap) / (1 - kap)
        # 1. tau0 from a strided sample (all rows when small)
        stride = SAMPLE_STRIDE if n >= SAMPLE_STRIDE * kk * 4 else 1
        srows = np.arange(0, n, stride)
        if alive is not None:
            srows = srows[alive[srows] == 1]
        # a strided view (BLAS reads it with a leading dimension; no 4 MB gather) unless dead rows are left out
        Xs = X32[0:n:stride] if alive is None else X32[srows]
        G = (Xs @ Qw.T).astype(np.float64)  # (s, B)
        Bs = np.square(Xs) @ w32 if norms is None else norms[srows]
        up = Bs[:, None].astype(np.float64) * up_scale + A[None, :] * (1 + kap) - 2.0 * G + ABS_MARGIN
        if srows.shape[0] >= kk:
            tau0 = np.partition(up, kk - 1, axis=0)[kk - 1]
        else:
            tau0 = np.full(B, np.inf)
        # 2. one pass: rows with a - E <= tau0 (in float32: threshold rounded up, kappa covers the rest)
        thr = np.nextafter((tau0 - A * (1 - kap) + ABS_MARGIN).astype(np.float32), np.float32(np.inf))
        # lows: <= 4 MB; with known norms no block is read twice, so larger blocks (fewer NumPy calls per row)
        block = min(FUSED_BLOCK_ROWS if norms is None else NORMS_BLOCK_ROWS,
                    max(1024, PROJ_BLOCK_ELEMENTS // max(B, 1)))
        parts = self.batch_threads if split_rows and n >= ROW_SPLIT_MIN_ROWS else 1
        edges = [n * i // parts // block * block for i in range(parts)] + [n]  # whole blocks per part
        scans = [self._executor().submit(self._pooled, self._scan, X32, a, b, block, w32, Qw, thr, alive, norms)
                 for a, b in zip(edges[1:-1], edges[2:], strict=True)]
        try:
            found = [self._scan(X32, 0, edges[1], block, w32, Qw, thr, alive, norms)]
        finally:
            wait(scans)
        found += [f.result() for f in scans]  # in row order: each query's rows stay ascending
        r, c, low, b = (np.concatenate(x) for x in zip(*found, strict=True))
        low = low.astype(np.float64) + A[c] * (1 - kap) - ABS_MARGIN  # a - E per candidate
        # tau1: the k-th smallest upper bound among each query's candidates; keep those with a - E <= tau1
        upper = _upper(low, A[c], b, kap)
        out = []
        order = np.argsort(c, kind="stable")
        bounds = np.searchsorted(c[order], np.arange(B + 1))
        for j in range(B):
            idx = order[bounds[j]:bounds[j + 1]]
            if idx.size > kk:
                tau1 = np.partition(upper[idx], kk - 1)[kk - 1]
                idx = idx[low[idx] <= tau1 * (1 + 4 * U32)]
            out.append(np.sort(r[idx]))
        return out

    def _scan(self, X32: np.ndarray, start: int, stop: int, block: int, w32: np.ndarray, Qw: np.ndarray,
              thr: np.ndarray, alive: np.ndarray | None, norms: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
        """Step 2 of :meth:`_candidates` over rows [start, stop): (rows, query indices, float32 a - E - A (1 -
        kappa), float32 (1 - kappa) B(x)) of every (row, query) with a - E <= tau0, by row then query."""
        if norms is None:
            squares = self._scratch("squares", (block, X32.shape[1]))
        lows = self._scratch("lows", (block, Qw.shape[0]))
        Qm2 = Qw.T * np.float32(-2.0)  # exact (a power of two): fl(x . -2q) = -2 fl(x . q)
        if Qm2.shape[1] == 1:
            Qm2 = Qm2[:, 0]  # a GEMV proper for one query
            mask = np.empty(block, dtype=bool)
        found_r, found_c, found_low, found_b = [], [], [], []
        for s in range(start, stop, block):
            e = min(stop, s + block)
            Xb = X32[s:e]
            Bb = np.square(Xb, out=squares[:e - s]) @ w32 if norms is None else norms[s:e]  # (bm,)
            low = lows[:e - s]
            if Qm2.ndim == 1:  # one query: 1-D operations throughout (2-D ones over (bm, 1) cost per element)
                low1 = np.matmul(Xb, Qm2, out=low[:, 0])
                np.add(low1, Bb, out=low1)
                if alive is not None:
                    low1[alive[s:e] == 0] = np.nan  # never <= any threshold, even an infinite one
                r = np.flatnonzero(np.less_equal(low1, thr[0], out=mask[:e - s]))
                c = np.zeros(r.shape[0], dtype=np.int64)
            else:
                np.matmul(Xb, Qm2, out=low)  # (bm, B)
                low += Bb[:, None]
                if alive is not None:
                    low[alive[s:e] == 0] = np.nan
                r, c = np.nonzero(low <= thr[None, :])
            if r.size:
                found_r.append(r + s), found_c.append(c), found_low.append(low[r, c]), found_b.append(Bb[r])
        if not found_r:
            return (np.empty(0, np.int64), np.empty(0, np.int64), np.empty(0, np.float32), np.empty(0, np.float32))
        return tuple(np.concatenate(x) for x in (found_r, found_c, found_low, found_b))


def _projected_threshold(s: float, tau, delta, E, qn):
    """thr(tau) of :class:`Projection` rounded up to float32: every row with d_w <= tau has g <= thr(tau)
    (scalars, or (B,) arrays for B queries)."""
    thr = (s * np.sqrt(np.asarray(tau) * (1 + 1e-12)) + delta) ** 2 + E - qn
    return np.nextafter(np.asarray(thr).astype(np.float32), np.float32(np.inf))


def _libc():
    try:
        return ctypes.CDLL("libc.so.6") if sys.platform.startswith("linux") else None
    except OSError:
        return None


_LIBC = _libc()


def share_main_heap() -> None:
    """Threads created from now on allocate from glibc's main heap (``M_ARENA_MAX`` = 1) instead of an arena of
    their own: a batch thread's arena kept ~40 MB per API process after each batch (in-process at 1M x 64, 100
    queries), which :func:`trim_heap` did not give back; with the main heap the process ends where a batch on one
    thread ends, at the same speed (alternated runs, within noise)."""
    if _LIBC is not None:
        _LIBC.mallopt(-8, 1)  # M_ARENA_MAX (malloc.h)


def trim_heap() -> None:
    """Give freed heap pages back to the system. A batch's or a full pass's temporaries (tens of MB) would
    otherwise stay in glibc's heap and count as this process's memory (PSS) for as long as it lives."""
    if _LIBC is not None:
        _LIBC.malloc_trim(0)


def _vectors(blobs: list[bytes] | np.ndarray, D: int) -> np.ndarray:
    """(n, D) float64 from a repository chunk (blobs, or already a matrix)."""
    if isinstance(blobs, np.ndarray):
        X = blobs.reshape(blobs.shape[0], -1)
    else:
        X = np.frombuffer(b"".join(blobs), dtype="<f8").reshape(len(blobs), -1)
    if X.shape[1] != D:
        raise NeighborError(f"stored descriptor vectors have {X.shape[1]} values, expected {D}")
    return X

