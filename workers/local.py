"""The embedded default: the same job functions as the Celery tasks, in a local process pool.

One BLAS thread per process (the pool already uses every core; threaded BLAS on top makes small
eigenproblems much slower), no database connection inherited across fork, and a tqdm progress bar.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed

from tqdm import tqdm

from service.config import Settings, get_settings


def _init_worker() -> None:
    from threadpoolctl import threadpool_limits

    from service.storage.db import dispose_engines

    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    os.environ["OMP_NUM_THREADS"] = "1"
    threadpool_limits(1)
    dispose_engines()  # the parent's pooled connections must not be shared with a forked child


def _compute_one(mesh_id: int, settings: Settings, options: dict) -> tuple[int, str]:
    from workers.tasks import compute_mesh_job

    return mesh_id, compute_mesh_job(mesh_id, settings=settings, **options)


def run_meshes(mesh_ids: Sequence[int], *, settings: Settings | None = None, workers: int | None = None,
               progress: bool = True, **options) -> dict[int, str]:
    """Compute every mesh id in a process pool of ``workers`` (default settings.workers); ``{id: status}``.

    ``options`` are passed to ``compute_mesh_job`` (hks_c, K, T). A mesh error marks that mesh failed and
    the others go on; an infrastructure error (database down) propagates.
    """
    settings = settings or get_settings()
    ids = list(mesh_ids)
    if not ids:
        return {}
    n = max(1, min(workers or settings.workers, len(ids)))
    if n == 1:  # no pool to start for one process: same function, same process
        _init_blas_only()
        from workers.tasks import compute_mesh_job

        statuses = {}
        for mesh_id in tqdm(ids, desc="meshes", unit="mesh", disable=not progress):
            statuses[mesh_id] = compute_mesh_job(mesh_id, settings=settings, **options)
        return statuses

    from service.storage.db import dispose_engines

    dispose_engines()  # before fork: children open their own connections
    _preload()  # import the heavy modules once here, not once per forked child
    context = multiprocessing.get_context("fork")
    statuses: dict[int, str] = {}
    with ProcessPoolExecutor(max_workers=n, mp_context=context, initializer=_init_worker) as pool:
        futures = [pool.submit(_compute_one, mesh_id, settings, options) for mesh_id in ids]
        with tqdm(total=len(ids), desc="meshes", unit="mesh", disable=not progress) as bar:
            for future in as_completed(futures):
                mesh_id, status = future.result()
                statuses[mesh_id] = status
                bar.update(1)
                if status == "failed":
                    bar.set_postfix(failed=sum(s == "failed" for s in statuses.values()))
    return statuses


def _preload() -> None:
    import service.descriptors  # noqa: F401
    import service.mesh  # noqa: F401
    import service.spectrum  # noqa: F401
    import trimesh  # noqa: F401


def _init_blas_only() -> None:
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)


def run_analysis(analysis_id: int, *, settings: Settings | None = None) -> str:
    """Run an analysis in this process (it is cheap, vectorised, and single-threaded by design)."""
    from workers.tasks import run_analysis_job

    return run_analysis_job(analysis_id, settings=settings)
