"""The Laplacians a spectrum can be computed with (``--laplacian``, ``laplacian=``; part of a spectrum's identity),
named once and light to import: the CLI declares ``--laplacian`` and the ORM its check constraint without loading
NumPy or SciPy. What each one is: :mod:`service.laplacian`."""

from __future__ import annotations

LAPLACIANS: tuple[str, ...] = ("cotan", "robust")  # cotan = the paper's (the default); robust = Sharp & Crane 2020
