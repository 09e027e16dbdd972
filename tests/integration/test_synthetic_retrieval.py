"""The synthetic benchmark end to end (generate, spectra, WKS, retrieval) on 5 classes x 4 shapes: its retrieval is
neither trivial nor hopeless."""

from __future__ import annotations

import numpy as np
import pytest

from service.datasets import synthetic


def _spectrum_or_skip():
    spectrum_mod = pytest.importorskip("service.spectrum", reason="service.spectrum not available yet")
    from service.mesh import load_mesh

    return spectrum_mod.compute_spectrum, load_mesh


def _brute_force_map(X: np.ndarray, labels: np.ndarray) -> float:
    """Leave-one-out mAP, one query at a time (independent of service.retrieval)."""
    aps = []
    for q in range(len(X)):
        others = np.delete(np.arange(len(X)), q)
        d = ((X[others] - X[q]) ** 2).sum(axis=1)
        relevant = labels[others[np.argsort(d, kind="stable")]] == labels[q]
        hits = np.cumsum(relevant)
        aps.append(np.mean(hits[relevant] / (np.flatnonzero(relevant) + 1)))
    return float(np.mean(aps))


def test_synthetic_retrieval_is_neither_trivial_nor_hopeless(tmp_path):
    # 5 classes x 4 shapes, K = 50: small enough to stay fast; the full 10 x 10 benchmark is reported in the README.
    compute_spectrum, load_mesh = _spectrum_or_skip()
    from service.descriptors import DescriptorParams, global_descriptor

    items = synthetic.generate(tmp_path, n_classes=5, per_class=4, seed=0)
    params = DescriptorParams("WKS", K=50, T=32)
    X = np.array([global_descriptor(compute_spectrum(load_mesh(i.path), 50), params) for i in items])
    labels = np.array([i.label for i in items])
    chance = _brute_force_map(np.random.default_rng(0).random(X.shape), labels)
    score = _brute_force_map(X, labels)
    assert chance < 0.45  # the band below means something only if chance is far below it
    assert 0.5 <= score <= 0.99, score

