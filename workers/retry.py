"""What a job leaves to its caller instead of recording it as its outcome, and how the tasks retry it.

A job records its own failures on its row (a bad mesh: ``failed`` with its reason). Two kinds of error are not the
job's outcome and leave the row as it is:

- :data:`TRANSIENT_ERRORS`: the database or the broker is unreachable. The Celery tasks retry them with backoff
  (:data:`MESH_RETRY_OPTIONS` for the mesh task, :func:`retry_delay` for the analysis and block tasks);
- :class:`AnalysisBusy`: a live caller elsewhere runs the analysis (a duplicate delivery): that run owns the row.

Shared by the jobs (workers/jobs), the Celery tasks (workers/tasks.py, workers/blocks.py) and the dispatcher, so
it imports no Celery.
"""

from __future__ import annotations

from sqlalchemy.exc import OperationalError

TRANSIENT_ERRORS: tuple[type[BaseException], ...] = (OperationalError,)
try:  # the broker's own connection errors (kombu is a Celery dependency)
    from kombu.exceptions import OperationalError as BrokerOperationalError

    TRANSIENT_ERRORS += (BrokerOperationalError,)
except ImportError:  # pragma: no cover
    pass

MAX_RETRIES = 5  # the analysis and block tasks' hand-written retries (self.retry with retry_delay)

# Celery's own retry of the mesh task on TRANSIENT_ERRORS: exponential backoff from 2 s, at most 60 s, full jitter
# (a uniformly random delay up to the backoff: many workers hit by one database restart do not all come back at
# once); 8 retries span up to ~4 minutes of outage (2+4+8+16+32+60+60+60 s before jitter).
MESH_RETRY_OPTIONS = {"autoretry_for": TRANSIENT_ERRORS, "retry_backoff": 2, "retry_backoff_max": 60,
                      "retry_jitter": True, "max_retries": 8}


class AnalysisBusy(Exception):
    """The analysis is being run by a live caller elsewhere (a duplicate delivery of its task)."""


def retry_delay(retries: int) -> int:
    """Seconds before the next hand-written retry after ``retries`` earlier ones: 2, 4, 8, 16, 32, then 60."""
    return min(60, 2 ** (retries + 1))
