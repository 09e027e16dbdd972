"""Pure parts of the API: the k-NN selection, saliency weights, the sliding-window limiter, the id converter."""

from __future__ import annotations

import numpy as np
import pytest

from api.auth import MemoryRateLimiter
from api.neighbors import rank, saliency_weights


@pytest.mark.parametrize("k", [1, 3, 10, 50])
def test_rank_equals_a_stable_full_sort_even_with_ties(k):
    rng = np.random.default_rng(k)
    d = rng.integers(0, 6, size=50).astype(float)  # many exact ties
    np.testing.assert_array_equal(rank(d, k), np.argsort(d, kind="stable")[:k])


def test_rank_caps_k_at_the_collection():
    assert rank(np.array([2.0, 1.0]), 10).tolist() == [1, 0]
    assert rank(np.array([]), 3).size == 0


def test_saliency_weights_clip_negatives_and_normalise():
    w = saliency_weights([0.2, -0.1, 0.0, 0.6, float("nan")])
    np.testing.assert_allclose(w, [0.25, 0.0, 0.0, 0.75, 0.0])
    with pytest.raises(ValueError):
        saliency_weights([-1.0, 0.0])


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
