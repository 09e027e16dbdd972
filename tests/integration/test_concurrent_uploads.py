"""Concurrent uploads into one dataset on the real PostgreSQL: every upload gets its own position, none fails.

Found by the service benchmark: two uploads both took max(position) + 1 and one died on the unique
(dataset, position) index with a 500.
"""

from __future__ import annotations

import threading

import pytest

from tests.helpers import ellipsoid_off, unique_name

pytestmark = pytest.mark.services


def test_parallel_add_mesh_takes_distinct_positions(pg_settings):
    from service.storage import repository as repo
    from service.storage.db import session_scope

    name = unique_name("race")
    with session_scope(pg_settings) as session:
        repo.get_or_create_dataset(session, name)
    n_threads, per_thread = 6, 5
    errors: list[BaseException] = []
    start = threading.Barrier(n_threads)

    def uploader(t: int) -> None:
        start.wait()
        for i in range(per_thread):
            try:
                with session_scope(pg_settings) as session:
                    dataset = repo.require_dataset(session, name)
                    repo.add_mesh(session, dataset, ellipsoid_off(seed=1000 + t * per_thread + i),
                                  name=f"m{t}_{i}.off", fmt="off")
            except BaseException as exc:  # collected: the assertion below names them
                errors.append(exc)

    threads = [threading.Thread(target=uploader, args=(t,)) for t in range(n_threads)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=60)
    assert not errors, errors[:3]
    with session_scope(pg_settings) as session:
        dataset = repo.require_dataset(session, name)
        meshes, total = repo.list_meshes(session, dataset_id=dataset.id, limit=1000)
        positions = sorted(m.position for m in meshes)
    assert total == n_threads * per_thread
    assert positions == list(range(n_threads * per_thread))
