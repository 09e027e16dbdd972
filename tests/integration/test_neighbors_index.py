"""The shared neighbour index (service/neighbors.py) against a float64 brute-force ranking, on PostgreSQL."""

from __future__ import annotations

import numpy as np
import pytest

from service import neighbors as nn
from service import retrieval
from service.storage import repository as repo
from service.storage.db import session_scope
from tests.helpers import unique_name
from tests.neighbor_data import add_shapes, delete_shapes, replace_vector


@pytest.fixture()
def dataset(pg_settings):
    with session_scope(pg_settings) as session:
        return repo.get_or_create_dataset(session, unique_name("nn")).id


def collection(rng, n, D, n_dupes=0):
    """Unit rows with exact duplicates (ties: only the upload position can order them)."""
    X = rng.standard_normal((n, D))
    X /= np.linalg.norm(X, axis=1, keepdims=True)
    for _ in range(n_dupes):
        X[rng.integers(n)] = X[rng.integers(n)]
    return X


def reference(X_all, pos_all, live, q, wd, k, exclude=None):
    """Brute force over the live rows, written out here: (rows, distances) by (distance, position)."""
    rows = np.flatnonzero(live)
    if exclude is not None:
        rows = rows[rows != exclude]
    d = (np.square(X_all[rows] - q) * wd).sum(axis=1)
    # the core's expanded form agrees to round-off (so this is the paper's d_w)
    S = X_all.shape[1] // 2
    if np.array_equal(wd[:S], wd[S:]):
        np.testing.assert_allclose(retrieval.squared_distances(q[None], X_all[rows], weights=wd[:S])[0], d,
                                   rtol=1e-9, atol=1e-12)
    order = np.lexsort((pos_all[rows], d))[:k]
    return rows[order], d[order]


def check(index, settings, dataset_id, ids, X, live, q, wd, k, exclude=None, size=True):
    with session_scope(settings) as session:
        (answer,), n_live = index.search(session, dataset_id, "NNTEST", X.shape[1], q[None], wd, k,
                                         [None if exclude is None else ids[exclude]])
    rows, d = reference(X, np.arange(X.shape[0]), live, q, wd, k, exclude)
    assert answer.mesh_ids == [ids[r] for r in rows]
    np.testing.assert_allclose(answer.distances, d, rtol=1e-12, atol=1e-15)
    if size:
        assert n_live == int(live.sum())
    return answer


def weight_kinds(rng, D):
    S = D // 2
    sal = rng.standard_normal(S)
    w_sal = np.maximum(sal, 0) / np.maximum(sal, 0).sum()
    explicit = rng.uniform(0, 2, S)
    explicit[::5] = 0  # zero weights: many more exact ties
    return {"uniform": nn.dimension_weights(None, nn.pooled_scales(D)),
            "saliency": nn.dimension_weights(w_sal, nn.pooled_scales(D)),
            "explicit": nn.dimension_weights(explicit, nn.pooled_scales(D))}


def test_exact_against_brute_force_for_every_weights_kind_with_ties(pg_settings, dataset, tmp_path):
    rng = np.random.default_rng(1)
    D = 16
    X = collection(rng, 3000, D, n_dupes=300)
    X[100:140] = X[99]  # a block of 41 identical rows: the top k is decided by position alone
    ids = add_shapes(pg_settings, dataset, X)
    live = np.ones(len(ids), bool)
    index = nn.NeighborIndex(tmp_path, 1 << 30)
    for wd in weight_kinds(rng, D).values():
        for qrow in (99, 120, 0, 2999, int(rng.integers(3000))):
            check(index, pg_settings, dataset, ids, X, live, X[qrow], wd, 10, exclude=qrow)
            check(index, pg_settings, dataset, ids, X, live, X[qrow], wd, 50)
        q = rng.standard_normal(D)
        check(index, pg_settings, dataset, ids, X, live, q, wd, 7)
    assert index.builds == 1


