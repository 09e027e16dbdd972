"""The reconciler: the database says what must run; work that nobody runs and no message will bring is sent again.

One look (:func:`reconcile_once`, also ``scalescope recover``) re-sends, with a fresh ``enqueued_at``:

- a ``computing`` mesh or ``running`` analysis whose lease expired (its worker stopped renewing it: it died, or
  lost the database for a whole lease), or whose holder ran on this host and is gone together with its worker's
  main process (a whole worker SIGKILLed and started again: no need to wait for the lease);
- one without any lease (claimed by code older than the leases, or by the embedded pool) untouched for longer than
  the broker's visibility timeout, the rule ``scalescope compute`` has always applied;
- a ``queued`` one whose message was sent more than ``SCALESCOPE_LEASE_SECONDS`` ago and is in no broker queue
  and not held unacknowledged by any worker (Redis restarted without its data; a message lost in kombu's window
  between BRPOP and its unacked record, kombu#305). Only Redis brokers can be inspected; with another broker only
  the leases are reconciled. Rows never sent (``enqueued_at`` NULL: ``scalescope ingest`` without ``compute``)
  are left alone.

A re-sent job that turns out to be still running elsewhere costs nothing: its claim finds the live lease and backs
off (workers/leases.py). A whole worker that dies thus costs at most one lease plus one reconcile interval before
its work is sent again (at once when it is started again on the same host).

Where it runs: a thread in the main process of every Celery worker (started on ``worker_ready``), every
``SCALESCOPE_RECONCILE_SECONDS``. One look at a time per database: each look holds PostgreSQL's transaction-level
advisory lock, and the others skip that round. A deployment of API and workers only therefore recovers by itself;
a beat service is not needed.
"""

from __future__ import annotations

import base64
import json
import logging
import threading
from dataclasses import dataclass, field
from datetime import datetime, timedelta

from service.config import Settings
from service.storage import leases as sql
from service.storage.db import session_scope
from workers.broker import queue_names, visibility_timeout
from workers.leases import holder_dead

log = logging.getLogger(__name__)
KINDS = ("mesh", "analysis")
TASKS = {"mesh": "scalescope.compute_mesh", "analysis": "scalescope.run_analysis"}
_PRIORITY_SEP, _PRIORITY_STEPS = "\x06\x16", (3, 6, 9)  # kombu's Redis priority sub-queues: name + sep + step
_SCAN_CHUNK = 1000


@dataclass
class Report:
    """What one look found and re-sent: ``resent[kind] = [(id, reason), ...]``."""

    resent: dict[str, list[tuple[int, str]]] = field(default_factory=lambda: {k: [] for k in KINDS})
    skipped: bool = False  # another reconciler held the lock
    broker_inspected: bool = False  # queued work was compared with the broker's messages
    publish_errors: int = 0

    @property
    def total(self) -> int:
        return sum(len(v) for v in self.resent.values())

    def lines(self) -> list[str]:
        return [f"{kind} {row_id}: {reason}" for kind in KINDS for row_id, reason in self.resent[kind]]


def reconcile_once(settings: Settings, *, app=None, dry_run: bool = False) -> Report:
    """One look (see the module doc); publishes through ``app`` (the Celery app, ``workers.celery_app.app`` or a
    producer of its own; only a dry run, which publishes nothing, goes without)."""
    if app is None and not dry_run:
        raise TypeError("reconcile_once: app (the Celery app to publish through) is required unless dry_run")
    report = Report()
    with session_scope(settings) as session:
        if not sql.try_reconcile_lock(session):
            report.skipped = True
            return report
        now = sql.database_now(session)
        untouched_before = now - timedelta(seconds=visibility_timeout(settings))
        for kind in KINDS:
            report.resent[kind] += _abandoned(session, kind, now, untouched_before, dry_run)
        sent_before = now - timedelta(seconds=settings.lease_seconds)
        candidates = {kind: sql.lost_candidates(session, kind, sent_before) for kind in KINDS}
        if any(candidates.values()):
            present = broker_messages(settings, session)
            report.broker_inspected = present is not None
            for kind in KINDS:
                lost = [i for i in candidates[kind] if present is not None and i not in present[kind]]
                if lost and not dry_run:
                    lost = sql.requeue_lost(session, kind, lost, now=now, sent_before=sent_before)
                report.resent[kind] += [(i, "queued, its message is in no broker queue") for i in lost]
    if not dry_run:
        report.publish_errors = _publish(settings, report, app)
    return report


