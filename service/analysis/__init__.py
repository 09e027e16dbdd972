"""The analysis suite: saliency, fingerprints, overlap, weighting, controls, sensitivity, interactions, Shapley."""

from service.analysis.collection import Collection, descriptor_key
from service.analysis.suite import run_analysis

__all__ = ["Collection", "descriptor_key", "run_analysis"]