def test_grows_and_shrinks_between_queries_two_processes_one_file(pg_settings, dataset, tmp_path):
    """Two indexes (as two API processes) over one cache dir: one file, appends and deletions seen by both."""
    rng = np.random.default_rng(2)
    D = 8
    X = collection(rng, 500, D, n_dupes=50)
    ids = add_shapes(pg_settings, dataset, X)
    # a reconciles after every change (exact collection size); b never does: its answers rest on the
    # check of every answer's rows against the database alone
    a = nn.NeighborIndex(tmp_path, 1 << 30, reconcile_seconds=0)
    b = nn.NeighborIndex(tmp_path, 1 << 30, reconcile_seconds=1e9, reconcile_rows=0)
    wd = weight_kinds(rng, D)["explicit"]
    live = np.ones(len(ids), bool)
    check(a, pg_settings, dataset, ids, X, live, X[3], wd, 10, exclude=3)
    check(b, pg_settings, dataset, ids, X, live, X[3], wd, 10, exclude=3)
    assert a.builds + b.builds == 1 and len(list(tmp_path.glob("*.idx"))) == 1
    for step in range(4):
        near = X[3] + 1e-4 * rng.standard_normal(D)  # new nearest shapes: they must show up at once
        X2 = np.vstack([near[None], collection(rng, 30, D)])
        ids += add_shapes(pg_settings, dataset, X2, prefix=f"g{step}-")
        X = np.vstack([X, X2])
        live = np.append(live, np.ones(X2.shape[0], bool))
        got = check(a if step % 2 else b, pg_settings, dataset, ids, X, live, X[3], wd, 10, exclude=3, size=False)
        assert ids[len(ids) - 31] in got.mesh_ids
        # delete the current nearest few (and some random ones): they must disappear from both
        gone = [ids.index(m) for m in got.mesh_ids[:3]] + list(rng.choice(np.flatnonzero(live), 5, replace=False))
        gone = [g for g in dict.fromkeys(gone) if g != 3]
        delete_shapes(pg_settings, [ids[g] for g in gone])
        live[gone] = False
        for index in (b, a):
            check(index, pg_settings, dataset, ids, X, live, X[3], wd, 10, exclude=3, size=index is a)
            check(index, pg_settings, dataset, ids, X, live, X[7], wd, 25, size=index is a)
    # a replaced descriptor (a recomputed shape): the new vector counts, the old row is gone
    X[10] = X[3] + 1e-6
    replace_vector(pg_settings, ids[10], X[10])
    got = check(b, pg_settings, dataset, ids, X, live, X[3], wd, 5, exclude=3, size=False)
    assert got.mesh_ids[0] == ids[10]
    check(a, pg_settings, dataset, ids, X, live, X[3], wd, 5, exclude=3)
    assert a.appended + b.appended == 4 * 31 + 1  # appended, never reloaded
    assert a.builds + b.builds == 1


def test_batch_equals_single_queries_and_capacity_rebuild(pg_settings, dataset, tmp_path):
    rng = np.random.default_rng(3)
    D = 12
    X = collection(rng, 200, D, n_dupes=20)
    ids = add_shapes(pg_settings, dataset, X)
    index = nn.NeighborIndex(tmp_path, 1 << 30)
    wd = weight_kinds(rng, D)["saliency"]
    live = np.ones(len(ids), bool)
    check(index, pg_settings, dataset, ids, X, live, X[0], wd, 3, exclude=0)
    X2 = collection(rng, 2000, D)  # beyond the spare capacity: the file is rebuilt, superseded, re-mapped
    ids += add_shapes(pg_settings, dataset, X2)
    X = np.vstack([X, X2])
    live = np.ones(len(ids), bool)
    Q = np.vstack([X[:40], rng.standard_normal((10, D))])
    exclude = [ids[i] for i in range(40)] + [None] * 10
    with session_scope(pg_settings) as session:
        answers, n_live = index.search(session, dataset, "NNTEST", D, Q, wd, 10, exclude)
    assert index.rebuilds == 1 and n_live == len(ids)
    for j, ans in enumerate(answers):
        rows, d = reference(X, np.arange(len(ids)), live, Q[j], wd, 10, j if j < 40 else None)
        assert ans.mesh_ids == [ids[r] for r in rows]
        np.testing.assert_allclose(ans.distances, d, rtol=1e-12, atol=1e-15)


