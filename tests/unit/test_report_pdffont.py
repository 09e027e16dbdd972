"""The report's PDFs embed their fonts as TrueType (Type 42 / CIDFontType2, never Type 3) through the lean, cached
subsetter of service/report/pdffont.py: every glyph drawn is in the embedded font, the layout tables are gone, the
bytes do not depend on what was drawn before, and matplotlib's own subsetter is back after the block."""

from __future__ import annotations

import io
import re
import zlib

import pytest
from fontTools.ttLib import TTFont
from matplotlib import rc_context
from matplotlib.backends import _backend_pdf_ps
from matplotlib.figure import Figure

from service.report import pdffont
from service.report.figures import STYLE


def _pdf(text: str) -> bytes:
    fig = Figure(figsize=(3, 1))
    fig.text(0.05, 0.5, text, fontsize=10)
    out = io.BytesIO()
    with rc_context(STYLE), pdffont.lean_font_subsets():  # the report's style: pdf.fonttype 42
        fig.savefig(out, format="pdf", metadata={"CreationDate": None})
    return out.getvalue()


def _embedded_fonts(pdf: bytes) -> list[TTFont]:
    """The FontFile2 streams of ``pdf`` (matplotlib writes one object per stream, Flate-compressed)."""
    fonts = []
    for ref in re.findall(rb"/FontFile2 (\d+) 0 R", pdf):
        obj = re.search(rb"\n" + ref + rb" 0 obj\n<<(.*?)>>\nstream\n", pdf, re.S)
        length = int(re.search(rb"/Length (\d+)", obj.group(1)).group(1))
        fonts.append(TTFont(io.BytesIO(zlib.decompress(pdf[obj.end():obj.end() + length]))))
    return fonts


@pytest.fixture(autouse=True)
def _empty_cache():
    pdffont._CACHE.clear()
    yield
    pdffont._CACHE.clear()


def test_fonts_stay_embedded_truetype_with_every_glyph_drawn():
    if not hasattr(_backend_pdf_ps, "SubsetResults"):
        pytest.skip("another matplotlib: its own subsetter runs")
    pdf = _pdf("final office 0.25 −1 ≤ 5th ж")  # ligatures, the minus sign, ≤, and a glyph outside the base set
    assert b"/FontFile2" in pdf and b"/CIDFontType2" in pdf and b"/Type3" not in pdf
    fonts = _embedded_fonts(pdf)
    assert fonts
    names = set().union(*(f.getGlyphOrder() for f in fonts))
    for glyph in ("f", "i", "n", "zero", "minus", "lessequal", "uni0436"):
        assert glyph in names, glyph
    assert "fi" in names or "ffi" in names  # the ligature glyph the shaper put in
    assert not any(tag in f for f in fonts for tag in ("GSUB", "GPOS", "kern"))


def test_bytes_depend_on_the_figure_alone_and_the_original_subsetter_returns():
    original = _backend_pdf_ps.get_glyphs_subset
    first = _pdf("Recall 0.5")
    _pdf("other words ж ÿ")  # a miss that fills the cache with another subset
    assert _pdf("Recall 0.5") == first
    pdffont._CACHE.clear()
    assert _pdf("Recall 0.5") == first
    assert _backend_pdf_ps.get_glyphs_subset is original
