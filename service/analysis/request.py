"""``AnalysisRequest``: every parameter of an analysis, its default and its rule, stated once.

The API (``POST /api/v1/datasets/<id>/analyses``), the CLI (``analyze``, ``remote analyze``, ``reproduce``),
``import scalescope`` (``audit``) and the analysis job build one; the suite's keyword defaults are this class'.
``to_params()`` is the parameters document stored on an analysis row (compared to find an equal earlier run);
``from_params()`` reads one back, rows stored before a parameter existed getting its default.
"""

from __future__ import annotations

import numbers
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

from service.descriptors import DEFAULT_DESCRIPTORS, HKS_CONSTANTS
from service.errors import AnalysisError
from service.laplacian import check_laplacian

# Interactions and Shapley are exact up to this many query x gallery x variant units each, estimated on a seeded
# sample of queries above it: at ~6e7 units per CPU second (bench/README.md) 2e10 per study keeps the whole suite
# at N = 20,000 (~4e10 units besides) near 1,400 CPU seconds.
DEFAULT_EXACT_BUDGET = 20_000_000_000
DEFAULT_N_BOOT = 1000  # bootstrap resamples of the confidence section and the claims
MIN_N_BOOT = 10  # fewer resamples than this give no usable interval: 0 (none) or at least this many


