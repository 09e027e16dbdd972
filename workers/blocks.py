"""The analysis engine's query blocks on Celery workers: one ``group`` of block tasks per round, results in the DB.

The suite (:mod:`service.analysis.suite`) hands each round's tasks to a runner; :class:`CeleryRunner` is the
distributed one (:class:`service.analysis.engine.LocalRunner` the in-process / embedded-pool one; both run
:func:`service.analysis.engine.compute_block`, so there is one code path):

- the round's input (the descriptor matrices, scale maps and codes: one npz) is written ONCE per analysis run
  into ``analysis_blocks`` (round 0); a worker process reads it once per run and keeps it while the run lasts;
- the round is a Celery ``group`` of ``scalescope.analysis_block`` tasks (task spec in the message: rows and
  variants, a few kB), ``acks_late`` and ``task_reject_on_worker_lost`` (celery_app): a worker SIGKILLed in the
  middle of a block loses that block only, and the broker redelivers it;
- each block writes its result (npz) into ``analysis_blocks`` under the unique key (run, round, block): a block
  delivered twice is stored once (``INSERT ... ON CONFLICT DO NOTHING``), and the reduce reads exactly one row per
  block. No claim, no lock: a duplicate only costs its own compute.
- a block failing for a real error stores the error instead; the caller fails the analysis at once with it.
  Transient errors (database or broker unreachable) are retried by Celery (``self.retry``, backoff).
- the caller (the analysis task, itself on a worker) polls the round's rows, writes progress (stage, fraction)
  to the analysis row, and meanwhile computes blocks itself from the END of the round (workers take them from
  the front), so it never idles and never waits on a pool it occupies; where both meet, at most one block per
  process is computed twice and counted once.
- a caller that does not help re-sends the missing blocks when no block of the round was stored for
  :func:`resend_after` seconds (twice the visibility timeout): kombu's Redis transport pops a message (BRPOP)
  before it records it as unacknowledged, so a worker SIGKILLed between the two loses the message for good
  (kombu issue #305), and redelivery alone would then wait forever. A re-sent block that was only slow is
  stored once all the same.

Why the database and not a Celery result backend: the analysis' status and progress already live there (the API
and CLI read them), block results are large binary arrays (MBs: a backend would base64 them through JSON), they
survive a broker restart, and no deployment needs a result backend configured (the project has none by default).

Scaling out: workers on other machines need the broker URL and the database URL; memory per worker process is
the input matrices plus O(block x N) (engine.CHUNK_BYTES + STACK_BYTES), see README.
"""

from __future__ import annotations

import logging
import os
import threading
import time
import uuid
from collections.abc import Callable, Mapping, Sequence
from datetime import timedelta
from typing import Any

from celery import group

from service.analysis.engine import LocalRunner, Problem, compute_block, decode_block, encode_block
from service.config import Settings, get_settings
from service.errors import AnalysisError
from service.storage import repository
from service.storage.db import session_scope
from service.storage.models import utcnow
from workers.broker import visibility_timeout
from workers.celery_app import app
from workers.retry import MAX_RETRIES, TRANSIENT_ERRORS, AnalysisBusy, retry_delay

log = logging.getLogger(__name__)
POLL_SECONDS = 0.25
_INPUT_ROUND = 0
HEARTBEAT_SECONDS = 5.0
LEASE_SECONDS = 30.0  # an input row beaten within this is a live caller: a second delivery of the analysis waits


def _who() -> str:
    return f"{os.uname().nodename}:{os.getpid()}"


def store_block(settings: Settings, analysis_id: int | None, run: str, round_: int, block: int, *,
                payload: bytes | None = None, error: str | None = None) -> bool:
    """Insert one block row unless (run, round, block) exists already; True when this call stored it."""
    values = {"analysis_id": analysis_id, "run": run, "round": round_, "block": block, "payload": payload,
              "error": error, "worker": _who(), "heartbeat": utcnow() if round_ == _INPUT_ROUND else None}
    with session_scope(settings) as session:
        return repository.insert_block(session, values)


def _round_state(settings: Settings, run: str, round_: int) -> tuple[set[int], list[tuple[int, str]]]:
    with session_scope(settings) as session:
        rows = repository.block_errors(session, run, round_)
    return {b for b, _ in rows}, [(b, e) for b, e in rows if e is not None]


def _load_round(settings: Settings, run: str, round_: int) -> dict[int, bytes]:
    with session_scope(settings) as session:
        return repository.block_payloads(session, run, round_)


def _iter_round(settings: Settings, run: str, round_: int, n: int):
    for b in range(n):
        with session_scope(settings) as session:
            data = repository.block_payload(session, run, round_, b)
        yield decode_block(data)


