"""The embedded default: the same job functions as the Celery tasks, in a local process pool.

``compute_mesh_job`` is claim -> compute -> store; here the pool processes run the numerical ``compute_work``
while this process claims and stores. One writer means no lock waits on SQLite (two processes committing
into one SQLite file serialise on its write lock and sleep in its busy handler), and the rows written are
exactly those of the Celery path. One BLAS thread per process, no database connection inherited across fork,
a tqdm progress bar.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

from tqdm import tqdm

from service.config import Settings, get_settings


def _init_worker() -> None:
    from threadpoolctl import threadpool_limits

    from service.storage.db import dispose_engines

    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    os.environ["OMP_NUM_THREADS"] = "1"
    threadpool_limits(1)
    dispose_engines()  # the parent's pooled connections must not be shared with a forked child


def _preload() -> None:
    import importlib

    for module in ("trimesh", "service.mesh", "service.spectrum", "service.descriptors"):
        importlib.import_module(module)


def run_meshes(mesh_ids: Sequence[int], *, settings: Settings | None = None, workers: int | None = None,
               progress: bool = True, **options) -> dict[int, str]:
    """Compute every mesh id with ``workers`` processes (default settings.workers); returns ``{id: status}``.

    ``options`` (hks_c, K, T) are those of ``compute_mesh_job``. A bad mesh is marked failed and the others
    go on; an infrastructure error (database down) propagates.
    """
    from threadpoolctl import threadpool_limits

    from service.storage.db import dispose_engines
    from workers.tasks import claim_mesh, claim_meshes, compute_work, store_outcome, store_outcomes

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

        _preload()  # import the heavy modules once here, not once per forked child
        dispose_engines()  # before fork: children must open their own connections (they open none here)
        pool = ProcessPoolExecutor(max_workers=n, mp_context=multiprocessing.get_context("fork"),
                                   initializer=_init_worker)
        pending = iter(ids)
        in_flight: dict = {}

        def refill() -> None:
            # keep 2 meshes per process queued, claimed (marked computing) in one transaction per refill
            while len(in_flight) < 2 * n:
                batch = [mesh_id for _, mesh_id in zip(range(2 * n - len(in_flight)), pending)]
                if not batch:
                    return
                for mesh_id, work in zip(batch, claim_meshes(batch, settings=settings, **options)):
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
                for outcome, status in zip(outcomes, store_outcomes(outcomes, settings)):
                    finish(outcome.mesh_id, status)
            return statuses
    finally:
        bar.close()


def run_analysis(analysis_id: int, *, settings: Settings | None = None) -> str:
    """Run an analysis from this process; its query blocks run in a pool of settings.workers processes (the
    engine's LocalRunner: the same blocks as on Celery)."""
    from workers.tasks import run_analysis_job

    return run_analysis_job(analysis_id, settings=settings)
