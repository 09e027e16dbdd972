"""Cheaper TrueType (Type 42) font embedding for the report's PDFs: same embedded fonts, a fraction of the cost.

matplotlib embeds each PDF's fonts as TrueType subsets built by fontTools; for DejaVu Sans most of that work
(~0.2 s a subset, one or two subsets a PDF) goes into decompiling and subsetting the OpenType layout tables
(GSUB, GPOS, GDEF, kern). A PDF never uses them: text in a PDF is already shaped, every glyph placed by the
content stream. :func:`lean_font_subsets` swaps matplotlib's subsetter, for the duration of a ``savefig``, for
one that drops those tables and subsets a fixed base set of glyphs (printable ASCII, Latin-1, the ligatures and
the few symbols the report writes) once per process, so the PDFs of one report share one cached subset. The fonts
stay embedded TrueType (``FontFile2`` / CIDFontType2, what journals accept; never Type 3). A figure that needs a
glyph outside the base set gets a subset of the base set plus its glyphs, so a figure's PDF bytes depend on that
figure alone (the same files whichever process drew it, and in whatever order).

Only matplotlib's 3.11 subsetting interface (``_backend_pdf_ps.SubsetResults``) is replaced; with any other,
matplotlib's own subsetter runs unchanged.
"""

from __future__ import annotations

import io
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from typing import Any

__all__ = ["lean_font_subsets", "warm"]

# Tables a PDF viewer never reads from an embedded TrueType font (layout is already done in the content stream).
LAYOUT_TABLES = ["GSUB", "GPOS", "GDEF", "kern", "JSTF", "BASE", "MATH"]
# Characters whose glyphs are always in the cached subset: printable ASCII, the f-ligatures the shaper
# substitutes, and the few other symbols the figures write (the minus sign of negative ticks, ≤ and ≥ of Figure
# 6's colour bar, ±, dashes, Δ, ρ). Anything else still works: it is added to that figure's own subset.
BASE_TEXT = "".join(map(chr, range(0x20, 0x7F))) + "\ufb00\ufb01\ufb02\ufb03\ufb04" + "−–—±×·≤≥°Δρ"

_CACHE: dict[tuple[Any, frozenset[int]], tuple[bytes, dict[int, int]]] = {}
_BASE: dict[Any, frozenset[int]] = {}


class _FontBytes:
    """The part of a fontTools ``TTFont`` matplotlib's PDF backend uses: ``save`` into a file, and ``with``."""

    def __init__(self, data: bytes) -> None:
        self._data = data

    def save(self, file: io.BufferedIOBase, reorderTables: bool | None = False) -> None:  # noqa: N803 (fontTools' name)
        file.write(self._data)

    def __enter__(self) -> _FontBytes:
        return self

    def __exit__(self, *exc: object) -> None:
        return None


def _base_glyphs(fontfile: Any) -> frozenset[int]:
    """Glyph indices of BASE_TEXT's characters in ``fontfile`` (those the font has), computed once per font."""
    if fontfile not in _BASE:
        from matplotlib.font_manager import get_font

        font = get_font(fontfile)
        _BASE[fontfile] = frozenset(g for g in (font.get_char_index(ord(c)) for c in BASE_TEXT) if g)
    return _BASE[fontfile]


def _subset(fontfile: Any, glyphs: frozenset[int]) -> tuple[bytes, dict[int, int]]:
    """(TrueType bytes, {original glyph index: subset glyph index}) of ``fontfile`` cut to ``glyphs``."""
    from fontTools import subset

    # No hinting programs: PDF viewers scale outlines (the outlines are unchanged; a third smaller font).
    options = subset.Options(glyph_names=True, recommended_glyphs=True, hinting=False)
    options.drop_tables += LAYOUT_TABLES + ["FFTM", "PfEd", "BDF", "meta", "MERG", "TSIV", "Zapf"]
    options.font_number = getattr(fontfile, "face_index", 0)
    font = subset.load_font(fontfile, options)
    subsetter = subset.Subsetter(options=options)
    subsetter.populate(gids=glyphs)
    subsetter.subset(font)
    out = io.BytesIO()
    font.save(out, reorderTables=False)
    font.close()
    return out.getvalue(), dict(subsetter.glyph_index_map)


def _cached(fontfile: Any, glyphs: Iterable[int]) -> tuple[bytes, dict[int, int]]:
    """:func:`_subset` of the base set plus ``glyphs``, from the per-process cache (computed on a miss)."""
    key = (fontfile, _base_glyphs(fontfile) | frozenset(int(g) for g in glyphs))
    if key not in _CACHE:
        _CACHE[key] = _subset(fontfile, key[1])
    return _CACHE[key]


def _cached_subset(results_type: type, fontfile: Any, glyphs: Iterable[int]) -> Any:
    """matplotlib's subsetting call, answered by :func:`_cached`."""
    data, index_map = _cached(fontfile, glyphs)
    return results_type(_FontBytes(data), dict(index_map))._as_cm()


def warm(font: Any) -> None:
    """Compute the base subset of ``font`` (an ``FT2Font``) now, in this process: processes forked after it (the
    report's figure pool) start with it cached."""
    from matplotlib.backends import _backend_pdf_ps as pdf_ps
    from matplotlib.font_manager import FontPath

    if hasattr(pdf_ps, "SubsetResults"):
        _cached(FontPath(font.fname, font.face_index), ())


@contextmanager
def lean_font_subsets() -> Iterator[None]:
    """Within the block, PDFs saved by matplotlib embed the cached lean subsets (see the module docstring)."""
    from matplotlib.backends import _backend_pdf_ps as pdf_ps

    results_type = getattr(pdf_ps, "SubsetResults", None)
    original = getattr(pdf_ps, "get_glyphs_subset", None)
    if results_type is None or original is None or not hasattr(results_type, "_as_cm"):
        yield  # another matplotlib: its own subsetter
        return
    pdf_ps.get_glyphs_subset = lambda fontfile, glyphs: _cached_subset(results_type, fontfile, glyphs)
    try:
        yield
    finally:
        pdf_ps.get_glyphs_subset = original
