"""The embedded default: the same job functions as the Celery tasks (workers/jobs), in a local process pool; no
Celery is imported on this path.

``compute_mesh_job`` is claim -> compute -> store; here the pool processes run the numerical ``compute_work``
while this process claims and stores. One writer means no lock waits on SQLite (two processes committing
into one SQLite file serialise on its write lock and sleep in its busy handler), and the rows written are
exactly those of the Celery path. One BLAS thread per process, no database connection inherited across fork,
a tqdm progress bar.

Fork safety: a fork from a process that runs other threads (the API's background job thread under
the threaded development server) copies locks those threads hold and can deadlock the child. So when the caller
runs other threads, the pool processes start from a ``forkserver``: a fresh single-threaded process that imports
the heavy modules once (:data:`PRELOAD`) and forks each pool process from itself (a child starts in milliseconds
with numpy, scipy, trimesh and the job code already imported; the server is started once per process and reused
by every later pool). A single-threaded caller (the CLI: ``scalescope compute`` / ``reproduce``, ``make demo``)
forks as before, which is safe there and spares the server's start-up (a second interpreter importing
:data:`PRELOAD` before the first mesh can start): measured on ``make demo`` (2 cores, shared machine, load 4-11,
4 alternating pairs, each forkserver run right after its fork run) forkserver took 45.8 / 74.5 / 155.9 / 86.6 s
wall against fork's 38.8 / 52.7 / 122.1 / 68.7 s (every pair slower, +18-42%), CPU 34.7-38.3 vs 35.3-35.6 s
(the last two pairs; before, the server's children were not counted).
"""

from __future__ import annotations

import atexit
import importlib
import multiprocessing
import multiprocessing.forkserver as forkserver
import os
import threading
from collections.abc import Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

from threadpoolctl import threadpool_limits
from tqdm import tqdm

from service.config import Settings, get_settings
from service.retrieval import warm_up
from service.spectrum import cholmod_available
from service.storage.db import dispose_engines
from workers.jobs.analysis import run_analysis_job
from workers.jobs.mesh import claim_mesh, claim_meshes, compute_work, store_outcome, store_outcomes


def _init_worker() -> None:
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    os.environ["OMP_NUM_THREADS"] = "1"
    threadpool_limits(1)
    dispose_engines()  # the parent's pooled connections must not be shared with a forked child


# Imported once by the fork server, inherited by every pool process it forks (the pool runs
# workers.jobs.mesh.compute_work, so that module and what it imports are needed in every child anyway).
PRELOAD = ["numpy", "scipy.sparse.linalg", "scipy.linalg", "trimesh", "service.mesh", "service.laplacian",
           "service.spectrum", "service.descriptors", "service.pipeline", "workers.jobs.mesh", "threadpoolctl"]


def _pool_context(threaded: bool | None = None) -> multiprocessing.context.BaseContext:
    """``fork`` for a single-threaded caller, else the ``forkserver`` context with :data:`PRELOAD` (and CHOLMOD
    when installed) preloaded by its server. ``threaded`` defaults to whether this process runs other threads."""
    if not (threading.active_count() > 1 if threaded is None else threaded):
        _preload()  # import the heavy modules once here, not once per forked child
        return multiprocessing.get_context("fork")
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(PRELOAD + (["sksparse.cholmod"] if cholmod_available() else []))
    if not _STOP_AT_EXIT:
        atexit.register(_stop_forkserver)
        _STOP_AT_EXIT.append(True)
    return context


_STOP_AT_EXIT: list[bool] = []


def _preload() -> None:
    for module in PRELOAD:
        importlib.import_module(module)


def _stop_forkserver() -> None:
    """At exit, stop and reap the fork server (it reaped the pool processes): their CPU time is then this
    process's children's (``time``, getrusage, bench/whole_job.py), and no orphaned server is left behind.
    Uses the standard library's own (private) stop method; without it the server exits by itself on EOF."""
    stop = getattr(getattr(forkserver, "_forkserver", None), "_stop", None)
    if stop is not None:
        try:
            stop()
        except OSError:
            pass


def run_meshes(mesh_ids: Sequence[int], *, settings: Settings | None = None, workers: int | None = None,
               progress: bool = True, **options) -> dict[int, str]:
    """Compute every mesh id with ``workers`` processes (default settings.workers); returns ``{id: status}``.

    ``options`` (hks_c, K, T) are those of ``compute_mesh_job``. A bad mesh is marked failed and the others
    go on; an infrastructure error (database down) propagates.
    """
    settings = settings or get_settings()
    ids = list(mesh_ids)
    statuses: dict[int, str] = {}
    if not ids:
        return statuses
    n = max(1, min(workers or settings.workers, len(ids)))
    bar = tqdm(total=len(ids), desc="meshes", unit="mesh", disable=not progress)

    def finish(mesh_id: int, status: str) -> None:
        statuses[mesh_id] = status
        bar.update(1)
        failed = sum(s == "failed" for s in statuses.values())
        if failed:
            bar.set_postfix(failed=failed)

    try:
        if n == 1:  # no pool for one process: same functions, this process
            with threadpool_limits(1):
                for mesh_id in ids:
                    work = claim_mesh(mesh_id, settings=settings, **options)
                    finish(mesh_id, "done" if work is None else store_outcome(compute_work(work), settings))
            return statuses

        dispose_engines()  # before a fork: children must not share this process's connections (they open none)
        pool = ProcessPoolExecutor(max_workers=n, mp_context=_pool_context(), initializer=_init_worker)
        pending = iter(ids)
        in_flight: dict = {}

        def refill() -> None:
            # keep 2 meshes per process queued, claimed (marked computing) in one transaction per refill
            while len(in_flight) < 2 * n:
                batch = [mesh_id for _, mesh_id in zip(range(2 * n - len(in_flight)), pending, strict=False)]
                if not batch:
                    return
                for mesh_id, work in zip(batch, claim_meshes(batch, settings=settings, **options), strict=False):
                    if work is None:
                        finish(mesh_id, "done")
                    else:
                        in_flight[pool.submit(compute_work, work)] = mesh_id

        with pool:
            refill()
            while in_flight:
                done, _ = wait(in_flight, return_when=FIRST_COMPLETED)
                outcomes = [future.result() for future in done]
                for future in done:
                    del in_flight[future]
                refill()  # before writing: no process waits for this process's database write
                for outcome, status in zip(outcomes, store_outcomes(outcomes, settings), strict=False):
                    finish(outcome.mesh_id, status)
            return statuses
    finally:
        bar.close()


def run_analysis(analysis_id: int, *, settings: Settings | None = None) -> str:
    """Run an analysis from this process; its query blocks run in a pool of settings.workers processes (the
    engine's LocalRunner: the same blocks as on Celery).

    The compiled ranking kernel is loaded here first (as the Celery worker does at start-up): the engine forks a
    new pool for every round, and each of its processes would otherwise load numba and the kernel's cache itself
    (~0.5 s CPU each, 2 rounds x 2 processes on FAUST-5k)."""
    warm_up()
    return run_analysis_job(analysis_id, settings=settings)
