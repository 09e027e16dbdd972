"""The analysis input: cached global descriptors of a labelled collection, one matrix per descriptor key."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from service.descriptors import DescriptorParams
from service.errors import AnalysisError
from service.retrieval import label_codes


def descriptor_key(kind: str, K: int = 100, T: int = 32, hks_c: str = "4pi2") -> str:
    """The :attr:`DescriptorParams.key` of a descriptor, e.g. ``WKS/K100/T32/sigma=paper``."""
    return DescriptorParams(kind, K, T, hks_c=hks_c).key


@dataclass
class Collection:
    """N labelled shapes with their global descriptors.

    ``names`` (N,) shape names, ``labels`` (N,) class names, ``descriptors``: key -> (N, 2T) float64 (rows in
    dataset order, i.e. ``labels.csv`` order). ``order`` (N,) optional position of each row in dataset order (for
    a stored dataset, the upload order); it defines each shape's index within its class, hence the folds.
    ``scales``: optional descriptor name -> (D,) scale of each dimension (imported descriptors); the built-in
    HKS and WKS use the pooled layout (dimension d belongs to scale d mod T).
    """

    names: list[str]
    labels: np.ndarray
    descriptors: dict[str, np.ndarray]
    order: np.ndarray | None = None
    scales: dict[str, np.ndarray] = field(default_factory=dict)
    codes: np.ndarray = field(init=False, repr=False)
    classes: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.names = [str(n) for n in self.names]
        self.labels = np.asarray([str(x) for x in self.labels])
        n = len(self.names)
        if n < 2:
            raise AnalysisError(f"a collection needs at least 2 shapes, got {n}")
        if self.labels.shape != (n,):
            raise AnalysisError(f"{n} names but {self.labels.shape[0]} labels")
        if not isinstance(self.descriptors, Mapping) or not self.descriptors:
            raise AnalysisError("a collection needs at least one descriptor matrix")
        clean: dict[str, np.ndarray] = {}
        for key, X in self.descriptors.items():
            arr = np.asarray(X, dtype=np.float64)
            if arr.ndim != 2 or arr.shape[0] != n:
                raise AnalysisError(f"descriptors[{key!r}] must be ({n}, D), got shape {arr.shape}")
            if not np.all(np.isfinite(arr)):
                raise AnalysisError(f"descriptors[{key!r}] contains NaN or infinite values")
            clean[str(key)] = arr
        self.descriptors = clean
        if self.order is None:
            self.order = np.arange(n)
        else:
            self.order = np.asarray(self.order)
            if self.order.shape != (n,) or np.unique(self.order).shape[0] != n:
                raise AnalysisError(f"order must hold {n} distinct positions, got shape {self.order.shape}")
        self.codes, self.classes = label_codes(self.labels)

    def __len__(self) -> int:
        return len(self.names)

    def get(self, kind: str, K: int = 100, T: int = 32, hks_c: str = "4pi2") -> np.ndarray:
        """The (N, 2T) matrix of one descriptor; :class:`AnalysisError` naming the key when it is missing."""
        key = descriptor_key(kind, K, T, hks_c)
        if key not in self.descriptors:
            raise AnalysisError(f"the collection has no {key} descriptors (has: {', '.join(sorted(self.descriptors))})")
        return self.descriptors[key]

    def has(self, kind: str, K: int = 100, T: int = 32, hks_c: str = "4pi2") -> bool:
        return descriptor_key(kind, K, T, hks_c) in self.descriptors

    def index_within_class(self) -> np.ndarray:
        """(N,) index of each shape among the shapes of its class, counted in dataset order."""
        by_order = np.lexsort((self.order, self.codes))  # class-major, dataset order within class
        sorted_codes = self.codes[by_order]
        starts = np.searchsorted(sorted_codes, sorted_codes, side="left")
        within = np.empty(len(self), dtype=np.int64)
        within[by_order] = np.arange(len(self)) - starts
        return within

    def folds(self, n_folds: int = 3) -> np.ndarray:
        """(N,) fold of each shape: its index within its class modulo ``n_folds`` (class-balanced)."""
        if not isinstance(n_folds, (int, np.integer)) or n_folds < 2:
            raise AnalysisError(f"n_folds must be an integer >= 2, got {n_folds!r}")
        return self.index_within_class() % n_folds

    @classmethod
    def from_rows(cls, names: Sequence[str], labels: Sequence[Any], rows: Sequence[Mapping[str, np.ndarray]]
                  ) -> Collection:
        """Build from per-shape dicts key -> (2T,) (keys present in every row are kept)."""
        if not rows:
            raise AnalysisError("no descriptor rows")
        keys = set(rows[0]).intersection(*map(set, rows[1:]))
        return cls(list(names), np.asarray(labels), {k: np.stack([r[k] for r in rows]) for k in sorted(keys)})
