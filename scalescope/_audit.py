"""``audit``: the paper's whole frequency-scale audit of descriptor matrices you computed yourself.

A thin face over ``service.analysis.suite.run_suite`` (the function the server's analysis job runs) and
``service.report.write_report``: the results document is the one ``results.json`` holds, key for key.
"""

from __future__ import annotations

import copy
import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from service.analysis.request import DEFAULTS, AnalysisRequest
from service.descriptors import KINDS

BUILTIN = tuple(KINDS)  # names the suite treats as the paper's pooled sets (sensitivity, HKS+WKS, Table 6)


@dataclass
class AuditResult:
    """The outcome of :func:`audit`.

    ``doc``: the results document (``results.json``: retrieval, saliency, fingerprints, overlap, weighting,
    controls, interactions, shapley, confidence, claims, config, ...); ``per_query``: name -> (N,) float64, the
    per-query vectors every mean of ``doc`` reduces (NaN where a query is not scored); ``codes`` (N,) class codes.
    """

    doc: dict[str, Any]
    per_query: dict[str, np.ndarray] = field(repr=False)
    codes: np.ndarray = field(repr=False)

    def to_dict(self) -> dict[str, Any]:
        """A deep copy of the results document (JSON-serialisable: floats, lists, dicts, None for NaN)."""
        return copy.deepcopy(self.doc)

    @property
    def claims(self) -> list[dict[str, Any]]:
        """The paper's claims with their three-way verdicts (``id``, ``verdict``, ...); empty when ``n_boot=0``."""
        return list(self.doc.get("claims") or [])

    @property
    def mAP(self) -> dict[str, float]:
        """mAP of every retrieval entry (each descriptor, HKS+WKS, the weighted primary)."""
        return {name: entry.get("mAP") for name, entry in (self.doc.get("retrieval") or {}).items()
                if isinstance(entry, Mapping)}

    def save(self, path: str | Path) -> Path:
        """Write the document as ``results.json`` (or to ``path`` when it names a file)."""
        path = Path(path)
        if path.suffix != ".json":
            path.mkdir(parents=True, exist_ok=True)
            path = path / "results.json"
        path.write_text(json.dumps(self.doc, indent=2, default=float) + "\n", encoding="utf-8")
        return path

    def report(self, out_dir: str | Path, *, mesh_provider: Callable[[str], Any] | None = None) -> Path:
        """Write ``results.json``, ``report.md``, ``report.html`` and ``figures/`` into ``out_dir``; returns the
        report.md path. ``mesh_provider(class_name) -> (V, F, per-vertex WKS (n, T)) | None`` draws Figure 6
        (skipped, with a note, without it)."""
        from service.report import write_report
        from service.report.html import write_html_report

        out = Path(out_dir)
        self.save(out)
        path = Path(write_report(self.doc, out, mesh_provider=mesh_provider))
        write_html_report(path)
        return path


def audit(descriptors: Mapping[str, Any], labels: Sequence[Any], scales: Mapping[str, Any] | None = None, *,
          names: Sequence[str] | None = None, primary: str | None = None, seed: int = DEFAULTS.seed,
          n_random: int = DEFAULTS.n_random, n_boot: int = DEFAULTS.n_boot, n_folds: int = 3, n_shapley: int = 200,
          K: int = DEFAULTS.K, hks_c: str = DEFAULTS.hks_c, exact_budget: float | None = None, workers: int = 1,
          progress: bool | Callable[[str, float], None] = False,
          dataset: str = "arrays") -> AuditResult:
    """Audit every descriptor of ``descriptors`` (name -> (N, D) matrix, one row per shape, rows in one order).

    ``labels`` (N,) class of each shape; ``names`` (N,) shape names (default ``shape0000``...); row order is the
    dataset order (it defines the class-balanced folds). ``scales``: name -> (D,) int scale index of each column
    (default: the pooled layout of :func:`scalescope.pool`, column d -> scale d mod D/2). A matrix named ``HKS`` or
    ``WKS`` without a scale map is the paper's pooled (2T,) set at ``K`` (and ``hks_c``): it gets the HKS+WKS
    row and the sensitivity entry at its (K, T). ``primary``: the descriptor that gets fingerprints, overlap,
    robustness, interactions and Shapley (default WKS when given, else the last). ``n_boot`` bootstrap resamples
    for intervals and claim verdicts (0: none); ``workers`` processes for the query blocks; ``progress``: True for
    a tqdm bar, or a ``callback(stage, fraction)``. The parameters are checked as an analysis request's
    (:class:`service.analysis.request.AnalysisRequest`: ``AnalysisError`` before anything runs).
    """
    from service.analysis.engine import LocalRunner
    from service.analysis.suite import run_suite

    collection, order, T = _collection(descriptors, labels, scales or {}, names, K=K, hks_c=hks_c)
    request = AnalysisRequest(K=K, T=T, hks_c=hks_c, seed=seed, n_random=n_random, n_boot=n_boot,
                              descriptors=tuple(order), primary=primary, exact_budget=exact_budget)
    callback, close = _progress(progress)
    runner = LocalRunner(max(1, int(workers)))
    try:
        suite = run_suite(collection, **request.suite_options(), n_folds=n_folds, n_shapley=n_shapley,
                          runner=runner, progress=callback)
    finally:
        close()
        if hasattr(runner, "close"):
            runner.close()
    doc = dict(suite.doc)
    doc["config"] = _config(collection, request, dataset=dataset)
    return AuditResult(doc, suite.per_query, suite.codes)


