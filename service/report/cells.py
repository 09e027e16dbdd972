"""The cells and tables of report.md: untrusted text escaped, intervals, the paper's cells, estimate notes.

Every table of the report is built by :func:`table` (which also hands a named table to
:mod:`service.report.tables` for its ``.tex`` and ``.csv``).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from service.report import summary as summary_mod
from service.report import tables as tables_mod
from service.report.claims import fmt
from service.report.escape import inline_text

NO_PAPER = "—"  # the paper has no number for this cell


def table_cell(value: Any) -> str:
    """``value`` as the text of one table cell: class names and labels are untrusted, so links, emphasis and the
    rest of Markdown's inline syntax are escaped (:func:`service.report.escape.inline_text`: a label
    ``[text](https://example.org/x)`` shows as text), a ``|`` (which would end the cell) too, and a line break
    (which would end the table) becomes a space."""
    return inline_text(value).replace("|", "\\|")


def table(headers: Sequence[str], rows: Iterable[Sequence[Any]], align: str | None = None, *,
          name: str | None = None) -> list[str]:
    """A GitHub markdown table; ``align`` is one character per column ("l" or "r"), numbers right by default.

    ``name``: the table is also written as ``tables/<name>.tex`` and ``.csv`` (:mod:`service.report.tables`).
    """
    align = align or "l" + "r" * (len(headers) - 1)
    rows = [list(r) for r in rows]
    if summary_mod.own_descriptors():  # the paper has numbers for HKS and WKS only: no columns beside others
        keep = [i for i, h in enumerate(headers) if not (str(h) == "paper" or str(h).endswith(" paper"))]
        headers, align = [headers[i] for i in keep], "".join(align[i] for i in keep if i < len(align))
        rows = [[r[i] for i in keep if i < len(r)] for r in rows]
    if name:
        tables_mod.record(name, headers, rows, align)
    marks = {"l": ":---", "r": "---:", "c": ":---:"}
    lines = ["| " + " | ".join(table_cell(h) for h in headers) + " |",
             "| " + " | ".join(marks[a] for a in align) + " |"]
    lines += ["| " + " | ".join(table_cell(c) for c in row) + " |" for row in rows]
    return lines


def opt(mapping: Any, key: str, digits: int = 3, *, signed: bool = False) -> str:
    """A measured cell: the number, or "n/a" when absent."""
    if isinstance(mapping, Mapping) and key in mapping:
        return fmt(mapping[key], digits, signed=signed)
    return "n/a"


def paper_cell(value: float | None, digits: int = 3, *, signed: bool = False) -> str:
    """A paper cell: the number, or :data:`NO_PAPER` when the paper has none."""
    return NO_PAPER if value is None else fmt(value, digits, signed=signed)



def interval_cell(lo: Any, hi: Any, digits: int = 3, *, signed: bool = False) -> str:
    """An interval as "[lo, hi]" ("n/a" when a bound is missing)."""
    if lo is None or hi is None:
        return "n/a"
    return f"[{fmt(lo, digits, signed=signed)}, {fmt(hi, digits, signed=signed)}]"


def estimate_note(results: Mapping[str, Any], key: str, se: Any = None) -> str:
    """"estimated from n of N queries, +- SE" when ``key`` (e.g. ``shapley.WKS``) was estimated, else ""."""
    est = (results.get("estimates") or {}).get(key)
    if not isinstance(est, Mapping):
        return ""
    text = f"estimated from {est.get('n_queries')} of {est.get('N')} queries"
    return text + (f", ± {fmt(se, 4)}" if se is not None else "")
