"""What one process holds mapped: its attached index files (a byte-bounded LRU) and their projection files.

An :class:`Attached` entry is one mapped index file with up to MAX_PROJECTIONS_PER_MATRIX mapped projection files
(an LRU per entry); :class:`EntryCache` keeps the entries of a process, least recently used evicted first once
their mapped bytes exceed the cache's bound (the entry in use is never evicted).
"""

from __future__ import annotations

import hashlib
import logging
import os
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from service.neighbors.locks import exclusive, release
from service.neighbors.matrix_file import SharedMatrix
from service.neighbors.projection import P_N, PROJ_MAGIC, Projection, create_projection

log = logging.getLogger("service.neighbors")

MAX_PROJECTIONS_PER_MATRIX = 4  # mapped per process
MAX_PROJECTION_FILES = 6  # kept on disk per index file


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


class EntryCache:
    """The attached entries of one process by (dataset id, descriptor key), bounded in mapped bytes (thread-safe)."""

    def __init__(self, cache_bytes: int):
        self.cache_bytes = int(cache_bytes)
        self._entries: OrderedDict[tuple[int, str], Attached] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: tuple[int, str]) -> Attached | None:
        """The entry of ``key``, now the most recently used, or None."""
        with self._lock:
            entry = self._entries.get(key)
            if entry is not None:
                self._entries.move_to_end(key)
        return entry

    def put(self, key: tuple[int, str], entry: Attached) -> None:
        """Hold ``entry`` for ``key`` (the most recently used); an entry it replaces is closed."""
        with self._lock:
            old = self._entries.pop(key, None)
            self._entries[key] = entry
        if old is not None:
            old.close()

    def drop(self, key: tuple[int, str]) -> None:
        with self._lock:
            entry = self._entries.pop(key, None)
        if entry is not None:
            entry.close()

    def evict(self) -> None:
        """Close the least recently used entries while the mapped bytes exceed the bound (the last one stays)."""
        with self._lock:
            victims = []
            while len(self._entries) > 1 and self._nbytes_locked() > self.cache_bytes:
                victims.append(self._entries.popitem(last=False)[1])
        for victim in victims:
            log.info("neighbour index of dataset %s %s evicted (cache over %d bytes)", *victim.key, self.cache_bytes)
            victim.close()

    def _nbytes_locked(self) -> int:
        return sum(e.nbytes for e in self._entries.values())

    @property
    def nbytes(self) -> int:
        with self._lock:
            return self._nbytes_locked()

    def keys(self) -> list[tuple[int, str]]:
        with self._lock:
            return list(self._entries)

    def close(self) -> None:
        """Close every entry (an in-flight query keeps its views: see :meth:`SharedMatrix.close`)."""
        with self._lock:
            entries, self._entries = list(self._entries.values()), OrderedDict()
        for entry in entries:
            entry.close()


def projection_of(entry: Attached, wd: np.ndarray, n: int) -> Projection:
    """The shared projection file of (this index file, wd), built or extended to cover rows [0, n)."""
    wkey = wd.tobytes()
    m = entry.matrix
    with entry.lock:
        p = entry.projections.get(wkey)
        if p is not None:
            entry.projections.move_to_end(wkey)
    if p is None:
        inode = os.fstat(m.fd).st_ino  # a rebuilt index file is another inode: its projections are new
        # the format in the name: a file of another format (PROJ_MAGIC) is another weight key's, never opened
        digest = hashlib.sha256(wkey + PROJ_MAGIC.to_bytes(8, "little")).hexdigest()[:16]
        path = m.path.with_name(f"{m.path.name}.{inode}.{digest}.proj")
        if not path.exists():
            fd = exclusive(path)
            try:
                if not path.exists():
                    prune_projections(m.path, inode)
                    create_projection(path, m, wd, n)
            finally:
                release(fd)
        p = Projection(path)
        with entry.lock:
            old = entry.projections.pop(wkey, None)
            entry.projections[wkey] = p
            victims = [old] if old is not None else []
            while len(entry.projections) > MAX_PROJECTIONS_PER_MATRIX:
                victims.append(entry.projections.popitem(last=False)[1])
        for victim in victims:
            victim.close()
    if p.n < n:  # rows appended since: project them (cost proportional to the new rows)
        fd = exclusive(p.path)
        try:
            if p.n < n:
                start = p.n
                p.write(m.X32[start:n], start)
                p.header[P_N] = n
        finally:
            release(fd)
    return p

def prune_projections(index_path: Path, inode: int) -> None:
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
    for _, f in sorted(files)[:max(0, len(files) + 1 - MAX_PROJECTION_FILES)]:
        f.unlink(missing_ok=True)

