"""Exact weighted k nearest shapes over one shared, memory-mapped descriptor matrix per (dataset, descriptor).

The distance is the paper's weighted distance with one weight per *dimension* ``wd`` (D,):
d_w(x, y) = sum_d wd_d (x_d - y_d)^2. For the built-in pooled descriptors wd = [w, w] (scale i owns dims i and T + i,
the paper's d_w); for an imported set wd = w[scales]. Ranking: ascending distance, ties by upload position.

How a query is answered exactly without a float64 pass over the whole matrix
-----------------------------------------------------------------------------
The index file holds every row twice: float32 (scanned; memory-mapped and shared by every process of the host)
and float64 (never mapped: only candidate rows are read with ``os.pread``, so they cost page cache, not process
memory). With A = sum wd q^2 (float64) and B(x) = sum wd x32^2 (float32, cached per weight vector), one BLAS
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

Per process, attached matrices and their per-weight-vector norms are bounded in bytes (LRU).
"""

from __future__ import annotations

import fcntl
import hashlib
import logging
import mmap
import os
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from sqlalchemy.orm import Session

from service.errors import ScaleScopeError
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
SAMPLE_STRIDE = 64  # tau0 from every 64th row: ~ the (64 k)-th distance, so step 2 keeps ~64 k rows
BLOCK_ELEMENTS = 1 << 22  # rows x queries per GEMM block (16 MB of float32)


class _Overflow(Exception):
    """A build found more rows than its capacity (rows committed between the count and the scan)."""


class NeighborError(ScaleScopeError):
    code = "neighbors_failed"
    http_status = 500