def live_caller(settings: Settings, analysis_id: int) -> bool:
    """True when a caller of this analysis beat its heartbeat within LEASE_SECONDS (it is alive elsewhere).

    Why: Redis redelivers an unacknowledged message when ANY consumer of the database sweeps it past its own
    visibility timeout (a deployment sharing the Redis database with a shorter one does), so the analysis task may
    be delivered twice while its first run is alive; the second must not delete the first's blocks."""
    with session_scope(settings) as session:
        last = repository.last_block_heartbeat(session, analysis_id, _INPUT_ROUND)
    return last is not None and utcnow() - last < timedelta(seconds=LEASE_SECONDS)


def _beat(settings: Settings, run: str) -> None:
    with session_scope(settings) as session:
        repository.beat_blocks(session, run, _INPUT_ROUND)


def delete_run(settings: Settings, run: str) -> None:
    """Drop every row of one run (scratch: reduced into the results)."""
    with session_scope(settings) as session:
        repository.delete_block_run(session, run)


def claim_run(settings: Settings, analysis_id: int | None, run: str, payload: bytes, *, leased: bool = False) -> bool:
    """Make ``run`` the analysis' one live run and store its input; False when another caller is alive.

    In one transaction holding the analysis row's lock (two deliveries arriving together serialise here): if no
    earlier run beat its heartbeat within LEASE_SECONDS, its rows are deleted (a dead caller's leftovers) and this
    run's input row is written with a fresh heartbeat. ``leased``: the caller holds the analysis' lease
    (workers/leases.py), so any earlier run is dead by the database's account and its rows go at once (a worker
    SIGKILLed and restarted within LEASE_SECONDS must not wait for its predecessor's heartbeat to age)."""
    with session_scope(settings) as session:
        if analysis_id is not None:
            repository.lock_analysis(session, analysis_id)
            last = repository.last_block_heartbeat(session, analysis_id, _INPUT_ROUND)
            if not leased and last is not None and utcnow() - last < timedelta(seconds=LEASE_SECONDS):
                return False
            repository.delete_analysis_blocks(session, analysis_id)
        repository.add_block(session, analysis_id=analysis_id, run=run, round=_INPUT_ROUND, block=0,
                             payload=payload, worker=_who(), heartbeat=utcnow())
    return True


_PROBLEMS: dict[str, Problem] = {}  # run -> input, in this worker process (one run at a time)


def _problem(settings: Settings, run: str) -> Problem:
    if run not in _PROBLEMS:
        data = _load_round(settings, run, _INPUT_ROUND).get(0)
        if data is None:
            raise AnalysisError(f"analysis run {run}: its input is gone (the analysis was re-run or deleted)")
        _PROBLEMS.clear()  # never accumulate matrices of finished runs
        _PROBLEMS[run] = Problem.from_bytes(data)
    return _PROBLEMS[run]


def run_block(settings: Settings, analysis_id: int | None, run: str, round_: int, block: int,
              task: Mapping[str, Any]) -> str:
    """Compute one block and store it (the task body; also what the caller runs when it helps)."""
    done, _ = _round_state(settings, run, round_)
    if block in done:
        return "duplicate"  # delivered twice: the first result counts
    try:
        payload = encode_block(compute_block(_problem(settings, run), task))
    except TRANSIENT_ERRORS:
        raise  # database or broker unreachable: Celery retries the task
    except AnalysisError as exc:
        store_block(settings, analysis_id, run, round_, block, error=exc.detail)
        return "failed"
    except Exception as exc:  # a real error (a bug, bad input): the analysis fails at once with it
        log.exception("analysis block %s/%s/%s failed", run, round_, block)
        store_block(settings, analysis_id, run, round_, block, error=f"{type(exc).__name__}: {exc}")
        return "failed"
    return "stored" if store_block(settings, analysis_id, run, round_, block, payload=payload) else "duplicate"


@app.task(bind=True, name="scalescope.analysis_block", acks_late=True, max_retries=MAX_RETRIES, ignore_result=True)
def analysis_block_task(self, analysis_id: int | None, run: str, round_: int, block: int, task: dict) -> str:
    try:
        return run_block(get_settings(), analysis_id, run, round_, block, task)
    except TRANSIENT_ERRORS as exc:
        raise self.retry(exc=exc, countdown=retry_delay(self.request.retries)) from exc


def resend_after(settings: Settings) -> float:
    """Seconds without a stored block after which a non-helping caller re-sends the round's missing blocks: any
    message still held by a dead worker has been restored by then (visibility timeout plus kombu's sweep)."""
    return 2.0 * visibility_timeout(settings)


def _publish(analysis_id: int | None, run: str, round_: int, tasks: Sequence[Mapping[str, Any]],
             blocks: Sequence[int]) -> None:
    group(analysis_block_task.s(analysis_id, run, round_, b, dict(tasks[b])) for b in blocks).apply_async()