def _collection(descriptors, labels, scales, names, *, K: int, hks_c: str):
    """(Collection, the descriptor names in the caller's order, the built-in sets' T)."""
    from service.analysis import Collection, descriptor_key
    from service.errors import AnalysisError

    if not isinstance(descriptors, Mapping) or not descriptors:
        raise AnalysisError("descriptors must be a non-empty mapping name -> (N, D) matrix")
    labels = np.asarray(labels)
    n = labels.shape[0] if labels.ndim == 1 else -1
    shape_names = [f"shape{i:04d}" for i in range(max(n, 0))] if names is None else list(names)
    matrices, scale_maps, Ts = {}, {}, {}
    for name, X in descriptors.items():
        arr = np.asarray(X, dtype=np.float64)
        if arr.ndim != 2:
            raise AnalysisError(f"descriptors[{name!r}] must be a 2-D (N, D) matrix, got shape {arr.shape}")
        if name in BUILTIN and name not in scales:
            if arr.shape[1] % 2:
                raise AnalysisError(f"{name} must be pooled (N, 2T) as scalescope.pool makes it, got {arr.shape[1]} "
                                    f"columns; rename it or give scales[{name!r}]")
            Ts[name] = arr.shape[1] // 2
            matrices[descriptor_key(name, K, Ts[name], hks_c)] = arr
        else:
            matrices[str(name)] = arr
            if name in scales:
                scale_maps[str(name)] = np.asarray(scales[name], dtype=np.int64)
    unknown = sorted(set(scales) - set(descriptors))
    if unknown:
        raise AnalysisError(f"scales given for {', '.join(map(repr, unknown))}, which is not among the descriptors")
    if len(set(Ts.values())) > 1:
        raise AnalysisError(f"HKS and WKS must share T (columns 2T), got {Ts}; rename one to audit it on its own")
    for name, smap in scale_maps.items():
        if smap.shape != (matrices[name].shape[1],):
            raise AnalysisError(f"scales[{name!r}] must have one entry per column ({matrices[name].shape[1]}), "
                                f"got shape {smap.shape}")
    collection = Collection(shape_names, labels, matrices, scales=scale_maps)
    return collection, [str(name) for name in descriptors], next(iter(Ts.values()), DEFAULTS.T)


def _progress(progress):
    """(callback or None, close) for ``progress``: True -> a tqdm bar over stages and fractions."""
    if callable(progress):
        return progress, lambda: None
    if not progress:
        return None, lambda: None
    from tqdm.auto import tqdm

    bar = tqdm(total=100, desc="audit", unit="%")

    def callback(stage: str, fraction: float) -> None:
        bar.n = round(100 * min(1.0, max(0.0, float(fraction))))
        bar.set_postfix_str(str(stage))
        bar.refresh()

    return callback, bar.close


def _config(collection, request: AnalysisRequest, *, dataset: str) -> dict[str, Any]:
    from importlib.metadata import PackageNotFoundError, version

    versions = {}
    for package in ("scalescope", "numpy", "scipy"):
        try:
            versions[package] = version(package)
        except PackageNotFoundError:
            versions[package] = None
    return {"K": request.K, "T": request.T, "hks_c": request.hks_c, "wks_sigma": "paper", "seed": request.seed,
            "n_random": request.n_random, "n_boot": request.n_boot, "versions": versions, "dataset": dataset,
            "n_shapes": len(collection), "n_classes": int(collection.classes.size),
            "descriptors": list(request.descriptors),
            "source": "scalescope.audit (arrays)"}
