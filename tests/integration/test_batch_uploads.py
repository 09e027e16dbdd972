"""One request's files stored together (``add_meshes``) and queued together (``queue_meshes``) on the real
PostgreSQL: positions in file order, concurrent batches interleave without sharing a position, refusals as one
``add_mesh`` at a time, computing meshes left alone."""

from __future__ import annotations

import threading

import pytest

from tests.helpers import ellipsoid_off, unique_name

pytestmark = pytest.mark.services


def _files(repo, seeds, label="a"):
    return [repo.NewMesh(ellipsoid_off(seed=s), f"m{s}.off", "off", label=label) for s in seeds]


def test_batches_take_consecutive_positions_in_file_order_even_when_concurrent(pg_settings):
    from service.storage import repository as repo
    from service.storage.db import session_scope

    name = unique_name("batch")
    with session_scope(pg_settings) as session:
        repo.get_or_create_dataset(session, name)
    n_threads, per_batch = 4, 5
    errors: list[BaseException] = []
    start = threading.Barrier(n_threads)

    def uploader(t: int) -> None:
        start.wait()
        try:
            with session_scope(pg_settings) as session:
                dataset = repo.require_dataset(session, name)
                repo.add_meshes(session, dataset, _files(repo, range(2000 + t * per_batch, 2000 + (t + 1) * per_batch)))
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
        by_position = sorted((m.position, int(m.name[1:-4])) for m in meshes)
        assert all(m.status == "queued" and m.sha256 for m in meshes)
    assert total == n_threads * per_batch
    assert [p for p, _ in by_position] == list(range(total))
    for start_at in range(0, total, per_batch):  # each batch one block, in its file order
        seeds = [s for _, s in by_position[start_at:start_at + per_batch]]
        assert seeds == list(range(seeds[0], seeds[0] + per_batch)) and (seeds[0] - 2000) % per_batch == 0


def test_a_batch_with_a_stored_file_is_refused_whole(pg_settings):
    from service.errors import DuplicateMeshError, EmptyFileError
    from service.storage import repository as repo
    from service.storage.db import session_scope

    name = unique_name("batchdup")
    with session_scope(pg_settings) as session:
        dataset = repo.get_or_create_dataset(session, name)
        first = repo.add_meshes(session, dataset, _files(repo, [3000, 3001]))
        kept = first[1].id
    with pytest.raises(DuplicateMeshError) as refused, session_scope(pg_settings) as session:
        repo.add_meshes(session, repo.require_dataset(session, name), _files(repo, [3002, 3001, 3000]))
    assert refused.value.existing_id == kept  # the first repeated file in order names its stored twin
    with pytest.raises(EmptyFileError), session_scope(pg_settings) as session:
        repo.add_meshes(session, repo.require_dataset(session, name),
                        [*_files(repo, [3003]), repo.NewMesh(b"", "empty.off", "off")])
    with session_scope(pg_settings) as session:
        meshes, total = repo.list_meshes(session, dataset_id=repo.require_dataset(session, name).id, limit=100)
    assert total == 2 and [m.position for m in meshes] == [0, 1]


def test_queue_meshes_leaves_computing_ones_alone_and_refuses_unknown_ids(pg_settings):
    from service.errors import NotFoundError
    from service.storage import repository as repo
    from service.storage.db import session_scope

    with session_scope(pg_settings) as session:
        name = unique_name("queue")
        dataset = repo.get_or_create_dataset(session, name)
        ids = [m.id for m in repo.add_meshes(session, dataset, _files(repo, [4000, 4001, 4002]))]
    with session_scope(pg_settings) as session:
        repo.set_mesh_status(session, ids[0], "failed", error="boom", error_code="bad_mesh")
        repo.set_mesh_status(session, ids[1], "computing")
        version = repo.require_dataset(session, name).version
    with session_scope(pg_settings) as session:
        assert repo.queue_meshes(session, [ids[2], ids[1], ids[0]]) == [ids[2], ids[0]]
    with session_scope(pg_settings) as session:
        rows = {i: repo.require_mesh(session, i) for i in ids}
        assert [rows[i].status for i in ids] == ["queued", "computing", "queued"]
        assert rows[ids[0]].error is None and rows[ids[0]].error_code is None
        assert repo.require_dataset(session, name).version > version
    with pytest.raises(NotFoundError), session_scope(pg_settings) as session:
        repo.queue_meshes(session, [ids[0], 10**12])