class CeleryRunner:
    """Runs each round as a Celery group of block tasks; results reduced from ``analysis_blocks``.

    ``help=True``: this process computes blocks from the end of the round while it waits (see module doc).
    ``local_below``: rounds of collections smaller than this run their blocks in this process only
    (``SCALESCOPE_DISTRIBUTED_MIN_SHAPES``: dispatching costs 20-30 % more CPU at 600-2,000 shapes, and only
    free worker processes turn it into a shorter wall time; measured in bench/README.md).
    ``stall_seconds``: with ``help=False``, the missing blocks are sent again after this long without a stored
    block (default :func:`resend_after`); a helping caller computes them itself instead.
    """

    def __init__(self, settings: Settings, analysis_id: int | None = None, *, help: bool = True,
                 local_below: int = 0, stall_seconds: float | None = None, leased: bool = False):
        self.settings, self.analysis_id, self.help, self.local_below = settings, analysis_id, help, local_below
        self.leased = leased  # the caller holds the analysis' lease: see claim_run
        self.stall_seconds = resend_after(settings) if stall_seconds is None else float(stall_seconds)
        self.resent: list[tuple[int, int]] = []  # (round, block) of every re-sent block
        self.run_id = uuid.uuid4().hex
        self.round = _INPUT_ROUND
        self.computed_by: dict[str, int] = {}
        self._input_written = False
        self._stop: threading.Event | None = None
        self._heart: threading.Thread | None = None

    def __enter__(self) -> CeleryRunner:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def _start_heartbeat(self) -> None:
        """A daemon thread beats the input row every HEARTBEAT_SECONDS while this process computes or waits."""
        self._stop = threading.Event()
        self._heart = threading.Thread(target=_heartbeat_loop, args=(self, self._stop), daemon=True,
                                       name="analysis-heartbeat")
        self._heart.start()

    def close(self) -> None:
        """Stop the heartbeat and drop this run's rows (only this run's: a live duplicate's stay). Waits for the
        heartbeat thread, so that no beat of this run outlives it (a beat in flight finishes first)."""
        if self._stop is not None:
            self._stop.set()
            self._heart.join()
            self._stop = self._heart = None
        if self._input_written:
            delete_run(self.settings, self.run_id)
            self._input_written = False

    def run(self, problem: Problem, tasks: Sequence[Mapping[str, Any]], stage: str,
            progress: Callable[[str, float], None] | None = None) -> list[dict[str, Any]]:
        report = progress or (lambda s, f: None)
        if problem.n < self.local_below:
            return LocalRunner(1).run(problem, tasks, stage, progress)
        if not self._input_written:
            if not claim_run(self.settings, self.analysis_id, self.run_id, problem.to_bytes(), leased=self.leased):
                raise AnalysisBusy(f"analysis {self.analysis_id} is being computed by a live caller")
            _PROBLEMS.clear()
            _PROBLEMS[self.run_id] = problem  # this process helps with the same object
            self._input_written = True
            self._start_heartbeat()
        self.round += 1
        r, n = self.round, len(tasks)
        _publish(self.analysis_id, self.run_id, r, tasks, range(n))
        report(stage, 0.0)
        pending_local = list(range(n - 1, -1, -1)) if self.help else []
        stored, progressed = 0, time.monotonic()
        while True:
            done, errors = _round_state(self.settings, self.run_id, r)
            if errors:
                b, error = min(errors)
                raise AnalysisError(f"query block {b} of round {r} ({stage}) failed: {error}")
            report(stage, len(done) / n)
            if len(done) == n:
                break
            if len(done) > stored:
                stored, progressed = len(done), time.monotonic()
            elif not self.help and time.monotonic() - progressed > self.stall_seconds:
                missing = [b for b in range(n) if b not in done]
                log.warning("analysis run %s round %s: no block stored for %.0f s, sending blocks %s again",
                            self.run_id, r, self.stall_seconds, missing)
                _publish(self.analysis_id, self.run_id, r, tasks, missing)
                self.resent += [(r, b) for b in missing]
                progressed = time.monotonic()
            while pending_local and pending_local[0] in done:
                pending_local.pop(0)
            if pending_local:
                b = pending_local.pop(0)
                if run_block(self.settings, self.analysis_id, self.run_id, r, b, tasks[b]) == "stored":
                    self.computed_by["caller"] = self.computed_by.get("caller", 0) + 1
            else:
                time.sleep(POLL_SECONDS)
        return _iter_round(self.settings, self.run_id, r, n)  # one payload in memory at a time


def _heartbeat_loop(runner: CeleryRunner, stop: threading.Event) -> None:
    while not stop.wait(HEARTBEAT_SECONDS):
        try:
            _beat(runner.settings, runner.run_id)
        except Exception:  # a missed beat only shortens the lease; the caller's own errors surface elsewhere
            log.warning("heartbeat of analysis run %s failed", runner.run_id, exc_info=True)


def worker_counts(settings: Settings, run: str) -> dict[str, int]:
    """{worker: number of blocks it stored} of one run (benchmarks, tests)."""
    with session_scope(settings) as session:
        return repository.blocks_per_worker(session, run, _INPUT_ROUND)