def test_cache_is_bounded_in_bytes_and_evicts_least_recently_used(pg_settings, tmp_path):
    rng = np.random.default_rng(4)
    datasets = []
    for _ in range(3):
        with session_scope(pg_settings) as session:
            d = repo.get_or_create_dataset(session, unique_name("nnlru")).id
        add_shapes(pg_settings, d, collection(rng, 3000, 32))
        datasets.append(d)
    probe = nn.NeighborIndex(tmp_path, 1 << 40)
    with session_scope(pg_settings) as session:
        probe.search(session, datasets[0], "NNTEST", 32, rng.standard_normal((1, 32)), np.ones(32), 3)
    one = probe.nbytes  # one matrix + one norm vector
    index = nn.NeighborIndex(tmp_path, int(2.5 * one))
    wd = np.ones(32)
    for d in (datasets[0], datasets[1], datasets[0], datasets[2]):
        with session_scope(pg_settings) as session:
            index.search(session, d, "NNTEST", 32, rng.standard_normal((1, 32)), wd, 3)
        assert index.nbytes <= 2.5 * one
    # datasets[1] was the least recently used when datasets[2] came in
    assert index.cached_keys() == [(datasets[0], "NNTEST"), (datasets[2], "NNTEST")]


def test_neighbour_settings_are_parsed_strictly(monkeypatch, tmp_path):
    from service.config import get_settings

    monkeypatch.setenv("SCALESCOPE_NEIGHBORS_CACHE_BYTES", "1073741824")
    monkeypatch.setenv("SCALESCOPE_NEIGHBORS_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("SCALESCOPE_READ_RATE_PER_MINUTE", "50")
    s = get_settings()
    assert (s.neighbors_cache_bytes, s.neighbors_cache_dir, s.read_rate_per_minute) == (2**30, str(tmp_path), 50)
    for name, bad in (("SCALESCOPE_NEIGHBORS_CACHE_BYTES", "1GB"), ("SCALESCOPE_NEIGHBORS_CACHE_BYTES", "0"),
                      ("SCALESCOPE_READ_RATE_PER_MINUTE", "-1"), ("SCALESCOPE_NEIGHBORS_RECONCILE_SECONDS", "1.5")):
        monkeypatch.setenv(name, bad)
        with pytest.raises(ValueError, match=name):
            get_settings()
        monkeypatch.delenv(name)


def test_float32_bound_holds_on_adversarial_rows():
    """The bound of the module docstring, checked directly: |a(x) - d(x)| <= kappa (A + B(x)) for rows of very
    different norms, near-duplicates and zero weights (float32 pass as the index computes it)."""
    rng = np.random.default_rng(9)
    D = 64
    X = rng.standard_normal((20000, D)) * rng.choice([1e-6, 1e-3, 1.0, 1e3, 1e6], (20000, 1))
    X[::7] = X[3] + 1e-9 * rng.standard_normal((len(X[::7]), D))
    q = X[3] + 1e-7
    for wd in (np.ones(D), rng.uniform(0, 3, D) * (rng.random(D) > 0.3)):
        exact = nn.exact_distances(q[None], X, wd)[0]
        X32 = X.astype(np.float32)
        A = (np.square(q) * wd).sum()
        B = np.square(X32) @ (wd * (1 - nn.kappa(D))).astype(np.float32) / (1 - nn.kappa(D))
        a = A + B.astype(np.float64) - 2.0 * (X32 @ (q * wd).astype(np.float32)).astype(np.float64)
        assert np.all(np.abs(a - exact) <= nn.kappa(D) * (A + B))


def test_reconciliation_in_the_background_drops_deleted_rows_from_the_count(pg_settings, dataset, tmp_path):
    """With a session factory, the (count, id sum) check of a large collection runs off the query's thread."""
    import time

    from service.storage.db import session_factory

    rng = np.random.default_rng(11)
    X = collection(rng, 300, 8)
    ids = add_shapes(pg_settings, dataset, X)
    index = nn.NeighborIndex(tmp_path, 1 << 30, reconcile_seconds=0, reconcile_rows=0,
                             sessions=session_factory(pg_settings))
    q = X[:1]
    with session_scope(pg_settings) as session:
        assert index.search(session, dataset, "NNTEST", 8, q, np.ones(8), 3)[1] == 300
    delete_shapes(pg_settings, ids[100:110])  # far from the query's answer: only the reconciliation sees them
    deadline = time.monotonic() + 30
    while True:
        with session_scope(pg_settings) as session:
            answer, n_live = index.search(session, dataset, "NNTEST", 8, q, np.ones(8), 3)
        assert not set(answer[0].mesh_ids) & set(ids[100:110])
        if n_live == 290:
            break
        assert time.monotonic() < deadline, n_live
        time.sleep(0.2)
    assert index.builds == 1 and index.rebuilds == 0


@pytest.mark.parametrize("backend", ["postgresql", "sqlite"])
def test_answer_rows_are_looked_up_alike_on_both_databases(backend, pg_settings, tmp_path):
    """The look-ups behind every answer (``= ANY(array)`` on PostgreSQL, an expanded IN on SQLite): deleted rows,
    replaced descriptors and shapes not ``done`` are left out, other datasets' meshes are not queried."""
    from sqlalchemy import select, update

    from service.config import Settings
    from service.storage.db import upgrade
    from service.storage.models import Descriptor, Mesh

    settings = pg_settings
    if backend == "sqlite":
        settings = Settings(database_url=f"sqlite:///{tmp_path / 'nn.db'}")
        upgrade(settings)
    with session_scope(settings) as session:
        mine, other = (repo.get_or_create_dataset(session, unique_name(n)).id for n in ("nnlk", "nnlk-other"))
    X = np.random.default_rng(31).standard_normal((40, 6))
    ids = add_shapes(settings, mine, X)
    foreign = add_shapes(settings, other, X[:3])
    with session_scope(settings) as session:
        desc = dict(session.execute(  # mesh id -> descriptor id
            select(Descriptor.mesh_id, Descriptor.id).where(Descriptor.mesh_id.in_(ids))).all())
        session.execute(update(Mesh).where(Mesh.id.in_(ids[5:7])).values(status="computing"))
    delete_shapes(settings, ids[10:13])
    replace_vector(settings, ids[20], X[20] + 1)
    asked = [desc[m] for m in ids] + [10**9]
    with session_scope(settings) as session:
        live = repo.neighbor_live_rows(session, asked)
        stored = repo.neighbor_query_vectors(session, mine, "NNTEST", ids[:8] + foreign + [ids[11]])
    gone = set(ids[5:7]) | set(ids[10:13]) | {ids[20]}
    assert set(live) == {desc[m] for m in ids if m not in gone}
    assert all(live[desc[m]] == (m, f"s{i}", None) for i, m in enumerate(ids) if m not in gone)
    assert sorted(stored) == ids[:8]  # neither the other dataset's meshes nor the deleted one
    assert stored[ids[0]][0] == X[0].tobytes() and stored[ids[5]][3] == "computing"


def test_a_file_ahead_of_the_request_because_of_a_concurrent_upload_is_current(pg_settings, dataset, tmp_path):
    """Process b appends an upload committed after process a's request read the dataset's version: for a the
    shared file is now "ahead" of what it read, but it is the database's current state, not a restored older
    one; a must answer (with the new shape) instead of rebuilding in a loop and failing with neighbors_failed."""
    rng = np.random.default_rng(8)
    D = 8
    X = collection(rng, 200, D)
    ids = add_shapes(pg_settings, dataset, X)
    a = nn.NeighborIndex(tmp_path, 1 << 30)
    b = nn.NeighborIndex(tmp_path, 1 << 30)
    wd = weight_kinds(rng, D)["explicit"]
    live = np.ones(len(ids), bool)
    check(a, pg_settings, dataset, ids, X, live, X[0], wd, 5)
    with session_scope(pg_settings) as session:
        before = repo.neighbor_dataset_state(session, dataset)  # a's next request reads this, then b commits
    near = X[0] + 1e-5
    ids += add_shapes(pg_settings, dataset, near[None], prefix="late-")
    X, live = np.vstack([X, near[None]]), np.append(live, True)
    check(b, pg_settings, dataset, ids, X, live, X[0], wd, 5)  # b appends: the file is at the new version
    (_, key), = a.cached_keys()
    a._drop((dataset, key))  # a maps the file afresh, as a process that evicted it would
    with session_scope(pg_settings) as session:
        entry = a.attached(session, dataset, key, D, state=before)
    assert entry.matrix.n == len(ids) and a.builds + b.builds == 1
    check(a, pg_settings, dataset, ids, X, live, X[0], wd, 5)
