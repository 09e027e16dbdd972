"""Who holds a job, whether that process still lives, and the heartbeat that keeps a lease while a job runs.

A holder is named ``host|pid-namespace|parent-pid.start|pid.start`` (start: the process' start time in clock ticks
since boot, from ``/proc/<pid>/stat``). The start times make the name unique even when a restarted container
reuses process ids, and they let a worker decide for certain that a holder on ITS OWN host and in its own PID
namespace is gone (:func:`holder_dead`): a delivery that finds such a holder's lease takes the job at once instead
of waiting for the lease to expire, and the reconciler re-sends the work of a whole worker that died (the holder
and its parent, the worker's main process, both gone) at its next look. A holder anywhere else is judged by its
lease alone.

:func:`renewing` is the heartbeat: a daemon thread renews the lease every third of ``SCALESCOPE_LEASE_SECONDS``
while the job computes (a long solve or analysis never loses its lease), and stops with the job.
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Iterator
from contextlib import contextmanager

from service.config import Settings
from service.storage import leases as sql
from service.storage.db import session_scope

log = logging.getLogger(__name__)


def _start_ticks(pid: int) -> str | None:
    """Field 22 of ``/proc/<pid>/stat`` (start time since boot), None when the process does not exist."""
    try:
        with open(f"/proc/{pid}/stat") as handle:
            raw = handle.read()
    except (FileNotFoundError, ProcessLookupError, PermissionError, NotADirectoryError):
        return None
    return raw[raw.rfind(")") + 2:].split()[19]  # fields after the command name start at field 3


def _pid_namespace() -> str:
    try:
        return os.readlink("/proc/self/ns/pid").removeprefix("pid:").strip("[]")
    except OSError:
        return "-"


def identity() -> str:
    """This process' holder name (computed per call: a forked pool process has its own)."""
    pid, ppid = os.getpid(), os.getppid()
    return (f"{os.uname().nodename}|{_pid_namespace()}|{ppid}.{_start_ticks(ppid) or '-'}"
            f"|{pid}.{_start_ticks(pid) or '-'}")[:128]


def _parse(holder: str) -> tuple[str, str, tuple[int, str], tuple[int, str]] | None:
    try:
        host, namespace, parent, own = holder.split("|")
        (ppid, pstart), (pid, start) = parent.split("."), own.split(".")
        return host, namespace, (int(ppid), pstart), (int(pid), start)
    except (AttributeError, ValueError):
        return None


def _gone(pid: int, start: str) -> bool:
    now = _start_ticks(pid)
    return now is None or (start != "-" and now != start)


def holder_dead(holder: str | None, *, with_parent: bool = False) -> bool:
    """True only when ``holder`` ran on this host in this PID namespace and its process is gone (with
    ``with_parent``: its parent too, i.e. the whole worker died, not just one pool process whose main process
    re-queues its task itself). Unknown, foreign or unparsable holders: False (their lease decides)."""
    parsed = _parse(holder) if holder else None
    if parsed is None:
        return False
    host, namespace, parent, own = parsed
    if host != os.uname().nodename or namespace != _pid_namespace() or namespace == "-":
        return False
    return _gone(*own) and (not with_parent or _gone(*parent))


def claim(session, kind: str, row_id: int, holder: str, settings: Settings) -> bool:
    """Take ``row_id`` for ``holder`` in the caller's transaction (service/storage/leases.py ``take``); a lease of a
    process on this host that is gone is taken over at once. False: a live worker holds it (back off)."""
    seconds = settings.lease_seconds
    if sql.take(session, kind, row_id, holder, seconds):
        return True
    _, current = sql.holder_of(session, kind, row_id)
    if current and holder_dead(current):
        return sql.take(session, kind, row_id, holder, seconds, dead_holder=current)
    return False


def release(settings: Settings, kind: str, row_id: int, holder: str, *, requeue: bool = False) -> None:
    """Drop the lease (best effort: with the database unreachable the lease simply expires)."""
    try:
        with session_scope(settings) as session:
            sql.release(session, kind, [row_id], holder, requeue=requeue)
    except Exception:  # noqa: BLE001 - the lease expires by itself; the reconciler then re-sends the work
        log.warning("could not release the lease of %s %s (it expires by itself)", kind, row_id, exc_info=True)


@contextmanager
def renewing(settings: Settings, kind: str, row_id: int, holder: str | None) -> Iterator[None]:
    """Renew ``holder``'s lease every ``lease_seconds / 3`` while the body runs (no-op with ``holder`` None)."""
    if holder is None:
        yield
        return
    stop = threading.Event()
    thread = threading.Thread(target=_renew_loop, args=(settings, kind, row_id, holder, stop), daemon=True,
                              name=f"lease-{kind}-{row_id}")
    thread.start()
    try:
        yield
    finally:
        stop.set()


def _renew_loop(settings: Settings, kind: str, row_id: int, holder: str, stop: threading.Event) -> None:
    lost = False
    while not stop.wait(settings.lease_seconds / 3.0):
        try:
            with session_scope(settings) as session:
                held = sql.renew(session, kind, row_id, holder, settings.lease_seconds)
        except Exception:  # noqa: BLE001 - a missed renewal only shortens the lease; two in a row lose it
            log.warning("renewing the lease of %s %s failed", kind, row_id, exc_info=True)
            continue
        if not held and not lost:
            # the lease expired (e.g. the database was unreachable for a whole lease) and another worker took
            # the job: this run goes on, its writes are idempotent, and the other run's rows are the same
            log.warning("%s %s: lease lost to another worker", kind, row_id)
            lost = True
