"""Small constructed collections for the analysis tests (class structure plus noise, deterministic)."""

from __future__ import annotations

import numpy as np

from service.analysis import Collection, descriptor_key


def make_collection(n_classes: int = 5, per_class: int = 6, T: int = 6, seed: int = 0, noise: float = 0.6,
                    grid=((100, None),)) -> Collection:
    """Classes of ``per_class`` noisy copies of a random centre; unit-norm (N, 2T) HKS and WKS descriptors."""
    rng = np.random.default_rng(seed)
    labels = np.repeat([f"class{k}" for k in range(n_classes)], per_class)
    descriptors = {}
    for kind in ("HKS", "WKS"):
        for K, t in grid:
            t = t or T
            centres = np.abs(rng.normal(size=(n_classes, 2 * t)))
            X = np.abs(centres[np.repeat(np.arange(n_classes), per_class)]
                       + noise * rng.normal(size=(labels.size, 2 * t)))
            descriptors[descriptor_key(kind, K, t)] = X / np.linalg.norm(X, axis=1, keepdims=True)
    return Collection([f"shape{i}" for i in range(labels.size)], labels, descriptors)


def masked(X: np.ndarray, drop) -> np.ndarray:
    """Descriptors with dims i and T + i of every scale i in ``drop`` zeroed (no renormalisation)."""
    T = X.shape[1] // 2
    out = X.copy()
    for i in drop:
        out[:, [i, T + i]] = 0.0
    return out


# ---- tests of the Collection itself (the helpers above are shared with the other analysis tests) -------------

import pytest  # noqa: E402

from service.errors import AnalysisError  # noqa: E402


def test_folds_are_class_balanced_and_follow_dataset_order():
    coll = make_collection(n_classes=3, per_class=7, T=4)
    folds = coll.folds(3)
    for k in range(3):
        counts = np.bincount(folds[coll.codes == k], minlength=3)
        assert counts.max() - counts.min() <= 1  # 7 members: 3, 2, 2
    # Interleaved labels: the index within class counts in dataset order, not row blocks.
    inter = Collection(list("abcdef"), np.array(["x", "y", "x", "y", "x", "y"]), {"k": np.eye(6)})
    np.testing.assert_array_equal(inter.folds(3), [0, 0, 1, 1, 2, 2])
    # An explicit order (e.g. upload order) reverses the within-class index.
    rev = Collection(list("abcdef"), np.array(["x", "y", "x", "y", "x", "y"]), {"k": np.eye(6)},
                     order=np.arange(6)[::-1])
    np.testing.assert_array_equal(rev.folds(3), [2, 2, 1, 1, 0, 0])


def test_collection_rejects_bad_input():
    with pytest.raises(AnalysisError, match="labels"):
        Collection(["a", "b"], np.array(["x"]), {"k": np.ones((2, 4))})
    with pytest.raises(AnalysisError, match="NaN"):
        Collection(["a", "b"], np.array(["x", "y"]), {"k": np.array([[np.nan, 1.0], [1.0, 1.0]])})
    with pytest.raises(AnalysisError, match="shape"):
        Collection(["a", "b"], np.array(["x", "y"]), {"k": np.ones((3, 4))})
    coll = make_collection(n_classes=2, per_class=2, T=4)
    with pytest.raises(AnalysisError, match="WKS/K50/T4/sigma=paper"):
        coll.get("WKS", 50, 4)
