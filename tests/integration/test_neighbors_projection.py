"""The projection filter of reused weight vectors (service/neighbors.py ``Projection``) against a float64
brute-force ranking: correlated data it narrows, isotropic data where it must give up (full pass), exact ties at
the threshold, growth and shrinkage, and its rounding margin checked row by row on adversarial norms."""

from __future__ import annotations

import numpy as np
import pytest

from service import neighbors as nn
from service.neighbors.codes import CodedQuery, kernel
from service.storage import repository as repo
from service.storage.db import session_scope
from tests.helpers import unique_name
from tests.neighbor_data import add_shapes, delete_shapes


def new_dataset(settings) -> int:
    with session_scope(settings) as session:
        return repo.get_or_create_dataset(session, unique_name("nnproj")).id


def reference(X, live, q, wd, k, exclude=None):
    """Brute force in float64 over the live rows: (rows, distances) by (distance, row = upload position)."""
    rows = np.flatnonzero(live)
    if exclude is not None:
        rows = rows[rows != exclude]
    d = (np.square(X[rows] - q) * wd).sum(axis=1)
    order = np.lexsort((rows, d))[:k]
    return rows[order], d[order]


def weight_kinds(rng, D):
    S = D // 2
    sal = np.maximum(rng.standard_normal(S), 0)
    explicit = rng.uniform(0, 2, S)
    explicit[::3] = 0
    return {"uniform": np.ones(D), "saliency": nn.dimension_weights(sal / sal.sum(), nn.pooled_scales(D)),
            "explicit": nn.dimension_weights(explicit, nn.pooled_scales(D))}