def _abandoned(session, kind: str, now: datetime, untouched_before: datetime, dry_run: bool) -> list[tuple[int, str]]:
    reasons, rows = {}, sql.active_rows(session, kind)
    for row in rows:
        if row.lease_expires_at is not None and row.lease_expires_at < now:
            reasons[row.id] = f"lease of {row.worker} expired at {row.lease_expires_at:%H:%M:%S}"
        elif row.lease_expires_at is not None and holder_dead(row.worker, with_parent=True):
            reasons[row.id] = f"its worker {row.worker} is gone"
        elif row.lease_expires_at is None and row.touched_at is not None and row.touched_at < untouched_before:
            reasons[row.id] = "no lease and untouched for longer than the visibility timeout"
    if not reasons or dry_run:
        return sorted(reasons.items())
    dead = sorted({r.worker for r in rows if r.id in reasons and r.worker and holder_dead(r.worker, with_parent=True)})
    ids = sql.requeue_active(session, kind, sorted(reasons), now=now, untouched_before=untouched_before,
                             dead_holders=dead)
    return [(i, reasons[i]) for i in ids]


def _publish(settings: Settings, report: Report, app) -> int:
    queues = queue_names(settings.celery_queue)
    errors = 0
    for kind in KINDS:
        for row_id, _ in report.resent[kind]:
            kwargs = {"hks_c": "4pi2", "K": None, "T": None} if kind == "mesh" else {}
            try:
                app.send_task(TASKS[kind], args=(row_id,), kwargs=kwargs, queue=queues[kind])
            except Exception:  # noqa: BLE001 - the row is queued with a fresh enqueued_at: a later look sends it
                errors += 1
                log.warning("reconciler: sending %s %s failed (sent again by a later look)", kind, row_id,
                            exc_info=True)
    return errors


# ------------------------------------------------------------------------------------------------ the broker


def broker_messages(settings: Settings, session=None) -> dict[str, set[int]] | None:
    """``{kind: ids}`` of the mesh and analysis messages the broker holds (queued, or delivered and not yet
    acknowledged), None when the broker cannot be inspected (not Redis, or unreachable).

    When the broker holds at least as many messages as there is queued work (the usual case of a long queue) the
    scan is skipped and every candidate counts as present: a message lost inside a long queue is then found once
    the queue has drained below the queued work. Otherwise every message is read (1,000 per round trip)."""
    url = settings.broker_url or ""
    if not url.startswith(("redis://", "rediss://", "unix://")):
        return None
    import redis

    names = queue_names(settings.celery_queue)
    keys = {kind: [names[kind]] + [f"{names[kind]}{_PRIORITY_SEP}{p}" for p in _PRIORITY_STEPS] for kind in KINDS}
    try:
        client = redis.Redis.from_url(url, socket_timeout=10, socket_connect_timeout=5)
        held = sum(client.llen(k) for ks in keys.values() for k in ks) + client.hlen("unacked")
        if session is not None and held >= sum(sql.queued_count(session, kind) for kind in KINDS):
            return _everything()
        found: dict[str, set[int]] = {kind: set() for kind in KINDS}
        for key in (k for ks in keys.values() for k in ks):  # the queues first, then what workers hold
            for start in range(0, client.llen(key), _SCAN_CHUNK):
                for raw in client.lrange(key, start, start + _SCAN_CHUNK - 1):
                    _note(found, raw)
        for _, raw in client.hscan_iter("unacked", count=_SCAN_CHUNK):
            _note(found, raw, unacked=True)
        return found
    except redis.RedisError:
        log.warning("reconciler: the broker at %s cannot be inspected", url.split("@")[-1], exc_info=True)
        return None


class _Everything(set):
    def __contains__(self, item) -> bool:  # every candidate counts as present
        return True


def _everything() -> dict[str, set[int]]:
    return {kind: _Everything() for kind in KINDS}


def _note(found: dict[str, set[int]], raw: bytes, *, unacked: bool = False) -> None:
    """Add the (kind, first argument) of one kombu message (Celery protocol 2) to ``found``; others are ignored."""
    try:
        message = json.loads(raw)
        if unacked:  # kombu's unacked hash holds [message, exchange, routing key]
            message = message[0]
        task = message["headers"]["task"]
        kind = next((k for k, name in TASKS.items() if name == task), None)
        if kind is None:
            return
        body = message["body"]
        if message.get("properties", {}).get("body_encoding") == "base64":
            body = base64.b64decode(body)
        args = json.loads(body)[0]
        found[kind].add(int(args[0]))
    except (ValueError, KeyError, IndexError, TypeError):
        return


# ------------------------------------------------------------------------------------------------ the thread


class Reconciler:
    """:func:`reconcile_once` every ``settings.reconcile_seconds`` in a daemon thread (the first look at once)."""

    def __init__(self, settings: Settings, app):
        self.settings, self.app = settings, app
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True, name="scalescope-reconciler")
        self.looks = 0

    def start(self) -> Reconciler:
        self.thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()

    def _loop(self) -> None:
        delay = 1.0  # the first look right after start: a restarted worker re-sends its predecessor's work at once
        while not self._stop.wait(delay):
            delay = float(self.settings.reconcile_seconds)
            try:
                report = reconcile_once(self.settings, app=self.app)
            except Exception:  # noqa: BLE001 - e.g. the database restarting: the next look tries again
                log.warning("reconciler: this look failed", exc_info=True)
                continue
            self.looks += 1
            if report.total:
                log.warning("reconciler re-sent %d job(s): %s", report.total, "; ".join(report.lines()))