@dataclass(frozen=True)
class AnalysisRequest:
    """One analysis' parameters (validated on construction: ``AnalysisError``, ``LaplacianError``).

    ``K`` eigenpairs and ``T`` scales of the built-in descriptors; ``hks_c`` the HKS time-range constant
    (``4pi2`` the paper's, ``4ln10`` Sun et al.'s); ``seed`` of every random draw; ``n_random`` random weightings
    (Table 5); ``n_boot`` bootstrap resamples of the confidence section and the claims (0: none);
    ``use_finished``: run while other meshes of the dataset still compute; ``descriptors``: the NAMEs to audit
    (None: :data:`service.descriptors.DEFAULT_DESCRIPTORS`); ``primary``: the one that gets fingerprints,
    overlap, robustness, interactions and Shapley (None: WKS when listed, else the last); ``exact_budget``:
    units up to which interactions and Shapley are exact (None: :data:`DEFAULT_EXACT_BUDGET`); ``laplacian``:
    whose descriptors are analysed (``cotan``, the paper's, or ``robust``).
    """

    K: int = 100
    T: int = 32
    hks_c: str = "4pi2"
    seed: int = 0
    n_random: int = 50
    n_boot: int = DEFAULT_N_BOOT
    use_finished: bool = False
    descriptors: tuple[str, ...] | None = None
    primary: str | None = None
    exact_budget: float | None = None
    laplacian: str = "cotan"

    def __post_init__(self) -> None:
        for name in ("K", "T", "seed", "n_random", "n_boot"):
            self._set(name, _integer(name, getattr(self, name)))
        for name in ("K", "T", "n_random"):
            if getattr(self, name) < 1:
                raise AnalysisError(f"{name} must be a positive integer, got {getattr(self, name)!r}")
        if self.seed < 0:
            raise AnalysisError(f"seed must be a non-negative integer, got {self.seed!r}")
        if self.n_boot < 0 or 0 < self.n_boot < MIN_N_BOOT:
            raise AnalysisError(f"n_boot must be 0 (no intervals) or at least {MIN_N_BOOT}, got {self.n_boot!r}")
        if self.hks_c not in HKS_CONSTANTS:
            raise AnalysisError(f"hks_c must be one of {', '.join(HKS_CONSTANTS)}, got {self.hks_c!r}")
        if not isinstance(self.use_finished, bool):
            raise AnalysisError(f"use_finished must be true or false, got {self.use_finished!r}")
        self._set("exact_budget", _budget(self.exact_budget))
        check_laplacian(self.laplacian)
        self._check_descriptors()

    def _check_descriptors(self) -> None:
        """Descriptors as a tuple of names (None when none is named); a primary without descriptors names
        among the default ones, and must be one of them."""
        names = self.descriptors
        if isinstance(names, str) or not (names is None or isinstance(names, Sequence)):
            raise AnalysisError(f"descriptors must be a list of names, got {names!r}")
        if names is not None and not all(isinstance(n, str) and n for n in names):
            raise AnalysisError(f"descriptors must be non-empty names, got {list(names)!r}")
        if self.primary is not None and not isinstance(self.primary, str):
            raise AnalysisError(f"primary must be a descriptor name, got {self.primary!r}")
        self._set("descriptors", tuple(names) if names else None)
        self._set("primary", self.primary or None)
        if self.primary and self.descriptors is None:
            self._set("descriptors", tuple(DEFAULT_DESCRIPTORS))
        if self.primary and self.primary not in self.descriptors:
            raise AnalysisError(f"primary {self.primary!r} is not among the descriptors "
                                f"({', '.join(self.descriptors)})")

    def _set(self, name: str, value: Any) -> None:
        object.__setattr__(self, name, value)  # normalising a frozen instance during its construction

    # ------------------------------------------------------------------------------------------ builders

    @classmethod
    def create(cls, settings: Any = None, **options: Any) -> AnalysisRequest:
        """A request from a shell's options (CLI options, an API body): None (or an empty list) means the
        default; ``K`` / ``T`` default to ``settings.k`` / ``settings.t`` (the server's grid) when ``settings``
        is given. Unknown names raise ``AnalysisError``."""
        _known(options)
        given = {k: v for k, v in options.items() if v is not None and not (k == "descriptors" and not v)}
        if settings is not None:
            given.setdefault("K", settings.k)
            given.setdefault("T", settings.t)
        return cls(**given)

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> AnalysisRequest:
        """The request of a stored parameters document (:meth:`to_params`); a parameter the row lacks (stored
        before it existed) gets its default."""
        _known(params)
        return cls(**dict(params))

    def to_params(self) -> dict[str, Any]:
        """The parameters document stored on the analysis row. ``descriptors`` / ``primary`` / ``exact_budget``
        appear only when given, ``laplacian`` only when not the paper's cotan (a default run's document is the one
        it always was)."""
        doc: dict[str, Any] = {"K": self.K, "T": self.T, "hks_c": self.hks_c, "seed": self.seed,
                               "n_random": self.n_random, "n_boot": self.n_boot, "use_finished": self.use_finished}
        if self.descriptors:
            doc["descriptors"] = list(self.descriptors)
        if self.primary:
            doc["primary"] = self.primary
        if self.exact_budget is not None:
            doc["exact_budget"] = self.exact_budget
        if self.laplacian != "cotan":
            doc["laplacian"] = self.laplacian
        return doc

    # ------------------------------------------------------------------------------------------ readers

    @property
    def names(self) -> tuple[str, ...]:
        """The descriptor NAMEs analysed (the defaults when none is named)."""
        return self.descriptors or tuple(DEFAULT_DESCRIPTORS)

    @property
    def budget(self) -> float:
        """The exact budget in effect (:data:`DEFAULT_EXACT_BUDGET` when none is given)."""
        return DEFAULT_EXACT_BUDGET if self.exact_budget is None else self.exact_budget

    def suite_options(self) -> dict[str, Any]:
        """The keyword arguments of ``service.analysis.suite.run_suite`` this request sets."""
        return {"K": self.K, "T": self.T, "hks_c": self.hks_c, "seed": self.seed, "n_random": self.n_random,
                "n_boot": self.n_boot, "descriptors": list(self.descriptors) if self.descriptors else None,
                "primary": self.primary, "exact_budget": self.budget}


FIELDS = tuple(f.name for f in fields(AnalysisRequest))


def _known(options: Mapping[str, Any]) -> None:
    unknown = sorted(set(options) - set(FIELDS))
    if unknown:
        raise AnalysisError(f"unknown analysis parameter(s) {', '.join(unknown)}; expected {', '.join(FIELDS)}")


def _integer(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise AnalysisError(f"{name} must be an integer, got {value!r}")
    return int(value)


def _budget(value: Any) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not value > 0:
        raise AnalysisError(f"exact_budget must be a positive number of units, got {value!r}")
    return float(value)


DEFAULTS = AnalysisRequest()  # every default, for the shells that show them (``--help``, the OpenAPI document)
