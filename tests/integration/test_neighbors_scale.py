"""Exact neighbours at any weight scale and at large descriptor magnitudes (issue 28): the index ranks with weights
normalised by a power of two and huge values scaled down, so answers equal a float64 brute force in the
original scale; distances that would not fit a float64 are refused (422 ``distance_out_of_range``), never
answered as Infinity."""

from __future__ import annotations

import numpy as np
import pytest

from service import neighbors as nn
from service.errors import DistanceRangeError
from service.storage import repository as repo
from service.storage.db import session_scope
from tests.helpers import unique_name
from tests.neighbor_data import add_shapes

pytestmark = pytest.mark.services


def new_dataset(settings) -> int:
    with session_scope(settings) as session:
        return repo.get_or_create_dataset(session, unique_name("nnscale")).id


def brute(X, q, wd, k, exclude=None):
    """float64 in the original scale: (rows, distances) by (distance, position)."""
    rows = np.arange(X.shape[0]) if exclude is None else np.delete(np.arange(X.shape[0]), exclude)
    with np.errstate(over="ignore"):
        d = (np.square(X[rows] - q) * wd).sum(axis=1)
    order = np.lexsort((rows, d))[:k]
    return rows[order], d[order]


def search(index, settings, dataset, D, Q, wd, k, exclude=None, reuse=False):
    with session_scope(settings) as session:
        return index.search(session, dataset, "NNTEST", D, Q, wd, k, exclude, reuse=reuse)[0]


def check(index, settings, dataset, X, ids, Q, wd, k, reuse, what):
    answers = search(index, settings, dataset, X.shape[1], Q, wd, k, reuse=reuse)
    for j, ans in enumerate(answers):
        rows, d = brute(X, Q[j], wd, k)
        assert ans.mesh_ids == [ids[r] for r in rows], (what, j)
        np.testing.assert_allclose(ans.distances, d, rtol=1e-12, atol=0, err_msg=str(what))
        assert all(np.isfinite(ans.distances))


def test_answers_equal_the_float64_brute_force_for_weights_from_1e_minus_30_to_1e30(pg_settings, tmp_path):
    dataset = new_dataset(pg_settings)
    rng = np.random.default_rng(281)
    D = 16
    X = rng.standard_normal((3000, D)) * rng.uniform(0.1, 10, D)
    X[100:140] = X[99]  # ties: decided by position at every scale
    ids = add_shapes(pg_settings, dataset, X)
    index = nn.NeighborIndex(tmp_path, 1 << 32, projection_min_rows=0, batch_threads=2)
    base = rng.uniform(0.2, 1, D)
    for exponent in (-30, -20, -10, -3, 0, 3, 10, 20, 30, 38, 39, 100):
        for reuse in (False, True):
            wd = base * 10.0**exponent
            Q = np.vstack([X[99], X[rng.integers(3000, size=3)] + 1e-3, rng.standard_normal(D)])
            check(index, pg_settings, dataset, X, ids, Q, wd, 12, reuse, (exponent, reuse))
            check(index, pg_settings, dataset, X, ids, np.tile(Q, (8, 1)), wd, 12, reuse, (exponent, reuse, "batch"))
    # weights that differ by up to 60 orders of magnitude within one vector (tiny ones below float32's range once
    # normalised: the float64 path answers)
    for trial in range(6):
        wd = 10.0 ** rng.uniform(-30, 30, D)
        wd[rng.integers(D)] = 0.0
        Q = np.vstack([X[rng.integers(3000, size=2)], X[99]])
        check(index, pg_settings, dataset, X, ids, Q, wd, 10, bool(trial % 2), ("mixed", trial))
    index.close()


def test_uniform_weights_of_1e39_on_an_imported_set_answer_every_true_neighbour(pg_settings, tmp_path):
    """The issue's cases: 1e39 answered [] and 1e38 left true neighbours out (float32 overflow)."""
    dataset = new_dataset(pg_settings)
    rng = np.random.default_rng(282)
    D = 8
    X = rng.uniform(-5, 5, (500, D))
    ids = add_shapes(pg_settings, dataset, X)
    index = nn.NeighborIndex(tmp_path, 1 << 32)
    for w in (1e38, 1e39, 3e300):
        wd = np.full(D, w)
        with session_scope(pg_settings) as session:
            (ans,), _ = index.search(session, dataset, "NNTEST", D, X[7][None], wd, 9, [ids[7]])
        rows, d = brute(X, X[7], wd, 9, exclude=7)
        assert ans.mesh_ids == [ids[r] for r in rows], w
        np.testing.assert_allclose(ans.distances, d, rtol=1e-12)


