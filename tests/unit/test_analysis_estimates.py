"""Interactions and Shapley above the exact budget: a seeded query sample, standard errors in ``estimates``,
values within their error bars of the exact ones, and the report saying "estimated from n of N queries"."""

from __future__ import annotations

import numpy as np

from service.analysis.suite import run_suite
from service.report.markdown import beyond_the_paper
from tests.unit.test_analysis_data import make_collection

T = 6


def test_budgeted_studies_are_sampled_estimates_with_error_bars():
    coll = make_collection(n_classes=8, per_class=12, T=T, seed=11, noise=0.9)
    N = len(coll)
    exact = run_suite(coll, T=T, n_random=3, n_shapley=40).doc
    n_pairs = T * (T - 1) // 2
    budget = 30 * n_pairs * N  # room for 30 of the 96 queries
    est = run_suite(coll, T=T, n_random=3, n_shapley=40, exact_budget=budget).doc
    again = run_suite(coll, T=T, n_random=3, n_shapley=40, exact_budget=budget).doc
    assert exact["estimates"] == {}
    assert set(est["estimates"]) == {"interactions.WKS", "shapley.WKS"}
    assert est["interactions"] == again["interactions"] and est["shapley"] == again["shapley"]  # seeded
    ie = est["estimates"]["interactions.WKS"]
    assert ie["n_queries"] == 30 and ie["N"] == N
    se = np.array(ie["matrix"])
    assert se.shape == (T, T) and np.all(se[~np.eye(T, dtype=bool)] > 0) and np.all(np.diag(se) == 0)
    M_est, M_exact = np.array(est["interactions"]["WKS"]["matrix"]), np.array(exact["interactions"]["WKS"]["matrix"])
    off = ~np.eye(T, dtype=bool)
    assert np.mean(np.abs(M_est - M_exact)[off] <= 3 * se[off]) >= 0.9  # error bars that mean something
    assert not np.allclose(M_est, M_exact)  # really a sample
    se_drop = np.array(ie["pair_drop"])
    assert se_drop.shape == (T, T)
    sh = est["estimates"]["shapley.WKS"]
    assert 0 < sh["n_queries"] < N and len(sh["values"]) == T
    phi_est, phi = np.array(est["shapley"]["WKS"]["values"]), np.array(exact["shapley"]["WKS"]["values"])
    assert np.all(np.abs(phi_est - phi) <= 4 * np.array(sh["values"]) + 1e-9)
    assert np.all(np.array(sh["values"]) >= np.array(est["shapley"]["WKS"]["stderr"]))  # adds query sampling
    # Efficiency still holds exactly on the sample
    assert abs(est["shapley"]["WKS"]["sum_check"]) < 1e-12
    text = "\n".join(beyond_the_paper(est))
    assert f"estimated from 30 of {N} queries" in text and f"estimated from {sh['n_queries']} of {N} queries" in text
    assert "±" in text
    assert "estimated from" not in "\n".join(beyond_the_paper(exact))