def kappa(D: int) -> float:
    """The relative error bound of the float32 pass (see the module docstring): E(x) = kappa (A + B(x))."""
    return (4 * D + 32) * U32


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
    step = max(1, (1 << 21) // max(X.shape[1], 1))  # 16 MB temporaries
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
        width = 8 * self.D
        order = np.argsort(rows, kind="stable")
        i = 0
        sorted_rows = rows[order]
        while i < sorted_rows.shape[0]:  # coalesce runs of consecutive rows into one read
            j = i + 1
            while j < sorted_rows.shape[0] and sorted_rows[j] <= sorted_rows[j - 1] + 1:
                j += 1
            start, stop = int(sorted_rows[i]), int(sorted_rows[j - 1]) + 1
            block = np.frombuffer(os.pread(self.fd, width * (stop - start), self.x64_offset + width * start),
                                  dtype="<f8").reshape(stop - start, self.D)
            out[order[i:j]] = block[sorted_rows[i:j] - start]
            i = j
        return out

    def write_rows(self, start: int, desc_ids, mesh_ids, positions, X64: np.ndarray) -> None:
        """Rows [start, start + m) (the caller holds the build lock and publishes n afterwards)."""
        m = X64.shape[0]
        self.desc_ids[start:start + m] = desc_ids
        self.mesh_ids[start:start + m] = mesh_ids
        self.positions[start:start + m] = positions
        self.alive[start:start + m] = 1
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
        """Unmap and close. A superseded file was renamed over, so its blocks go with the last mapping."""
        self.header = self.desc_ids = self.mesh_ids = self.positions = self.alive = self.X32 = None
        try:
            self._mm.close()
        except BufferError:  # a view still referenced by an in-flight query: the mapping dies with it
            pass
        os.close(self.fd)


def create_file(path: Path, D: int, cap: int, version: int, created: int) -> None:
    """An empty index file of capacity ``cap`` (sparse until rows are written)."""
    sections = _layout(D, cap)
    head = np.zeros(HEADER_INTS, dtype="<i8")
    head[[H_MAGIC, H_D, H_CAP, H_VERSION, H_F32SAFE, H_CREATED]] = [MAGIC, D, cap, version, 1, created]
    with open(path, "wb") as f:
        f.truncate(sections["end"][0])
        f.write(head.tobytes())


# ---------------------------------------------------------------------------------------------------------------
# per-process registry


@dataclass
class Attached:
    matrix: SharedMatrix
    key: tuple[int, str]
    lock: threading.Lock = field(default_factory=threading.Lock)
    norms: OrderedDict = field(default_factory=OrderedDict)  # weight key -> (B_low (cap,) float32, n valid)
    last_reconcile: float = 0.0
    reconciled_version: int = -1

    @property
    def nbytes(self) -> int:
        return self.matrix.mapped_bytes + sum(v[0].nbytes for v in self.norms.values())


@dataclass(frozen=True)
class Answer:
    """One query's neighbours, nearest first: rows of the index, mesh ids, distances, names, labels."""

    mesh_ids: list[int]
    distances: list[float]
    names: list[str]
    labels: list[str | None]


class NeighborIndex:
    """Exact weighted k-NN over shared index files; one instance per process (thread-safe)."""

    MAX_NORMS_PER_MATRIX = 8

    def __init__(self, cache_dir: str | os.PathLike, cache_bytes: int, *, namespace: str = "",
                 reconcile_seconds: float = 60.0, reconcile_rows: int = 20_000, sessions=None):
        self.dir = Path(cache_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.cache_bytes = int(cache_bytes)
        self.namespace = hashlib.sha256(namespace.encode()).hexdigest()[:12]
        self.reconcile_seconds = reconcile_seconds
        self.reconcile_rows = reconcile_rows  # up to this many rows, reconcile after every change (cheap there)
        # with a session factory, reconciliations of large collections run in a background thread (an O(N)
        # aggregate: seconds at 1M rows on a loaded machine, not to be paid by a query)
        self.sessions = sessions
        self._entries: OrderedDict[tuple[int, str], Attached] = OrderedDict()
        self._lock = threading.Lock()
        self.builds = 0  # files this process built (observable in tests and benchmarks)
        self.appended = 0  # rows this process appended to shared files
        self.rebuilds = 0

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
            if self._stale(m, D, version, created):
                m.close()
                fd = self._exclusive(path)
                try:  # another process may already have put a fresh file in place
                    probe = SharedMatrix(path)
                    stale = self._stale(probe, D, version, created)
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
        if entry is not None and self._stale(entry.matrix, D, version, created):
            self._drop((dataset_id, key))
            entry = None
        if entry is None:
            entry = self._open(session, dataset_id, key, D, version, created)
            with self._lock:
                old = self._entries.pop((dataset_id, key), None)
                self._entries[(dataset_id, key)] = entry
            if old is not None:
                old.matrix.close()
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
            entry.matrix.close()

    def _evict(self) -> None:
        with self._lock:
            victims = []
            while len(self._entries) > 1 and self.nbytes_locked() > self.cache_bytes:
                victims.append(self._entries.popitem(last=False)[1])
        for victim in victims:
            log.info("neighbour index of dataset %s %s evicted (cache over %d bytes)", *victim.key, self.cache_bytes)
            victim.matrix.close()

    def nbytes_locked(self) -> int:
        return sum(e.nbytes for e in self._entries.values())

    @property
    def nbytes(self) -> int:
        """Bytes this process holds mapped or cached (matrices' mapped sections + cached norms)."""
        with self._lock:
            return self.nbytes_locked()

    def cached_keys(self) -> list[tuple[int, str]]:
        with self._lock:
            return list(self._entries)

    def close(self) -> None:
        with self._lock:
            entries, self._entries = list(self._entries.values()), OrderedDict()
        for entry in entries:
            entry.matrix.close()

    # ---- norms
    def _norms(self, entry: Attached, wd: np.ndarray, n: int) -> np.ndarray:
        """(1 - kappa) B(x) for rows [0, n): float32, cached per weight vector, extended for appended rows."""
        wkey = wd.tobytes()
        m = entry.matrix
        k = 1.0 - kappa(m.D)
        with entry.lock:
            cached = entry.norms.get(wkey)
            if cached is None:
                cached = [np.zeros(m.cap, dtype=np.float32), 0]
                entry.norms[wkey] = cached
                while len(entry.norms) > self.MAX_NORMS_PER_MATRIX:
                    entry.norms.popitem(last=False)
            entry.norms.move_to_end(wkey)
            if cached[1] < n:
                w32 = (wd * k).astype(np.float32)
                step = 1 << 16
                for s in range(cached[1], n, step):
                    block = m.X32[s:min(n, s + step)]
                    cached[0][s:s + block.shape[0]] = np.square(block) @ w32
                cached[1] = n
            return cached[0]

    # ---- search
    def search(self, session: Session, dataset_id: int, key: str, D: int, Q: np.ndarray, wd: np.ndarray, k: int,
               exclude_mesh_ids: list[int | None] | None = None, state: tuple[int, int] | None = None
               ) -> tuple[list[Answer], int]:
        """The k nearest live rows to every query of ``Q`` (B, D), nearest first, ties by position.

        ``exclude_mesh_ids[j]`` (a stored query's own mesh) is never returned. Returns the answers and the
        number of live shapes compared.
        """
        Q = np.ascontiguousarray(Q, dtype=np.float64)
        wd = np.ascontiguousarray(wd, dtype=np.float64)
        B = Q.shape[0]
        exclude = list(exclude_mesh_ids) if exclude_mesh_ids is not None else [None] * B
        entry = self.attached(session, dataset_id, key, D, state)
        m = entry.matrix
        answers: list[Answer | None] = [None] * B
        pending = list(range(B))
        for _ in range(8):  # each round tombstones what the database no longer has; rarely more than one
            n = m.n
            kk = [min(k + (exclude[j] is not None), n) for j in pending]
            rows, dists = self._rank(entry, n, Q[pending], wd, max(kk) if kk else 0)
            flat = {int(r) for j in range(len(pending)) for r in rows[j]}
            desc = m.desc_ids[sorted(flat)] if flat else np.empty(0, dtype=np.int64)
            live = repo.neighbor_live_rows(session, desc.tolist())
            dead = {r for r in flat if int(m.desc_ids[r]) not in live}
            still = []
            for j, qi in enumerate(pending):
                if any(int(r) in dead for r in rows[j][:kk[j]]):
                    still.append(qi)
                    continue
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
        return answers, m.n_live

    def _rank(self, entry: Attached, n: int, Q: np.ndarray, wd: np.ndarray, kk: int
              ) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Exact top-kk live rows of [0, n) per query: (rows, float64 distances) lists, ranked."""
        m = entry.matrix
        B = Q.shape[0]
        if kk == 0 or n == 0:
            return [np.empty(0, np.int64)] * B, [np.empty(0)] * B
        alive = m.alive[:n]
        has_dead = bool(m.header[H_DEAD])
        A = (np.square(Q) * wd).sum(axis=1)  # (B,) float64
        safe = bool(m.header[H_F32SAFE]) and bool(np.all(np.abs(Q) < FLOAT32_SAFE_ABS))
        if not safe:
            candidates = [np.flatnonzero(alive == 1)] * B
        else:
            candidates = self._candidates(entry, n, Q, wd, A, kk, alive if has_dead else None)
        union = np.unique(np.concatenate(candidates)) if B > 1 else candidates[0]
        X64 = m.read_rows64(union)
        where = {int(r): i for i, r in enumerate(union)} if B > 1 else None
        out_rows, out_d = [], []
        positions = m.positions[:n]
        for j in range(B):
            cand = candidates[j]
            sub = X64 if B == 1 else X64[[where[int(r)] for r in cand]]
            d = exact_distances(Q[j:j + 1], sub, wd)[0] if cand.size else np.empty(0)
            order = np.lexsort((positions[cand], d))[:kk]
            out_rows.append(cand[order]), out_d.append(d[order])
        return out_rows, out_d

    def _candidates(self, entry: Attached, n: int, Q: np.ndarray, wd: np.ndarray, A: np.ndarray, kk: int,
                    alive: np.ndarray | None) -> list[np.ndarray]:
        """Rows whose lower bound a - E is within the k-th upper bound (steps 1-2 of the module docstring)."""
        m = entry.matrix
        kap = kappa(m.D)
        B = Q.shape[0]
        Blow = self._norms(entry, wd, n)[:n]  # (1 - kappa) B(x)
        Qw = (Q * wd).astype(np.float32)  # (B, D)
        X32 = m.X32[:n]
        up_scale = (1 + kap) / (1 - kap)
        # 1. tau0 from a strided sample (all rows when small)
        stride = SAMPLE_STRIDE if n >= SAMPLE_STRIDE * kk * 4 else 1
        srows = np.arange(0, n, stride)
        if alive is not None:
            srows = srows[alive[srows] == 1]
        G = (X32[srows] @ Qw.T).astype(np.float64)  # (s, B)
        up = Blow[srows, None].astype(np.float64) * up_scale + A[None, :] * (1 + kap) - 2.0 * G
        if srows.shape[0] >= kk:
            tau0 = np.partition(up, kk - 1, axis=0)[kk - 1]
        else:
            tau0 = np.full(B, np.inf)
        # 2. one pass: rows with a - E <= tau0 (in float32: threshold rounded up, kappa covers the rest)
        thr = np.nextafter((tau0 - A * (1 - kap)).astype(np.float32), np.float32(np.inf))
        block = max(4096, BLOCK_ELEMENTS // max(B, 1))
        found_r, found_c, found_low = [], [], []
        for s in range(0, n, block):
            e = min(n, s + block)
            low = X32[s:e] @ Qw.T  # (bm, B)
            low *= np.float32(-2.0)
            low += Blow[s:e, None]
            if alive is not None:
                low[alive[s:e] == 0] = np.nan  # never <= any threshold, even an infinite one
            r, c = np.nonzero(low <= thr[None, :])
            found_r.append(r + s), found_c.append(c), found_low.append(low[r, c])
        r = np.concatenate(found_r)
        c = np.concatenate(found_c)
        low = np.concatenate(found_low).astype(np.float64) + A[c] * (1 - kap)  # a - E per candidate
        # tau1: the k-th smallest upper bound among each query's candidates; keep those with a - E <= tau1
        upper = low + 2 * kap * (A[c] + Blow[r].astype(np.float64) / (1 - kap))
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


def _vectors(blobs: list[bytes] | np.ndarray, D: int) -> np.ndarray:
    """(n, D) float64 from a repository chunk (blobs, or already a matrix)."""
    if isinstance(blobs, np.ndarray):
        X = blobs.reshape(blobs.shape[0], -1)
    else:
        X = np.frombuffer(b"".join(blobs), dtype="<f8").reshape(len(blobs), -1)
    if X.shape[1] != D:
        raise NeighborError(f"stored descriptor vectors have {X.shape[1]} values, expected {D}")
    return X

