"""Labelled mesh collections: ``labels.csv`` (:mod:`.labels`), the synthetic benchmark (:mod:`.synthetic`) and
SHREC'11 (:mod:`.shrec11`: the simplified archive and the official ``.cla`` labels)."""

from service.datasets.labels import LABELS_FILE, LabelledFile, read_labels, write_labels

__all__ = ["LABELS_FILE", "LabelledFile", "read_labels", "write_labels"]
