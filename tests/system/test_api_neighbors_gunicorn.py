"""Neighbours over HTTP from two gunicorn processes sharing one index file while the dataset grows and shrinks,
every answer compared with the float64 brute force of tests/integration/test_api_neighbors.py."""

from __future__ import annotations

import numpy as np
import pytest
import requests

from bench import faultkit
from tests.helpers import unique_name
from tests.integration.test_api_neighbors import brute
from tests.neighbor_data import add_shapes, delete_shapes

pytestmark = pytest.mark.services


def test_two_gunicorn_processes_share_one_file_while_the_dataset_grows_and_shrinks(celery_env, api_settings,
                                                                                    tmp_path):
    from service.storage import repository as repo
    from service.storage.db import session_scope

    cache_dir = tmp_path / "index"
    port = faultkit.free_port()
    env = {**celery_env.env, "SCALESCOPE_NEIGHBORS_CACHE_DIR": str(cache_dir), "SCALESCOPE_LOG_LEVEL": "WARNING",
           "SCALESCOPE_READ_RATE_PER_MINUTE": "1000000"}
    log_path = tmp_path / "gunicorn.log"
    api = faultkit.gunicorn(env, log_path, port, workers=2, threads=2)
    base = f"http://127.0.0.1:{port}"
    try:
        faultkit.wait_http_ready(api, base)
        rng = np.random.default_rng(8)
        D = 16
        with session_scope(api_settings) as session:
            dataset_id = repo.get_or_create_dataset(session, unique_name("nngun")).id
        X = rng.standard_normal((300, D))
        X[20:30] = X[19]
        ids = add_shapes(api_settings, dataset_id, X)
        with session_scope(api_settings) as session:  # a descriptor set row so that ?descriptor=NNTEST resolves
            from service.storage.models import DescriptorSet

            session.add(DescriptorSet(dataset_id=dataset_id, name="NNTEST", source="import", n_shapes=300,
                                      n_dims=D, n_scales=D // 2, scales=[int(s) for s in np.arange(D) % (D // 2)]))
        live = np.ones(len(ids), bool)
        w = rng.uniform(0, 1, D // 2)
        spec = ",".join(f"{x:.6f}" for x in w)
        wd = np.array([float(f"{x:.6f}") for x in w])[np.arange(D) % (D // 2)]

        def check_all(rounds=6):
            rows_live = np.flatnonzero(live)
            for i in range(rounds):
                row = int(rows_live[(7 * i) % rows_live.size])
                got = requests.get(f"{base}/api/v1/meshes/{ids[row]}/neighbors",
                                   params={"descriptor": "NNTEST", "weights": spec, "k": 8}, timeout=30)
                assert got.status_code == 200, got.text
                sub = np.flatnonzero(live)
                rows, d = brute(X[sub], sub, X[row], wd, 8, exclude=int(np.searchsorted(sub, row)))
                assert [n["id"] for n in got.json()["neighbors"]] == [ids[sub[r]] for r in rows]
                np.testing.assert_allclose([n["distance"] for n in got.json()["neighbors"]], d, rtol=1e-12,
                                           atol=1e-15)
                assert got.json()["collection_size"] == int(live.sum())
            batch = requests.post(f"{base}/api/v1/datasets/{dataset_id}/neighbors", timeout=30, json={
                "descriptor": "NNTEST", "weights": spec, "k": 5,
                "queries": [{"vector": X[r].tolist()} for r in sub[:9]]})
            assert batch.status_code == 200, batch.text
            for r, result in zip(sub[:9], batch.json()["results"], strict=False):
                rows, _ = brute(X[sub], sub, X[r], wd, 5)
                assert [n["id"] for n in result["neighbors"]] == [ids[sub[x]] for x in rows]

        check_all()
        for step in range(3):
            X2 = np.vstack([X[19] + 1e-7 * rng.standard_normal(D), rng.standard_normal((20, D))])
            ids += add_shapes(api_settings, dataset_id, X2, prefix=f"g{step}-")
            X = np.vstack([X, X2])
            live = np.append(live, np.ones(X2.shape[0], bool))
            check_all()
            gone = list(rng.choice(np.flatnonzero(live), 6, replace=False)) + [19 + step]
            delete_shapes(api_settings, [ids[g] for g in dict.fromkeys(gone) if live[g]])
            live[gone] = False
            check_all()
        files = [p for p in cache_dir.glob("*.idx")]
        assert len(files) == 1, files  # one file for both processes, appended to, never rebuilt
        assert "Traceback" not in log_path.read_text()
    finally:
        api.stop()
