"""Descriptor NAMEs a user types (``--descriptor``, the API's ``descriptors``): which are valid for a dataset,
and "did you mean" for those that are not (checked before anything is stored: a refused request leaves no
analysis row behind)."""

from __future__ import annotations

import difflib
from collections.abc import Iterable, Sequence

from service.descriptors import FAMILIES, DescriptorParams
from service.errors import NotFoundError


def is_builtin(name: str) -> bool:
    """A family name (HKS, WKS, SIHKS, ShapeDNA) or a full built-in key (``SIHKS/K100/T16``)."""
    if name in FAMILIES:
        return True
    try:
        DescriptorParams.from_key(name)
    except ValueError:
        return False
    return True


def suggestion(name: str, choices: Iterable[str]) -> str | None:
    """The closest of ``choices`` (case-insensitive, difflib ratio >= 0.6), or None."""
    by_lower = {c.lower(): c for c in choices}
    match = difflib.get_close_matches(name.lower(), list(by_lower), n=1, cutoff=0.6)
    return by_lower[match[0]] if match else None


def unknown_names(names: Sequence[str], imported: Iterable[str]) -> list[str]:
    """The names that are neither built-in nor among the dataset's ``imported`` sets, in order."""
    have = set(imported)
    return [n for n in names if not is_builtin(n) and n not in have]


def check_descriptor_names(names: Sequence[str], imported: Iterable[str], *, dataset: str | int = "") -> None:
    """``NotFoundError`` (code ``descriptor_not_found``, 404/422 by the caller) naming every unknown name with a
    "did you mean" where one is close, and what the dataset has."""
    imported = sorted(set(imported))
    missing = unknown_names(names, imported)
    if not missing:
        return
    choices = [*FAMILIES, *imported]
    parts = []
    for name in missing:
        close = suggestion(name, choices)
        parts.append(f"{name!r}" + (f" (did you mean {close!r}?)" if close else ""))
    where = f"dataset {dataset!r}" if dataset != "" else "the dataset"
    raise NotFoundError(f"{where} has no descriptor {', '.join(parts)}; it has {', '.join(choices)}",
                        kind="descriptor")