def smooth(rng, n, D):
    """HKS-like rows: smooth decaying curves over D/2 scales (two families), strongly correlated dimensions."""
    t = np.linspace(0, 1, D // 2)
    p = rng.uniform(0, 1, (n, 4))
    return np.hstack([np.exp(-(3 * p[:, :1] + 0.5) * t) * (1 + p[:, 1:2]),
                      np.exp(-(3 * p[:, 2:3] + 0.5) * t ** 0.7) * (1 + p[:, 3:4])])


def projected_index(tmp_path, **kw):
    return nn.NeighborIndex(tmp_path, 1 << 32, projection_min_rows=0, **kw)


def search(index, settings, dataset_id, X, Q, wd, k, exclude=None):
    with session_scope(settings) as session:
        return index.search(session, dataset_id, "NNTEST", X.shape[1], Q, wd, k, exclude, reuse=True)[0]


def test_projection_narrows_correlated_data_and_stays_exact_with_ties(pg_settings, tmp_path):
    dataset = new_dataset(pg_settings)
    rng = np.random.default_rng(21)
    D = 16
    X = smooth(rng, 6000, D)
    X[200:260] = X[199]  # 61 identical rows: the top k among them is decided by position alone
    X[5000:5005] = X[17]
    ids = add_shapes(pg_settings, dataset, X)
    live = np.ones(len(ids), bool)
    index = projected_index(tmp_path)
    for name, wd in weight_kinds(rng, D).items():
        for qrow in (199, 230, 17, 0, 5999, int(rng.integers(6000))):
            (ans,) = search(index, pg_settings, dataset, X, X[qrow][None], wd, 10, [ids[qrow]])
            rows, d = reference(X, live, X[qrow], wd, 10, qrow)
            assert ans.mesh_ids == [ids[r] for r in rows], name
            np.testing.assert_allclose(ans.distances, d, rtol=1e-12, atol=1e-15)
        Q = np.vstack([X[rng.integers(6000, size=30)], X[rng.integers(6000, size=5)] + 1e-3])
        answers = search(index, pg_settings, dataset, X, Q, wd, 25)
        for j, ans in enumerate(answers):
            rows, d = reference(X, live, Q[j], wd, 25)
            assert ans.mesh_ids == [ids[r] for r in rows], (name, j)
            np.testing.assert_allclose(ans.distances, d, rtol=1e-12, atol=1e-15)
    assert index.projected >= 3 * (6 + 35) and len(list(tmp_path.glob("*.proj"))) == 3


def test_a_batch_divided_over_threads_answers_exactly_and_in_order(pg_settings, tmp_path):
    """batch_threads = 3 over 70 queries: three parts at once (projection, full pass and explicit weights), every
    answer equal to the brute force and in the order asked, each query counted once."""
    dataset = new_dataset(pg_settings)
    rng = np.random.default_rng(25)
    D = 16
    X = np.vstack([smooth(rng, 4000, D), rng.standard_normal((1000, D))])  # narrowed and not narrowed rows
    X[300:340] = X[299]
    ids = add_shapes(pg_settings, dataset, X)
    live = np.ones(len(ids), bool)
    index = projected_index(tmp_path, batch_threads=3)
    qrows = np.concatenate([rng.integers(5000, size=60), np.arange(299, 309)])
    Q = X[qrows]
    for name, wd in weight_kinds(rng, D).items():
        before = index.projected + index.full_passes + index.coded
        with session_scope(pg_settings) as session:
            answers, _ = index.search(session, dataset, "NNTEST", D, Q, wd, 12, [ids[r] for r in qrows],
                                      reuse=name != "explicit")
        assert len(answers) == len(qrows)
        for j, ans in enumerate(answers):
            rows, d = reference(X, live, Q[j], wd, 12, qrows[j])
            assert ans.mesh_ids == [ids[r] for r in rows], (name, j)
            np.testing.assert_allclose(ans.distances, d, rtol=1e-12, atol=1e-15)
        assert index.projected + index.full_passes + index.coded == before + len(qrows)
    assert index._pool is not None and index._pool._max_workers == 2  # noqa: SLF001 - the parts ran in the pool
    index.close()


def test_a_full_pass_divided_by_rows_answers_exactly(pg_settings, tmp_path, monkeypatch):
    """One query's full float32 pass over row ranges in 3 threads (the threshold lowered so that 6,000 rows
    split, small blocks so that each range holds several): exact with ties across range edges and deleted rows."""
    monkeypatch.setattr(nn.passes, "ROW_SPLIT_MIN_ROWS", 1000)
    monkeypatch.setattr(nn.passes, "FUSED_BLOCK_ROWS", 256)
    dataset = new_dataset(pg_settings)
    rng = np.random.default_rng(26)
    D = 16
    X = rng.standard_normal((6000, D))
    X[1990:2010] = X[1989]  # 21 equal rows across the first range edge (rows 1,792 / 3,840 at 3 parts)
    X[3830:3850] = X[1989]
    ids = add_shapes(pg_settings, dataset, X)
    delete_shapes(pg_settings, ids[1995:1998])
    live = np.ones(len(ids), bool)
    live[1995:1998] = False
    index = projected_index(tmp_path, batch_threads=3)
    for name, wd in weight_kinds(rng, D).items():
        for qrow in (1989, 0, 5999, int(rng.integers(6000))):
            with session_scope(pg_settings) as session:
                (ans,), _ = index.search(session, dataset, "NNTEST", D, X[qrow][None], wd, 30, None, reuse=False)
            rows, d = reference(X, live, X[qrow], wd, 30)
            assert ans.mesh_ids == [ids[r] for r in rows], (name, qrow)
            np.testing.assert_allclose(ans.distances, d, rtol=1e-12, atol=1e-15)
    assert index.full_passes >= 12 and index._pool is not None  # noqa: SLF001 - the ranges ran in the pool
    index.close()


def test_ties_exactly_at_the_threshold_with_different_projections(pg_settings, tmp_path):
    dataset = new_dataset(pg_settings)
    """Signed permutations of one integer vector are all exactly as far from q = 0 (uniform weights) but project
    anywhere: every one of them is at the k-th distance and must be ranked by position."""
    rng = np.random.default_rng(22)
    D = 16
    base = np.arange(1, D + 1, dtype=np.float64)
    ring = np.array([rng.permutation(base) * rng.choice([-1.0, 1.0], D) for _ in range(300)])
    near = rng.integers(-3, 4, (8, D)).astype(np.float64)  # 8 closer rows, then 300 tied rows
    far = rng.standard_normal((3000, D)) * 40
    X = np.vstack([far[:1500], ring[:150], near, far[1500:], ring[150:]])
    ids = add_shapes(pg_settings, dataset, X)
    live = np.ones(len(ids), bool)
    index = projected_index(tmp_path)
    wd = np.ones(D)
    (ans,) = search(index, pg_settings, dataset, X, np.zeros((1, D)), wd, 20)
    rows, d = reference(X, live, np.zeros(D), wd, 20)
    assert ans.mesh_ids == [ids[r] for r in rows]
    assert len(set(d[8:])) == 1 and ans.distances[8:] == list(d[8:])  # 12 of the 300 ties, by position
    assert index.projected == 1 and index.full_passes == 0


@pytest.mark.parametrize("mode", ["coded", "disabled", "loading"])
def test_isotropic_data_falls_back_to_the_codes_or_the_full_pass_exactly(pg_settings, tmp_path, monkeypatch, mode):
    """No structure: 16 of 64 principal axes bound little, the filter would keep most rows and gives up; the
    queries then take the pass over the int8 codes (or, with it disabled or its kernels still loading in the
    background, the full float32 pass), exactly."""
    coded = mode == "coded"
    if coded:
        kernel(wait=True)
    elif mode == "disabled":
        monkeypatch.setattr(nn.passes, "CODED_MAX_QUERIES", 0)
    else:
        monkeypatch.setattr(nn.passes, "kernel", lambda: None)
    dataset = new_dataset(pg_settings)
    rng = np.random.default_rng(23)
    D = 64
    X = rng.standard_normal((6000, D))
    X[10:20] = X[9]  # ties, ranked by position
    ids = add_shapes(pg_settings, dataset, X)
    live = np.ones(len(ids), bool)
    index = projected_index(tmp_path)
    wd = np.ones(D)
    Q = np.vstack([rng.standard_normal((3, D)), X[9:10] + 1e-9])
    answers = [search(index, pg_settings, dataset, X, Q[j:j + 1], wd, 10)[0] for j in range(Q.shape[0])]
    # the first query's fall-back is not yet a pattern (CODED_MIN_FALLBACK): the full pass; the next ones the codes
    assert (index.coded >= 2 and index.full_passes == 1) if coded else (index.coded == 0 and index.full_passes >= 1)
    for j, ans in enumerate(answers):
        rows, d = reference(X, live, Q[j], wd, 10)
        assert ans.mesh_ids == [ids[r] for r in rows]
        np.testing.assert_allclose(ans.distances, d, rtol=1e-12, atol=1e-15)


def test_projection_follows_growth_and_shrinkage(pg_settings, tmp_path):
    dataset = new_dataset(pg_settings)
    rng = np.random.default_rng(24)
    D = 12
    X = smooth(rng, 3000, D)
    ids = add_shapes(pg_settings, dataset, X)
    live = np.ones(len(ids), bool)
    a, b = projected_index(tmp_path), projected_index(tmp_path)  # two processes, one file
    wd = weight_kinds(rng, D)["saliency"]
    for step in range(4):
        index = (a, b)[step % 2]
        q = X[int(rng.integers(len(X)))] + 1e-5
        new = np.vstack([q + 1e-7 * rng.standard_normal(D), smooth(rng, 40, D)])  # a new nearest shape
        ids += add_shapes(pg_settings, dataset, new, prefix=f"g{step}-")
        X = np.vstack([X, new])
        live = np.append(live, np.ones(len(new), bool))
        (ans,) = search(index, pg_settings, dataset, X, q[None], wd, 10)
        assert ans.mesh_ids[0] == ids[len(X) - len(new)]
        gone = [ids.index(m) for m in ans.mesh_ids[:4]]
        delete_shapes(pg_settings, [ids[g] for g in gone])
        live[gone] = False
        for other in (a, b):
            (ans,) = search(other, pg_settings, dataset, X, q[None], wd, 10)
            rows, _ = reference(X, live, q, wd, 10)
            assert ans.mesh_ids == [ids[r] for r in rows]
    assert len(list(tmp_path.glob("*.proj"))) == 1 and a.builds + b.builds == 1
    assert a.projected + b.projected == 12 and a.full_passes + b.full_passes == 0


def test_projection_margin_holds_row_by_row_on_adversarial_norms(tmp_path):
    """g(x) <= thr(d(x)) for every row (so no row within tau is ever dropped): rows of norms 1e-6 .. 1e6, a large
    common offset, near-duplicates of the query and zero weights."""
    rng = np.random.default_rng(25)
    D, n = 32, 20000
    X = rng.standard_normal((n, D)) * rng.choice([1e-6, 1e-3, 1.0, 1e3, 1e6], (n, 1)) + 5e3
    X[::9] = X[4] + 1e-6 * rng.standard_normal((len(X[::9]), D))
    path = tmp_path / "m.idx"
    nn.create_file(path, D, n, 1, 0)
    m = nn.SharedMatrix(path)
    m.write_rows(0, np.arange(1, n + 1), np.arange(1, n + 1), np.arange(n), X)
    m.header[nn.H_N] = n
    for wd in (np.ones(D), rng.uniform(0, 3, D) * (rng.random(D) > 0.3)):
        for f in tmp_path.glob("*.proj"):
            f.unlink()
        proj_path = tmp_path / "w.proj"
        nn.create_projection(proj_path, m, wd, n)
        p = nn.Projection(proj_path)
        Q = np.vstack([X[4] + 1e-7, X[5], rng.standard_normal(D) * 1e3])
        operand, qn, delta, E = p.query(Q)
        g = (operand.T @ p.PT[:, :n]).astype(np.float64)
        s = float(p.meta[nn.P_S])
        for j in range(Q.shape[0]):
            d = nn.exact_distances(Q[j:j + 1], X, wd)[0]
            thr = (s * np.sqrt(d * (1 + 1e-12)) + delta[j]) ** 2 + E[j] - qn[j]
            assert np.all(g[j] <= np.nextafter(thr.astype(np.float32), np.float32(np.inf)))
        p.close()
    m.close()


def test_code_bounds_hold_row_by_row_on_adversarial_norms_and_clipped_rows(tmp_path):
    """L <= d <= U of the int8 codes (service/neighbors/codes.py) for every row, and the compiled pass keeps every
    row with L <= tau: rows of norms 1e-6 .. 1e6 around a large common offset, near-duplicates of the query, zero
    weights, and rows appended after the scale was fixed that lie far outside it (clipped codes)."""
    kernel(wait=True)
    rng = np.random.default_rng(31)
    D, n, extra = 32, 20000, 500
    X = rng.standard_normal((n + extra, D)) * rng.choice([1e-6, 1e-3, 1.0, 1e3, 1e6], (n + extra, 1)) + 5e3
    X[:n:9] = X[4] + 1e-6 * rng.standard_normal((len(X[:n:9]), D))
    X[n:] = 1e9 * rng.standard_normal((extra, D))  # beyond every sampled row: clipped
    path = tmp_path / "m.idx"
    nn.create_file(path, D, n + extra, 1, 0)
    m = nn.SharedMatrix(path)
    m.write_rows(0, np.arange(1, n + extra + 1), np.arange(1, n + extra + 1), np.arange(n + extra), X)
    m.header[nn.H_N] = n
    X64 = m.read_rows64(np.arange(n + extra))
    for wd in (np.ones(D), rng.uniform(0, 3, D) * (rng.random(D) > 0.3)):
        proj_path = tmp_path / f"w{int(wd.sum())}.proj"
        nn.create_projection(proj_path, m, wd, n)
        p = nn.Projection(proj_path)
        p.write(m.X32[n:n + extra], n)
        assert np.abs(p.codes[n:n + extra]).max() == 127
        for q in (X[4] + 1e-7, X[5], rng.standard_normal(D) * 1e3, X[n + 3] * 1.001):
            cq = CodedQuery(p.mu, p.sw, p.scale, q)
            low, up = cq.bounds(p.codes, p.cinfo, np.arange(n + extra))
            d = nn.exact_distances(q[None], X64, wd)[0]
            assert np.all(low <= d) and np.all(d <= up)
            for tau in (np.min(d) * 1.5, np.median(d), np.inf):
                kept = cq.scan(p.codes, p.cinfo, m.alive, tau, 0, n + extra, n + extra)
                assert set(np.flatnonzero(low <= tau)) <= set(kept.tolist())
            assert cq.scan(p.codes, p.cinfo, m.alive, np.inf, 0, n + extra, 10) is None  # over the limit
        p.close()
    m.close()


@pytest.mark.parametrize("coded", [True, False])
def test_a_weight_vector_that_keeps_falling_back_skips_the_filter_and_stays_exact(pg_settings, tmp_path,
                                                                                   monkeypatch, coded):
    """Structureless rows (i.i.d. Gaussian in 64 dimensions): after a few
    queries fall back, the weight vector goes straight to the pass over its int8 codes (``coded``; else the full
    pass with its stored norms) (every 16th request tries the filter again); answers stay exact across appended
    and deleted rows, in batches and split row ranges too."""
    monkeypatch.setattr(nn.passes, "ROW_SPLIT_MIN_ROWS", 1000)
    monkeypatch.setattr(nn.passes, "NORMS_BLOCK_ROWS", 512)
    monkeypatch.setattr(nn.passes, "CODED_BLOCK_ROWS", 512)
    if coded:
        kernel(wait=True)
    else:
        monkeypatch.setattr(nn.passes, "CODED_MAX_QUERIES", 0)
    monkeypatch.setattr(nn.passes, "PROJ_MIN_LIMIT", 0)  # give up beyond n / 8 rows, as at 1M
    dataset = new_dataset(pg_settings)
    rng = np.random.default_rng(27)
    D = 64

    def rows(n):
        return rng.standard_normal((n, D))

    X = rows(6000)
    X[3000:3030] = X[2999]  # ties across the split edge, ranked by position
    ids = add_shapes(pg_settings, dataset, X)
    live = np.ones(len(ids), bool)
    index = projected_index(tmp_path, batch_threads=2)
    for name, wd in weight_kinds(rng, D).items():
        if name == "explicit":
            continue
        for step in range(40):
            if step in (20, 30):  # new rows (their norms are computed on the next full pass), then deletions
                new = rows(100)
                ids += add_shapes(pg_settings, dataset, new, prefix=f"{name}{step}-")
                X = np.vstack([X, new])
                live = np.append(live, np.ones(len(new), bool))
                gone = list(rng.choice(np.flatnonzero(live), 50, replace=False))
                gone += [3005] if live[3005] and 3005 not in gone else []
                delete_shapes(pg_settings, [ids[g] for g in gone])
                live[gone] = False
            qrow = 2999 if step % 10 == 0 else int(rng.integers(len(X)))
            (ans,) = search(index, pg_settings, dataset, X, X[qrow][None], wd, 10)
            ref, d = reference(X, live, X[qrow], wd, 10)
            assert ans.mesh_ids == [ids[r] for r in ref], (name, step)
            np.testing.assert_allclose(ans.distances, d, rtol=1e-12, atol=1e-15)
        Q = X[rng.integers(len(X), size=40)] + 0.01
        for j, ans in enumerate(search(index, pg_settings, dataset, X, Q, wd, 10)):
            ref, _ = reference(X, live, Q[j], wd, 10)
            assert ans.mesh_ids == [ids[r] for r in ref], (name, j)
    assert index.projected <= 10 and 2 * 30 <= index.filter_skipped < 2 * 41, (index.projected, index.filter_skipped)
    assert (index.coded >= 2 * 30) if coded else (index.coded == 0), (index.coded, index.full_passes)
    index.close()


def test_replicated_rows_far_from_the_origin_read_few_float64_rows_and_stay_exact(pg_settings, tmp_path,
                                                                                  monkeypatch):
    """100 jittered copies of each of 30 shapes around 1e3 (a real collection replicated): the float32 pass's
    a -+ E is relative to the norms (~1e7 here) and keeps every copy; the float32 rows' own bounds (relative to the
    distance) leave about k for the float64 re-rank. Jitter 1e-2 (well apart) and 3e-5 (within a few float32
    roundings of 1e3: the bounds must widen, not cut), and exact duplicates (ties by position)."""
    dataset = new_dataset(pg_settings)
    rng = np.random.default_rng(29)
    D, copies = 16, 100
    base = 1e3 + smooth(rng, 30, D)
    X = np.repeat(base, copies, axis=0)
    X[:1500] += 1e-2 * rng.standard_normal((1500, D))
    X[1500:] += 3e-5 * rng.standard_normal((1500, D))
    X[40:45] = X[39]
    X[1540:1545] = X[1539]
    ids = add_shapes(pg_settings, dataset, X)
    live = np.ones(len(ids), bool)
    read = []
    original = nn.SharedMatrix.read_rows64
    monkeypatch.setattr(nn.SharedMatrix, "read_rows64", lambda self, rows: read.append(len(rows))
                        or original(self, rows))
    index = projected_index(tmp_path)
    for name, wd in weight_kinds(rng, D).items():
        for qrow in (39, 42, 0, 777, 1539, 1541, 2999, int(rng.integers(3000))):
            read.clear()
            (ans,) = index_search(index, pg_settings, dataset, X, X[qrow][None], wd, 10, [ids[qrow]], name)
            rows, d = reference(X, live, X[qrow], wd, 10, qrow)
            assert ans.mesh_ids == [ids[r] for r in rows], (name, qrow)
            np.testing.assert_allclose(ans.distances, d, rtol=1e-12, atol=1e-15)
            if qrow < 1500:  # the copies are far apart next to float32's resolution: about k rows re-ranked
                assert sum(read) <= 20, (name, qrow, read)


def index_search(index, settings, dataset_id, X, Q, wd, k, exclude, name):
    with session_scope(settings) as session:
        return index.search(session, dataset_id, "NNTEST", X.shape[1], Q, wd, k, exclude,
                            reuse=name != "explicit")[0]
