"""Pure parts of the API: the k-NN selection, saliency weights, the sliding-window limiter, the id converter."""

from __future__ import annotations

import numpy as np
import pytest

from api.auth import MemoryRateLimiter
from api.neighbors import saliency_weights
from service.neighbors import brute_force


@pytest.mark.parametrize("k", [1, 3, 10, 50])
def test_brute_force_reference_equals_a_stable_full_sort_even_with_ties(k):
    rng = np.random.default_rng(k)
    X = rng.integers(0, 3, size=(50, 2)).astype(float)  # many exact ties
    positions = rng.permutation(50)
    rows, d = brute_force(np.zeros((1, 2)), X, positions, np.ones(2), k)
    full = (X**2).sum(axis=1)
    expected = np.lexsort((positions, full))[:k]
    np.testing.assert_array_equal(rows[0], expected)
    np.testing.assert_array_equal(d[0], full[expected])
    assert brute_force(np.zeros((1, 2)), X[:2], positions[:2], np.ones(2), 10)[0].shape == (1, 2)


def test_rate_state_reports_remaining_and_reset():
    limiter = MemoryRateLimiter(3, window=60)
    first = limiter.check("a", 2)
    assert first.allowed and first.remaining == 1 and first.limit == 3 and 59 < first.reset <= 60
    refused = limiter.check("a", 2)
    assert not refused.allowed and refused.remaining == 1 and refused.retry_after >= 59
    assert limiter.check("a", 1).remaining == 0 and limiter.check("b", 1).remaining == 2


def test_saliency_weights_clip_negatives_and_normalise():
    w = saliency_weights([0.2, -0.1, 0.0, 0.6, float("nan")])
    np.testing.assert_allclose(w, [0.25, 0.0, 0.0, 0.75, 0.0])
    # no positive scale: uniform 1/S, as the analysis weights its "saliency-weighted" retrieval (one rule, one
    # function: the API answered 409 saliency_not_positive here before)
    np.testing.assert_allclose(saliency_weights([-1.0, 0.0]), [0.5, 0.5])


def test_memory_rate_limiter_is_a_sliding_window(monkeypatch):
    now = [1000.0]
    monkeypatch.setattr("api.auth.time.monotonic", lambda: now[0])
    limiter = MemoryRateLimiter(limit=3, window=60)
    assert limiter.hit("a", 2) is None and limiter.hit("a") is None
    wait = limiter.hit("a")
    assert wait == pytest.approx(60.0)
    assert limiter.hit("b", 3) is None  # per identity
    now[0] += 30
    assert limiter.hit("a") == pytest.approx(30.0)  # the refused hit was not recorded
    now[0] += 30.5
    assert limiter.hit("a", 3) is None


def test_id_converter_refuses_ids_beyond_32_bits():
    from werkzeug.routing import ValidationError

    from api.openapi import IdConverter

    converter = IdConverter(None)
    assert converter.to_python("2147483647") == 2**31 - 1
    with pytest.raises(ValidationError):
        converter.to_python("2147483648")
