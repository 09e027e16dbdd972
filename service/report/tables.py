"""The report's tables as files for a paper: LaTeX (booktabs ``tabular``) and CSV, one pair per table.

``markdown.table(..., name=...)`` hands each named table to the collector active while ``report.md`` is built
(:func:`collecting`); :func:`write_tables` writes ``tables/<name>.tex`` and ``tables/<name>.csv``. The ``.tex`` file
is the bare ``tabular`` (the paper supplies ``table``, caption and label): ``\\input{tables/table2_retrieval}``
inside a ``table`` environment with ``\\usepackage{booktabs}`` in the preamble. Cells are the report's own text
(measured value with its interval, the paper's value beside it); the CSV keeps them as UTF-8 text.
"""

from __future__ import annotations

import contextlib
import contextvars
import csv
import io
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

TABLE_DIR = "tables"
_NAME = re.compile(r"^[a-z0-9][a-z0-9_]{0,80}$")


@dataclass(frozen=True)
class Table:
    """One table of the report: file stem, header cells, body rows (strings), alignment ("l"/"r"/"c" each)."""

    name: str
    headers: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    align: str


_ACTIVE: contextvars.ContextVar[list[Table] | None] = contextvars.ContextVar("report_tables", default=None)


@contextlib.contextmanager
def collecting() -> Iterator[list[Table]]:
    """Collect every named table built inside the block (a fresh list per report)."""
    found: list[Table] = []
    token = _ACTIVE.set(found)
    try:
        yield found
    finally:
        _ACTIVE.reset(token)


def record(name: str, headers: Sequence[object], rows: Sequence[Sequence[object]], align: str) -> None:
    """Hand one table to the active collector (nothing happens outside :func:`collecting`)."""
    found = _ACTIVE.get()
    if found is None:
        return
    slug = re.sub(r"[^a-z0-9_]+", "_", name.lower()).strip("_")[:80] or "table"
    if not _NAME.match(slug):
        slug = f"t_{slug}"[:80]
    taken = {t.name for t in found}
    stem, k = slug, 2
    while slug in taken:  # a second table of the same name (e.g. two descriptors): numbered, never overwritten
        slug, k = f"{stem}_{k}", k + 1
    found.append(Table(slug, tuple(str(h) for h in headers), tuple(tuple(str(c) for c in r) for r in rows), align))


# Characters a default pdflatex setup cannot typeset from text mode, as LaTeX; applied after escaping.
_UNICODE = {"—": "---", "–": "--", "−": "$-$", "Δ": "$\\Delta$", "±": "$\\pm$", "ρ": "$\\rho$", "≤": "$\\le$",
            "≥": "$\\ge$", "×": "$\\times$", "·": "$\\cdot$", "<": "$<$", ">": "$>$", "…": "\\ldots{}"}
_SPECIAL = {"\\": "\\textbackslash{}", "&": "\\&", "%": "\\%", "$": "\\$", "#": "\\#", "_": "\\_", "{": "\\{",
            "}": "\\}", "~": "\\textasciitilde{}", "^": "\\textasciicircum{}"}


def latex_cell(text: str) -> str:
    """One cell as LaTeX text: special characters escaped, Markdown code marks dropped, known symbols mapped."""
    text = " ".join(str(text).replace("`", "").split())
    out = "".join(_SPECIAL.get(ch, ch) for ch in text)
    return "".join(_UNICODE.get(ch, ch) for ch in out)


def to_latex(table: Table) -> str:
    """The table as a booktabs ``tabular`` (needs ``\\usepackage{booktabs}``)."""
    spec = "".join(a if a in "lrc" else "l" for a in table.align).ljust(len(table.headers), "l")
    lines = [f"% ScaleScope report table {table.name}; needs \\usepackage{{booktabs}}",
             f"\\begin{{tabular}}{{{spec}}}", "\\toprule",
             " & ".join(latex_cell(h) for h in table.headers) + " \\\\", "\\midrule"]
    lines += [" & ".join(latex_cell(c) for c in row) + " \\\\" for row in table.rows]
    return "\n".join([*lines, "\\bottomrule", "\\end{tabular}", ""])


def to_csv(table: Table) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(table.headers)
    writer.writerows(table.rows)
    return buffer.getvalue()


def write_tables(found: Sequence[Table], out_dir: Path) -> list[Path]:
    """``out_dir/tables/<name>.tex`` and ``.csv`` for every table; returns the paths written."""
    folder = Path(out_dir) / TABLE_DIR
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for t in found:
        for ext, text in (("tex", to_latex(t)), ("csv", to_csv(t))):
            path = folder / f"{t.name}.{ext}"
            path.write_text(text, encoding="utf-8")
            written.append(path)
    return written
