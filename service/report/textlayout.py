"""One text layout per string, font and renderer kind while the report's figures are drawn.

matplotlib lays a text out (``Text._get_layout``: font look-up, the font's height tables, the cached width of each
line, alignment and rotation) every time anything asks for its extent: the constrained layout's two passes, each
axis placing its label and offset text, then the draw itself; with three renderers that is ~1,800 layouts of ~470
different texts per report, ~0.2 ms each. The layout is a pure function of the text's string and properties, the
figure's dpi and the renderer's kind (its type and dpi: a PDF or SVG renderer measures at 72 dpi, Agg at its own),
so :func:`shared_text_layout` answers repeats from a memo for the duration of a block. Texts it cannot key exactly
(wrapped text, whose lines depend on its position; TeX) are laid out by matplotlib as before. The numbers returned
are the very ones matplotlib computed, so the files drawn are byte-identical (a test checks).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

__all__ = ["shared_text_layout"]


def _key(text: Any, renderer: Any) -> tuple | None:
    """Everything ``Text._get_layout`` reads, or None when the text must be laid out afresh."""
    if text.get_wrap() or text.get_usetex():
        return None
    inner = getattr(renderer, "_renderer", renderer)  # a MixedModeRenderer draws through its current renderer
    return (type(inner), getattr(inner, "dpi", None), text.get_figure(root=True).dpi, text.get_text(),
            hash(text.get_fontproperties()),  # matplotlib's own FontProperties equality is equality of this hash
            text._parse_math, text._linespacing, text._get_multialignment(), text.get_rotation(),
            text.get_rotation_mode(), text._horizontalalignment, text._verticalalignment)


@contextmanager
def shared_text_layout() -> Iterator[None]:
    """Within the block, ``Text._get_layout`` answers a repeated (text, properties, renderer kind) from a memo; the
    memo and matplotlib's own method are back after it. Meant for the report's own single-threaded drawing."""
    from matplotlib.text import Text

    original = Text._get_layout
    memo: dict[tuple, tuple] = {}

    def get_layout(self: Text, renderer: Any) -> tuple:
        key = _key(self, renderer)
        if key is None:
            return original(self, renderer)
        if key not in memo:
            memo[key] = original(self, renderer)
        bbox, lines, box = memo[key]
        return bbox.frozen(), list(lines), box  # copies of the mutable parts, as a fresh layout gives

    Text._get_layout = get_layout
    try:
        yield
    finally:
        Text._get_layout = original
