"""report.html: the same report as report.md, converted (never written twice) and made self-contained.

One code path: ``report_body_html`` converts the Markdown text (CommonMark + GitHub tables, raw HTML disabled,
so mesh names and labels in the report are shown as text, never interpreted) and rewrites each figure reference
``figures/<name>.png`` through a resolver: ``data:`` URIs for the offline file, API URLs for the dashboard.
Verdict words (``**REPRODUCED**`` ...) get a CSS class so that they can be coloured.
"""

from __future__ import annotations

import base64
import html
import re
from collections.abc import Callable, Mapping
from pathlib import Path

from markdown_it import MarkdownIt
from markdown_it.token import Token

FigureResolver = Callable[[str], "str | None"]  # "figures/fig2_pr.png" -> URL, or None to keep the text only

_VERDICT = re.compile(r"^[A-Z][A-Z \-]+[A-Z]$")
_FIGURE_SRC = re.compile(r"^figures/([A-Za-z0-9_.-]{1,200})$")


def _converter() -> MarkdownIt:
    # "commonmark" with html=False: a literal <script> in a mesh name is escaped text.
    return MarkdownIt("commonmark", {"html": False, "linkify": False, "typographer": False}).enable("table")


def figure_name(src: str) -> str | None:
    """``figures/fig2_pr.png`` -> ``fig2_pr.png``; None for anything else (an external or odd reference)."""
    match = _FIGURE_SRC.match(src or "")
    return match.group(1) if match else None


def report_body_html(markdown_text: str, resolve_figure: FigureResolver,
                     resolve_link: FigureResolver | None = None) -> str:
    """The report's HTML body fragment (safe to embed: no raw HTML from the Markdown passes through).

    ``resolve_link``: rewrites links to the report's own files (``figures/x.pdf``, ``tables/x.tex``); a None
    answer keeps the relative link (right for a report folder on disk)."""
    md = _converter()
    tokens = md.parse(markdown_text)
    for token in tokens:
        if token.type == "table_open":
            token.attrSet("class", "report-table")
        if token.type in ("th_open", "td_open") and token.attrGet("style"):
            # Column alignment as a class: a style attribute is inline CSS, which the dashboard's CSP refuses.
            align = str(token.attrGet("style")).removeprefix("text-align:")
            token.attrs.pop("style", None)
            token.attrSet("class", f"align-{align}")
        if token.type != "inline" or not token.children:
            continue
        children = token.children
        for i, child in enumerate(children):
            if child.type == "link_open" and resolve_link is not None:
                href = str(child.attrGet("href") or "")
                if href.startswith(("figures/", "tables/")):
                    url = resolve_link(href)
                    if url is not None:
                        child.attrSet("href", url)
            if child.type == "image":
                url = resolve_figure(str(child.attrGet("src") or ""))
                if url is None:  # a figure that is not there: its alt text, not a broken image
                    children[i] = Token("text", "", 0, content=f"[{child.content}: figure not available]")
                else:
                    child.attrSet("src", url)
            elif (child.type == "strong_open" and i + 2 < len(children) and children[i + 1].type == "text"
                  and _VERDICT.match(children[i + 1].content)):
                slug = re.sub(r"[^a-z]+", "-", children[i + 1].content.lower()).strip("-")
                child.attrSet("class", f"verdict verdict-{slug}")
    return md.renderer.render(tokens, md.options, {})


def inline_figures(figures: Mapping[str, bytes]) -> FigureResolver:
    """A resolver embedding each figure as a ``data:image/png;base64`` URI (for a file that opens offline)."""

    def resolve(src: str) -> str | None:
        name = figure_name(src)
        png = figures.get(name) if name else None
        return None if png is None else "data:image/png;base64," + base64.b64encode(png).decode("ascii")

    return resolve


STYLE = """
body{font:15px/1.5 system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;color:#1d2430;margin:0;background:#f6f7f9}
main{max-width:1100px;margin:0 auto;padding:24px 32px;background:#fff}
h1{font-size:1.7em;margin-top:0}h2{border-bottom:1px solid #dde2e8;padding-bottom:4px;margin-top:1.8em}
table.report-table{border-collapse:collapse;margin:12px 0;font-size:13px;display:block;overflow-x:auto;max-width:100%}
.report-table th,.report-table td{border:1px solid #dde2e8;padding:4px 8px}
.report-table th{background:#eef1f5}.report-table tr:nth-child(even) td{background:#fafbfc}
.align-right{text-align:right}.align-center{text-align:center}
img{max-width:100%;height:auto;border:1px solid #eef1f5}
code{background:#f0f2f5;padding:1px 4px;border-radius:3px;font-size:90%}
.verdict{padding:1px 6px;border-radius:3px;font-size:12px;letter-spacing:.03em}
.verdict-reproduced{background:#d8f3dc;color:#1b5e20}
.verdict-not-reproduced,.verdict-contradicted{background:#fde2e1;color:#9b1c1c}
.verdict-not-evaluated,.verdict-inconclusive{background:#eceff3;color:#44505f}
"""


def standalone_html(markdown_text: str, figures: Mapping[str, bytes], *, title: str = "ScaleScope report") -> str:
    """One self-contained HTML document: the report with every figure embedded; no script, no external URL."""
    body = report_body_html(markdown_text, inline_figures(figures))
    return (
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
        "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n"
        "<meta http-equiv=\"Content-Security-Policy\" content=\"default-src 'none'; img-src data:; "
        "style-src 'unsafe-inline'\">\n"
        f"<title>{html.escape(title)}</title>\n<style>{STYLE}</style>\n</head>\n<body>\n<main>\n{body}</main>\n"
        "</body>\n</html>\n"
    )


def write_html_report(report_md: Path, out: Path | None = None) -> Path:
    """``report.html`` beside ``report_md`` (or at ``out``) with the PNGs of its ``figures/`` folder embedded."""
    report_md = Path(report_md)
    fig_dir = report_md.parent / "figures"
    figures = {p.name: p.read_bytes() for p in sorted(fig_dir.glob("*.png"))} if fig_dir.is_dir() else {}
    out = Path(out) if out else report_md.with_suffix(".html")
    out.write_text(standalone_html(report_md.read_text(encoding="utf-8"), figures), encoding="utf-8")
    return out
