"""Reconciliation of an index file with the database: what an id watermark cannot see.

At most every ``seconds`` after a change (after every change up to ``rows`` rows), the live rows' (count, sum of
descriptor ids) is compared with the database's; on a mismatch the descriptor ids are diffed: rows gone are
tombstoned, rows the watermark missed (a transaction that committed a lower id after a higher one) mark the file
dirty, so the next query rebuilds it.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
from sqlalchemy.orm import Session

from service.neighbors.cache import Attached
from service.neighbors.matrix_file import H_DIRTY, H_MAX_DESC
from service.storage import repository as repo

log = logging.getLogger("service.neighbors")


class Reconciler:
    """When and where to reconcile: in the query's thread for small files, in a background thread (with a session
    factory ``sessions``) for large ones (an O(N) aggregate: seconds at 1M rows, not to be paid by a query)."""

    def __init__(self, seconds: float, rows: int, sessions=None):
        self.seconds = seconds
        self.rows = rows  # up to this many rows, reconcile after every change (cheap there)
        self.sessions = sessions

    def later(self, session: Session, entry: Attached, dataset_id: int, key: str, version: int) -> None:
        """At most every ``seconds`` after a change: compare (count, id sum) of the live rows with the
        database; on a mismatch, diff the descriptor ids: rows gone are tombstoned, rows the watermark could not
        see (a transaction that committed a lower id after a higher one) mark the file dirty, so the next query
        rebuilds it. O(N) in the database, but only after changes and at most once per period."""
        now = time.monotonic()
        if entry.reconciled_version == version:
            return
        large = entry.matrix.n > self.rows
        if large and now - entry.last_reconcile < self.seconds:
            return
        entry.last_reconcile = now
        if large and self.sessions is not None:  # at most one per period: last_reconcile is already set
            threading.Thread(target=self._in_background, args=(entry, dataset_id, key, version),
                             name="neighbors-reconcile", daemon=True).start()
            return
        reconcile(session, entry, dataset_id, key, version)

    def _in_background(self, entry: Attached, dataset_id: int, key: str, version: int) -> None:
        try:
            with self.sessions() as session:
                reconcile(session, entry, dataset_id, key, version)
        except Exception:  # noqa: BLE001 - a failed check is retried after the next period; answers stay exact
            log.exception("neighbour index reconciliation of dataset %s %s failed", dataset_id, key)


def reconcile(session: Session, entry: Attached, dataset_id: int, key: str, version: int) -> None:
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
