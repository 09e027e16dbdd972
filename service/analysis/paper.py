"""The paper's published numbers, transcribed from ``frequency-scale-saliency.tex`` (Tables 1-6 and the text).

These are the "paper" column of the report and the paper values of the claim table
(:mod:`service.analysis.claims_table`). Class names are the paper's spelling (``dino ske``, with a
space); :func:`paper_class_name` maps the stored SHREC'11 names (``dino_ske``) onto it.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType

__all__ = [
    "METRICS", "SENSITIVITY", "SENSITIVITY_BASELINE", "RETRIEVAL", "SCALE_GROUPS", "GROUPS", "TOP_PAIRS",
    "ROBUSTNESS", "PER_CLASS", "PER_CLASS_HARD", "PER_CLASS_EASY", "N_PAIRS", "PEARSON_R", "PEARSON_P_BOUND",
    "SPEARMAN_RHO", "SPEARMAN_P_BOUND", "TOP_QUARTILE_CONFUSION", "BOTTOM_QUARTILE_CONFUSION", "HARD5_UNWEIGHTED",
    "HARD5_WEIGHTED", "HARD5_GAIN", "GAIN_VS_BASELINE_SPEARMAN", "GAIN_VS_BASELINE_P_BOUND", "FIG6_SCALES_T32",
    "FIG6_CLASSES", "paper_class_name", "per_class", "pair"
]

# Metric names as the results document spells them.
METRICS = ("mAP", "P@5", "Top-1")

# Table 1: mAP change against (K=100, T=32); the paper's "±0.000" and "+0.000" are 0.0.
SENSITIVITY: Mapping[tuple[int, int], Mapping[str, float]] = MappingProxyType(
    {
        (50, 16): {"HKS": -0.048, "WKS": -0.165},
        (50, 32): {"HKS": -0.044, "WKS": +0.029},
        (50, 64): {"HKS": -0.045, "WKS": +0.077},
        (100, 16): {"HKS": -0.001, "WKS": -0.272},
        (100, 32): {"HKS": 0.000, "WKS": 0.000},
        (100, 64): {"HKS": 0.000, "WKS": +0.089},
        (150, 16): {"HKS": -0.009, "WKS": -0.361},
        (150, 32): {"HKS": -0.008, "WKS": -0.044},
        (150, 64): {"HKS": -0.008, "WKS": +0.076},
    }
)

SENSITIVITY_BASELINE = (100, 32)

# Table 2: retrieval on SHREC'11, in the paper's row order.
RETRIEVAL: Mapping[str, Mapping[str, float]] = MappingProxyType(
    {
        "HKS": {"mAP": 0.714, "P@5": 0.855, "Top-1": 0.862},
        "WKS": {"mAP": 0.810, "P@5": 0.930, "Top-1": 0.962},
        "HKS+WKS": {"mAP": 0.747, "P@5": 0.893, "Top-1": 0.935},
        "WKS saliency-weighted": {"mAP": 0.867, "P@5": 0.939, "Top-1": 0.963},
    }
)

# Table 3: only the named scale group is kept (short 0-10, mid 11-21, long 22-31 at T=32).
SCALE_GROUPS: Mapping[str, Mapping[str, Mapping[str, float]]] = MappingProxyType(
    {
        "HKS": {
            "short": {"mAP": 0.699, "P@5": 0.844, "Top-1": 0.860},
            "mid": {"mAP": 0.625, "P@5": 0.784, "Top-1": 0.823},
            "long": {"mAP": 0.348, "P@5": 0.490, "Top-1": 0.565},
            "full": {"mAP": 0.714, "P@5": 0.855, "Top-1": 0.862},
        },
        "WKS": {
            "short": {"mAP": 0.836, "P@5": 0.926, "Top-1": 0.958},
            "mid": {"mAP": 0.683, "P@5": 0.833, "Top-1": 0.917},
            "long": {"mAP": 0.362, "P@5": 0.466, "Top-1": 0.570},
            "full": {"mAP": 0.810, "P@5": 0.930, "Top-1": 0.962},
        },
    }
)
GROUPS = ("short", "mid", "long", "full")

# Table 4: the most confused pairs (class A, class B, confusion, distance).
TOP_PAIRS: tuple[tuple[str, str, float, float], ...] = (
    ("dinosaur", "dino ske", 0.534, 0.043),
    ("octopus", "spiders", 0.487, 0.048),
    ("ants", "spiders", 0.366, 0.063),
    ("glasses", "rabbit", 0.334, 0.058),
)

# Table 5: robustness of saliency-weighted WKS (overall mAP, hard-5 mAP); random is mean ± std over 50 trials.
ROBUSTNESS: Mapping[str, Mapping[str, float]] = MappingProxyType(
    {
        "unweighted": {"mAP": 0.810, "hard5_mAP": 0.517},
        "random": {"mAP_mean": 0.804, "mAP_std": 0.017, "hard5_mean": 0.509, "hard5_std": 0.020},
        "cross_fold": {"mAP": 0.865, "hard5_mAP": 0.667},
        "saliency_weighted": {"mAP": 0.867, "hard5_mAP": 0.673},
    }
)

# Table 6: per-class mAP of the five hardest and five easiest classes under WKS (paper's spelling).
PER_CLASS: Mapping[str, Mapping[str, float]] = MappingProxyType(
    {
        "bird2": {"HKS": 0.559, "WKS": 0.395, "WKS-weighted": 0.521},
        "dino ske": {"HKS": 0.364, "WKS": 0.431, "WKS-weighted": 0.588},
        "ants": {"HKS": 0.373, "WKS": 0.551, "WKS-weighted": 0.716},
        "pliers": {"HKS": 0.585, "WKS": 0.588, "WKS-weighted": 0.757},
        "alien": {"HKS": 0.333, "WKS": 0.618, "WKS-weighted": 0.785},
        "horse": {"HKS": 0.829, "WKS": 0.992, "WKS-weighted": 0.988},
        "armadillo": {"HKS": 0.724, "WKS": 0.997, "WKS-weighted": 0.990},
        "santa": {"HKS": 0.895, "WKS": 0.999, "WKS-weighted": 0.999},
        "two balls": {"HKS": 0.727, "WKS": 1.000, "WKS-weighted": 1.000},
        "flamingo": {"HKS": 0.819, "WKS": 1.000, "WKS-weighted": 1.000},
    }
)
PER_CLASS_HARD = ("bird2", "dino ske", "ants", "pliers", "alien")
PER_CLASS_EASY = ("horse", "armadillo", "santa", "two balls", "flamingo")

# Numbers stated in the text (Sections 5.4-5.6 and the abstract).
N_PAIRS = 435
PEARSON_R = 0.341
PEARSON_P_BOUND = 1e-12  # "p < 10^-12"
SPEARMAN_RHO = 0.479
SPEARMAN_P_BOUND = 1e-25  # "p < 10^-25"
TOP_QUARTILE_CONFUSION = 0.055
BOTTOM_QUARTILE_CONFUSION = 0.0004
HARD5_UNWEIGHTED = 0.517
HARD5_WEIGHTED = 0.673
HARD5_GAIN = 0.156
GAIN_VS_BASELINE_SPEARMAN = -0.528
GAIN_VS_BASELINE_P_BOUND = 0.01  # "p < 0.01"

# Figure 6 of the paper: scale indices at T=32 and the three classes it shows.
FIG6_SCALES_T32 = (2, 15, 28)
FIG6_CLASSES = {"easy": "flamingo", "hard": "dino ske", "confused": "dinosaur"}


def paper_class_name(name: str) -> str:
    """The paper's spelling of a stored class name: underscores become spaces (``dino_ske`` -> ``dino ske``)."""
    return str(name).replace("_", " ").strip()


def per_class(name: str) -> Mapping[str, float] | None:
    """The paper's Table 6 row of a stored class name, or None when the paper gives no number for it."""
    return PER_CLASS.get(paper_class_name(name))


def pair(a: str, b: str) -> tuple[float, float] | None:
    """The paper's (confusion, distance) of an unordered class pair from Table 4, or None."""
    key = {paper_class_name(a), paper_class_name(b)}
    for pa, pb, confusion, distance in TOP_PAIRS:
        if {pa, pb} == key:
            return confusion, distance
    return None
