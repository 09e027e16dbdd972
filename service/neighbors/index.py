"""The per-process neighbour index: shared files attached, built, kept fresh and reconciled, then searched.

:class:`NeighborIndex` attaches (or builds, under the file's lock) the index file of a (dataset, descriptor key),
appends what the database added since, schedules reconciliations (:mod:`service.neighbors.reconcile`), holds the
attached files in a byte-bounded LRU (:mod:`service.neighbors.cache`) and answers with the ranking passes
(:mod:`service.neighbors.passes`), re-ranking when an answer holds a row the database no longer has.
"""

from __future__ import annotations

import hashlib
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from sqlalchemy.orm import Session

from service.errors import DistanceRangeError
from service.neighbors.bounds import normalised_weights
from service.neighbors.build import append_rows, build_file
from service.neighbors.cache import Attached, EntryCache
from service.neighbors.heap import trim_heap
from service.neighbors.locks import exclusive, release
from service.neighbors.matrix_file import (
    H_CREATED,
    H_DEAD,
    H_DIRTY,
    H_MAX_DESC,
    H_SUPERSEDED,
    H_VERSION,
    NeighborError,
    SharedMatrix,
)
from service.neighbors.passes import RankingPasses
from service.neighbors.reconcile import Reconciler
from service.storage import repository as repo

log = logging.getLogger("service.neighbors")


@dataclass(frozen=True)
class Answer:
    """One query's neighbours, nearest first: rows of the index, mesh ids, distances, names, labels."""

    mesh_ids: list[int]
    distances: list[float]
    names: list[str]
    labels: list[str | None]


class NeighborIndex(RankingPasses):
    """Exact weighted k-NN over shared index files; one instance per process (thread-safe)."""

    def __init__(self, cache_dir: str | os.PathLike, cache_bytes: int, *, namespace: str = "",
                 reconcile_seconds: float = 60.0, reconcile_rows: int = 20_000, sessions=None,
                 projection_min_rows: int = 20_000, batch_threads: int = 1):
        super().__init__(projection_min_rows=projection_min_rows, batch_threads=batch_threads)
        self.dir = Path(cache_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self._cache = EntryCache(cache_bytes)
        self.namespace = hashlib.sha256(namespace.encode()).hexdigest()[:12]
        # with a session factory, reconciliations of large collections run in a background thread (an O(N)
        # aggregate: seconds at 1M rows on a loaded machine, not to be paid by a query)
        self.reconciler = Reconciler(reconcile_seconds, reconcile_rows, sessions)
        self.builds = 0  # files this process built (observable in tests and benchmarks)
        self.appended = 0  # rows this process appended to shared files
        self.rebuilds = 0

    @property
    def cache_bytes(self) -> int:
        return self._cache.cache_bytes

    # ---- files and locks
    def path_of(self, dataset_id: int, key: str) -> Path:
        tag = hashlib.sha256(key.encode()).hexdigest()[:16]
        return self.dir / f"{self.namespace}-d{dataset_id}-{tag}.idx"

    def _build(self, session: Session, dataset_id: int, key: str, D: int, path: Path) -> None:
        """Write a complete index file next to ``path`` and rename it into place (the caller holds the lock)."""
        build_file(session, dataset_id, key, D, path)
        self.builds += 1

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
                fd = exclusive(path)
                try:
                    if not path.exists():
                        self._build(session, dataset_id, key, D, path)
                finally:
                    release(fd)
            try:
                m = SharedMatrix(path)
            except FileNotFoundError:  # replaced between exists() and open(): look again
                continue
            stale, version, created = self._stale_now(session, m, dataset_id, D, version, created)
            if stale:
                m.close()
                fd = exclusive(path)
                try:  # another process may already have put a fresh file in place
                    probe = SharedMatrix(path)
                    stale, version, created = self._stale_now(session, probe, dataset_id, D, version, created)
                    probe.close()
                    if stale:
                        self._build(session, dataset_id, key, D, path)
                finally:
                    release(fd)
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
        entry = self._cache.get((dataset_id, key))
        if entry is not None:
            stale, version, created = self._stale_now(session, entry.matrix, dataset_id, D, version, created)
            if stale:
                self._drop((dataset_id, key))
                entry = None
        if entry is None:
            entry = self._open(session, dataset_id, key, D, version, created)
            self._cache.put((dataset_id, key), entry)
        if entry.matrix.version < version or entry.matrix.header[H_DIRTY]:
            entry = self._sync(session, entry, dataset_id, key, D, version)
        self.reconciler.later(session, entry, dataset_id, key, version)
        self._cache.evict()
        return entry

    def _sync(self, session: Session, entry: Attached, dataset_id: int, key: str, D: int, version: int) -> Attached:
        path = self.path_of(dataset_id, key)
        fd = exclusive(path)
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
                    self.appended += append_rows(m, new, D)
                    m.header[H_VERSION] = max(m.version, version)
        finally:
            release(fd)
        if rebuilt:
            self._drop((dataset_id, key))
            return self.attached(session, dataset_id, key, D)
        return entry

    # ---- byte-bounded LRU
    def _drop(self, key: tuple[int, str]) -> None:
        self._cache.drop(key)

    @property
    def nbytes(self) -> int:
        """Bytes this process holds mapped (matrices' mapped sections + projection files)."""
        return self._cache.nbytes

    def cached_keys(self) -> list[tuple[int, str]]:
        return self._cache.keys()

    def close(self) -> None:
        self._close_pool()
        self._cache.close()

    # ---- search
    def search(self, session: Session, dataset_id: int, key: str, D: int, Q: np.ndarray, wd: np.ndarray, k: int,
               exclude_mesh_ids: list[int | None] | None = None, state: tuple[int, int] | None = None,
               reuse: bool = False) -> tuple[list[Answer], int]:
        """The k nearest live rows to every query of ``Q`` (B, D), nearest first, ties by position.

        ``exclude_mesh_ids[j]`` (a stored query's own mesh) is never returned; ``reuse``: the weight vector is
        one that will be asked again (see :meth:`RankingPasses._rank`). Returns the answers and the number of live
        shapes compared.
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
                answers[qi] = _answer(m, live, rows[j][:kk[j]], dists[j][:kk[j]], exclude[qi], k)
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


def _answer(m: SharedMatrix, live: dict, rows: np.ndarray, dists: np.ndarray, exclude: int | None, k: int) -> Answer:
    """One query's answer from its ranked ``rows`` and ``dists`` (all live): the query's own mesh ``exclude``
    left out, at most k; refused when a distance is beyond float64's range."""
    if not np.all(np.isfinite(dists)):
        raise DistanceRangeError(
            "the distances of this query exceed the float64 range (~1.8e308; the ranking is defined, "
            "its distances are not): scale the descriptor values or the weights down")
    ids, ds, names, labels = [], [], [], []
    for r, d in zip(rows, dists, strict=False):
        mesh_id, name, label = live[int(m.desc_ids[r])]
        if mesh_id == exclude:
            continue
        ids.append(mesh_id), ds.append(float(d)), names.append(name), labels.append(label)
    return Answer(ids[:k], ds[:k], names[:k], labels[:k])
