"""Memory of a long-running API process: every per-key / per-dataset structure is bounded, requests leak nothing.

From the soak (bench/soak.py, bench/results/soak.json): the API's RSS grows only while the dataset grows (larger
list pages and descriptor matrices raise the allocator's high-water mark) and is flat under a steady load. These
tests pin the parts that could turn that into a leak: the in-process rate limiter's per-identity windows, the
descriptor-matrix cache, and the live Python memory of repeated neighbour and list requests (tracemalloc).
"""

from __future__ import annotations

import gc
import tracemalloc

import numpy as np
import pytest

from api.auth import MemoryRateLimiter
from service.descriptors import DescriptorParams
from tests.helpers import new_dataset, unique_name


def test_rate_limiter_forgets_identities_whose_window_has_passed(monkeypatch):
    now = [5000.0]
    monkeypatch.setattr("api.auth.time.monotonic", lambda: now[0])
    limiter = MemoryRateLimiter(limit=2, window=60)
    for i in range(1000):  # many keys that each upload once and then go quiet
        assert limiter.hit(f"key-{i}") is None
    assert limiter.hit("busy", 2) is None
    assert len(limiter._events) == 1001
    now[0] += 59.0  # everything still inside the window: nothing may be forgotten yet
    assert limiter.hit("busy") is not None
    now[0] += 2.0  # 61 s after every event so far: all of them expired
    assert limiter.hit("fresh") is None
    assert len(limiter._events) == 1  # only "fresh": every other identity's events are older than the window


def test_rate_limiter_sweep_keeps_identities_still_inside_their_window(monkeypatch):
    now = [100.0]
    monkeypatch.setattr("api.auth.time.monotonic", lambda: now[0])
    limiter = MemoryRateLimiter(limit=3, window=60)
    assert limiter.hit("old") is None
    now[0] += 40.0
    assert limiter.hit("recent", 3) is None
    now[0] += 25.0  # t=165: "old" expired (t=100), "recent" (t=140) still counts
    assert limiter.hit("probe") is None  # triggers the sweep (65 s since the last one)
    assert limiter.hit("recent") == pytest.approx(35.0)  # still limited: its events survived the sweep
    assert len(limiter._events) == 2  # "old" forgotten


def _store_done_meshes(settings, dataset_id: int, n: int, params: DescriptorParams, seed: int = 0) -> list[int]:
    """``n`` done meshes with one random unit descriptor each (no spectrum solve: this is about the API)."""
    from service.storage import repository as repo
    from service.storage.db import session_scope
    from service.storage.models import Dataset

    rng = np.random.default_rng(seed)
    ids = []
    with session_scope(settings) as session:
        dataset = session.get(Dataset, dataset_id)
        for i in range(n):
            data = f"OFF memory-test {dataset_id} {seed} {i}\n".encode()  # distinct bytes: no duplicate
            mesh = repo.add_mesh(session, dataset, data, name=f"m{i}.off", fmt="off", label=f"c{i % 3}",
                                 n_vertices=200, n_faces=396, area=1.0)
            session.flush()
            vector = rng.standard_normal(2 * params.T)
            repo.save_descriptors(session, mesh.id, {params: vector / np.linalg.norm(vector)})
            repo.set_mesh_status(session, mesh.id, "done")
            ids.append(mesh.id)
    return ids


def test_neighbor_index_stays_bounded_over_many_datasets_and_versions(api_settings, tmp_path):
    from service.neighbors import NeighborIndex
    from service.storage import repository as repo
    from service.storage.db import session_scope

    params = DescriptorParams("WKS", 100, 32)
    D = 2 * params.T
    probe = NeighborIndex(tmp_path, 1 << 40)
    with session_scope(api_settings) as session:
        dataset_ids = [repo.get_or_create_dataset(session, unique_name("memcache")).id for _ in range(12)]
    for d in dataset_ids:
        _store_done_meshes(api_settings, d, 3, params)
    q = np.ones((1, D))
    with session_scope(api_settings) as session:
        probe.search(session, dataset_ids[0], params.key, D, q, np.ones(D), 2)
    one = probe.nbytes
    index = NeighborIndex(tmp_path, 4 * one)
    with session_scope(api_settings) as session:
        for dataset_id in dataset_ids:
            index.search(session, dataset_id, params.key, D, q, np.ones(D), 2)
            assert index.nbytes <= 4 * one
    assert len(index.cached_keys()) == 4
    # a new version of the same dataset appends to its entry instead of adding one
    last = dataset_ids[-1]
    for round_ in range(3):
        _store_done_meshes(api_settings, last, 1, params, seed=100 + round_)
        with session_scope(api_settings) as session:
            _, n_live = index.search(session, last, params.key, D, q, np.ones(D), 2)
        assert n_live == 4 + round_
    assert len(index.cached_keys()) == 4 and index.appended == 3 and index.nbytes <= 4 * one


def test_repeated_neighbour_and_list_requests_hold_no_python_memory(app, client, auth, api_settings):
    params = DescriptorParams("WKS", api_settings.k, api_settings.t)
    dataset_id = new_dataset(client, auth, "memory")
    ids = _store_done_meshes(api_settings, dataset_id, 60, params)

    def load(rounds: int) -> None:
        for i in range(rounds):
            response = client.get(f"/api/v1/meshes/{ids[i % len(ids)]}/neighbors", query_string={"k": 5})
            assert response.status_code == 200, response.get_data(as_text=True)
            if i % 10 == 0:
                assert client.get(f"/api/v1/datasets/{dataset_id}/meshes",
                                  query_string={"per_page": 100}).status_code == 200
                assert client.get(f"/api/v1/meshes/{ids[i % len(ids)]}").status_code == 200

    load(60)  # warm-up: imports, compiled statements, the matrix in the cache, the connection pool
    gc.collect()
    tracemalloc.start(1)
    try:
        load(30)
        gc.collect()
        before = tracemalloc.get_traced_memory()[0]
        load(300)
        gc.collect()
        grown = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    # measured: a few KiB of noise over thousands of requests; a leak of >= 300 bytes per request fails this
    assert grown < 100 * 1024, f"live Python memory grew by {grown / 1024:.1f} KiB over 330 requests"
    index = app.extensions["scalescope"].index  # one shared file, built once, reused by every query
    assert index.builds == 1 and index.appended == 0 and index.rebuilds == 0
