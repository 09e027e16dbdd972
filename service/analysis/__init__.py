"""The analysis suite: saliency, fingerprints, overlap, weighting, controls, sensitivity, interactions, Shapley.

``Collection``, ``descriptor_key`` and ``run_analysis`` are loaded on first use: importing a light submodule
(``service.analysis.request``, which the CLI reads for its defaults) does not load the suite and SciPy."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from service.analysis.collection import Collection, descriptor_key
    from service.analysis.suite import run_analysis

__all__ = ["Collection", "descriptor_key", "run_analysis"]


def __getattr__(name: str) -> Any:
    if name in ("Collection", "descriptor_key"):
        from service.analysis import collection

        return getattr(collection, name)
    if name == "run_analysis":
        from service.analysis.suite import run_analysis

        return run_analysis
    raise AttributeError(f"module 'service.analysis' has no attribute {name!r}")
