"""AnalysisRequest: one statement of an analysis' parameters, their defaults and their checks, read by the CLI, the
API schema, scalescope.audit and the analysis job."""

from __future__ import annotations

import inspect
from types import SimpleNamespace

import numpy as np
import pytest

from service.analysis.request import DEFAULT_EXACT_BUDGET, DEFAULTS, FIELDS, AnalysisRequest
from service.descriptors import DEFAULT_DESCRIPTORS
from service.errors import AnalysisError


def test_a_default_request_stores_the_document_it_always_did():
    assert AnalysisRequest().to_params() == {"K": 100, "T": 32, "hks_c": "4pi2", "seed": 0, "n_random": 50,
                                             "n_boot": 1000, "use_finished": False}
    assert DEFAULTS == AnalysisRequest() and DEFAULTS.names == tuple(DEFAULT_DESCRIPTORS)
    assert DEFAULTS.budget == DEFAULT_EXACT_BUDGET


def test_to_params_and_from_params_round_trip():
    request = AnalysisRequest(K=50, T=16, descriptors=["SIHKS", "WKS"], primary="SIHKS", exact_budget=1e6,
                              laplacian="robust", n_boot=0, seed=np.int64(3))
    doc = request.to_params()
    assert doc["descriptors"] == ["SIHKS", "WKS"] and doc["laplacian"] == "robust" and doc["seed"] == 3
    assert type(doc["seed"]) is int and AnalysisRequest.from_params(doc) == request
    assert AnalysisRequest.from_params({"K": 100, "T": 32}) == AnalysisRequest()  # a row stored before n_boot


def test_create_takes_the_servers_grid_and_none_as_the_default():
    settings = SimpleNamespace(k=60, t=20)
    request = AnalysisRequest.create(settings, seed=None, descriptors=[], exact_budget=None)
    assert (request.K, request.T, request.seed, request.descriptors) == (60, 20, 0, None)
    assert AnalysisRequest.create(settings, K=100).K == 100
    with pytest.raises(AnalysisError, match="unknown analysis parameter"):
        AnalysisRequest.create(nope=1)


def test_a_primary_alone_names_the_default_descriptors():
    request = AnalysisRequest(primary="HKS")
    assert request.descriptors == tuple(DEFAULT_DESCRIPTORS)
    with pytest.raises(AnalysisError, match="primary 'X' is not among the descriptors"):
        AnalysisRequest(descriptors=["HKS"], primary="X")


@pytest.mark.parametrize("options", [
    {"K": 0}, {"T": -1}, {"K": 2.5}, {"seed": -1}, {"n_random": True}, {"n_boot": 5}, {"n_boot": -1},
    {"hks_c": "pi"}, {"use_finished": 1}, {"exact_budget": 0}, {"descriptors": "HKS"}, {"descriptors": [""]},
])
def test_invalid_parameters_are_refused(options):
    with pytest.raises(AnalysisError):
        AnalysisRequest(**options)


def test_the_shells_show_the_requests_defaults():
    from api.schemas import AnalysisCreate
    from cli import cli
    from scalescope._audit import audit
    from service.analysis.suite import run_suite

    analyze = {p.name: p.default for p in cli.commands["analyze"].params}
    for name in ("hks_c", "seed", "n_random", "n_boot"):
        assert analyze[name] == getattr(DEFAULTS, name), name
    reproduce = {p.name: p.default for p in cli.commands["reproduce"].params}
    assert (reproduce["K"], reproduce["T"]) == (DEFAULTS.K, DEFAULTS.T)
    fields = AnalysisCreate().fields
    for name in ("hks_c", "seed", "n_random", "n_boot", "use_finished", "laplacian"):
        assert fields[name].load_default == getattr(DEFAULTS, name), name
    for function in (audit, run_suite):
        params = inspect.signature(function).parameters
        for name in ("K", "hks_c", "seed", "n_random", "n_boot"):
            assert params[name].default == getattr(DEFAULTS, name), (function.__name__, name)
    assert set(DEFAULTS.suite_options()) <= set(inspect.signature(run_suite).parameters)
    assert set(FIELDS) >= set(AnalysisCreate().fields) - {"descriptor"}
