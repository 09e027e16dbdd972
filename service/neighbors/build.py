"""Writing an index file from the database: a complete build (into a temporary file, renamed into place) and the
append of the rows added since (a replaced descriptor's older row tombstoned). The caller holds the file's lock."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
from sqlalchemy.orm import Session

from service.neighbors.bounds import FLOAT32_SAFE_ABS
from service.neighbors.matrix_file import (
    H_F32SAFE,
    H_MAX_DESC,
    H_MAX_MESH,
    H_N,
    NeighborError,
    SharedMatrix,
    create_file,
    vectors,
)
from service.storage import repository as repo

log = logging.getLogger("service.neighbors")


class _Overflow(Exception):
    """A build found more rows than its capacity (rows committed between the count and the scan)."""


def build_file(session: Session, dataset_id: int, key: str, D: int, path: Path) -> None:
    """Write a complete index file next to ``path`` and rename it into place (the caller holds the lock)."""
    for _ in range(3):
        try:
            return _build_once(session, dataset_id, key, D, path)
        except _Overflow:
            continue
    raise NeighborError(f"dataset {dataset_id} kept growing while its neighbour index was built")


def _build_once(session: Session, dataset_id: int, key: str, D: int, path: Path) -> None:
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
            X = vectors(blobs, D)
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
    log.info("neighbour index built: dataset %s %s, %d rows (capacity %d) -> %s", dataset_id, key, n, cap, path)


def append_rows(m: SharedMatrix, chunks: list, D: int) -> int:
    """Append the repository's row chunks to ``m`` (n published last); returns the number of rows appended."""
    appended = 0
    for desc_ids, mesh_ids, positions, blobs in chunks:
        X = vectors(blobs, D)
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
        appended += len(blobs)
    return appended