def test_large_magnitude_values_are_ranked_exactly_or_refused(pg_settings, tmp_path):
    dataset = new_dataset(pg_settings)
    rng = np.random.default_rng(283)
    D = 6
    near = rng.standard_normal((300, D))
    huge = 3e153 + rng.standard_normal((300, D)) * 1e150  # squares overflow, differences do not
    extreme = np.full((5, D), 1e308) * rng.choice([-1.0, 1.0], (5, D))
    X = np.vstack([near, huge, extreme])
    ids = add_shapes(pg_settings, dataset, X)
    index = nn.NeighborIndex(tmp_path, 1 << 32)
    wd = rng.uniform(0.5, 2, D)
    for qrow in (3, 120, 299):  # ordinary rows: their neighbours are ordinary and finite
        check(index, pg_settings, dataset, X, ids, X[qrow][None], wd, 10, False, qrow)
    for qrow in (300, 450, 599):  # the huge rows: distances ~1e301, finite, exact
        check(index, pg_settings, dataset, X, ids, X[qrow][None], wd, 10, False, qrow)
    check(index, pg_settings, dataset, X, ids, (X[310] + 1e149)[None], wd, 10, True, "near huge")
    for q in (X[600], np.full(D, 1e200), np.full(D, -1e308)):  # nearest distances beyond float64: refused
        with pytest.raises(DistanceRangeError) as err:
            search(index, pg_settings, dataset, D, q[None], wd, 10)
        assert err.value.code == "distance_out_of_range" and err.value.http_status == 422
    index.close()


def test_over_http_extreme_weights_answer_and_overflowing_distances_are_422(client, api_settings):
    """The issue's requests: weights of 1e39 on an imported set (answered [] / partly before), a query vector of
    1e200 (answered "distance": Infinity, not JSON) and imported values near 1e308."""
    import json

    from tests.integration.test_api_neighbors import brute as brute_by_position
    from tests.integration.test_api_neighbors import imported_set, problem

    rng = np.random.default_rng(284)
    dataset_id, ids, X, scales = imported_set(api_settings, rng, n=120)
    positions = np.arange(len(ids))
    for w in ("1e38", "1e39", "1e-30", "1e300"):
        got = client.get(f"/api/v1/meshes/{ids[5]}/neighbors",
                         query_string={"descriptor": "MYDESC", "weights": ",".join([w] * 4), "k": 9})
        assert got.status_code == 200, got.get_data(as_text=True)
        json.loads(got.get_data(as_text=True), parse_constant=lambda c: pytest.fail(f"{c} is not JSON"))
        rows, d = brute_by_position(X, positions, X[5], np.full(X.shape[1], float(w)), 9, exclude=5)
        neighbors = got.get_json()["neighbors"]
        assert [n["id"] for n in neighbors] == [ids[r] for r in rows], w
        np.testing.assert_allclose([n["distance"] for n in neighbors], d, rtol=1e-12)
    url = f"/api/v1/datasets/{dataset_id}/neighbors"
    body = {"descriptor": "MYDESC", "k": 5, "queries": [{"vector": [1e200] * X.shape[1]}]}
    problem(client.post(url, json=body), 422, "distance_out_of_range")
    # imported values near 1e308: a query among them is refused, an ordinary one answers finite distances
    from service.storage import repository as repo
    from service.storage.db import session_scope

    Y = np.vstack([rng.standard_normal((40, 6)), np.full((3, 6), 1.7e308) * rng.choice([-1.0, 1.0], (3, 6))])
    names = [f"big{i}" for i in range(Y.shape[0])]
    with session_scope(api_settings) as session:
        dataset = repo.get_or_create_dataset(session, unique_name("nnbig"))
        repo.import_descriptor_set(session, dataset, "BIG", names, ["c"] * len(names), Y, np.arange(6) % 3)
        big_id = dataset.id
    url = f"/api/v1/datasets/{big_id}/neighbors"
    problem(client.post(url, json={"descriptor": "BIG", "k": 3, "queries": [{"vector": list(Y[41])}]}), 422,
            "distance_out_of_range")
    got = client.post(url, json={"descriptor": "BIG", "k": 3, "queries": [{"vector": list(Y[0])}]})
    assert got.status_code == 200, got.get_data(as_text=True)
    assert all(np.isfinite(n["distance"]) for n in got.get_json()["results"][0]["neighbors"])
