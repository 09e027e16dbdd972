"""PNG encoding for the report's figures at a third of Pillow's cost: the same pixels, files about as large.

Pillow's PNG encoder picks a filter per row by trying all five (adaptive filtering), which costs ~3x zlib itself
on a figure's raster (52 ms of a 1690 x 1287 RGB image at ``compress_level=1``, 16 ms here). Plots are mostly
flat colour, for which the "up" filter (each row minus the row above, one NumPy subtraction) compresses within a
few percent of the adaptive choice at zlib level 1. :func:`encode_png` writes such a PNG; :func:`fast_png_images`
makes matplotlib's PDF and SVG backends use it, for the duration of a ``savefig``, for the images they embed
(PDF: RGB and grey images written with the PNG predictors; SVG: inline base64 PNGs, RGB when fully opaque).
Palette images and any other image matplotlib writes go through Pillow as before. Decoded pixels are equal either
way (a test checks).
"""

from __future__ import annotations

import io
import struct
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

__all__ = ["encode_png", "fast_png_images"]

LEVEL = 1  # zlib level: level 6 is 3x slower for ~15 % smaller image data
_COLOUR_TYPES = {1: 0, 3: 2, 4: 6}  # channels -> PNG colour type (grey, RGB, RGBA)


def _chunk(tag: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)


def filtered_rows(pixels: np.ndarray) -> bytes:
    """The PNG scanlines of ``pixels`` (h, w, c) uint8, filter byte first: row 0 unfiltered, every other row "up"
    (minus the row above, modulo 256)."""
    h = pixels.shape[0]
    rows = np.ascontiguousarray(pixels).reshape(h, -1)
    out = np.empty((h, rows.shape[1] + 1), np.uint8)
    out[:, 0] = 2
    out[0, 0] = 0
    out[0, 1:] = rows[0]
    np.subtract(rows[1:], rows[:-1], out=out[1:, 1:])  # uint8 arithmetic wraps, as the filter's modulo wants
    return out.tobytes()


def encode_png(pixels: np.ndarray, dpi: float | None = None) -> bytes:
    """A PNG file of ``pixels`` (h, w) or (h, w, 1 | 3 | 4) uint8 (grey, RGB, RGBA), with the pixel density of
    ``dpi`` (pHYs, as Pillow writes it) when given."""
    pixels = np.asarray(pixels)
    if pixels.ndim == 2:
        pixels = pixels[:, :, None]
    if pixels.dtype != np.uint8 or pixels.ndim != 3 or pixels.shape[2] not in _COLOUR_TYPES:
        raise ValueError(f"encode_png takes (h, w, 1|3|4) uint8 pixels, got {pixels.shape} {pixels.dtype}")
    h, w, c = pixels.shape
    parts = [b"\x89PNG\r\n\x1a\n", _chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, _COLOUR_TYPES[c], 0, 0, 0))]
    if dpi:
        per_metre = int(dpi / 0.0254 + 0.5)
        parts.append(_chunk(b"pHYs", struct.pack(">IIB", per_metre, per_metre, 1)))
    parts += [_chunk(b"IDAT", zlib.compress(filtered_rows(pixels), LEVEL)), _chunk(b"IEND", b"")]
    return b"".join(parts)


class _SvgPng:
    """What matplotlib's SVG backend does with ``Image.fromarray(im)``: ``save`` it as a PNG (file or buffer)."""

    def __init__(self, pixels: np.ndarray) -> None:
        self._pixels = pixels

    def save(self, fp: Any, format: str | None = None) -> None:  # noqa: A002 (Pillow's name)
        pixels = self._pixels
        if pixels.ndim == 3 and pixels.shape[2] == 4 and bool(np.all(pixels[:, :, 3] == 255)):
            pixels = pixels[:, :, :3]  # opaque: RGB, a quarter less to filter, compress and base64
        data = encode_png(pixels)
        if isinstance(fp, io.IOBase):
            fp.write(data)
        else:
            with open(fp, "wb") as file:
                file.write(data)


class _SvgImageModule:
    """Stands in for ``PIL.Image`` inside matplotlib's SVG backend (which only calls ``fromarray(...).save``)."""

    @staticmethod
    def fromarray(pixels: np.ndarray) -> _SvgPng:
        return _SvgPng(np.asarray(pixels))


def _pdf_png(original: Any) -> Any:
    """A ``PdfFile._writePng`` that encodes RGB and grey images itself and leaves the others to ``original``."""

    def write_png(self: Any, img: Any) -> tuple[bytes, int | None, bytes | None]:
        if img.mode not in ("RGB", "L"):
            return original(self, img)
        return zlib.compress(filtered_rows(np.asarray(img).reshape(img.height, img.width, -1)), LEVEL), 8, None

    return write_png


@contextmanager
def fast_png_images() -> Iterator[None]:
    """Within the block, the images matplotlib embeds in PDF and SVG files are encoded by :func:`encode_png`'s
    filter and zlib level (see the module docstring). Process-wide while it lasts: meant for the report's own
    single-threaded ``savefig`` calls."""
    from matplotlib.backends import backend_pdf, backend_svg

    original_pdf, original_svg = backend_pdf.PdfFile._writePng, backend_svg.Image
    if not callable(original_pdf) or not hasattr(original_svg, "fromarray"):
        yield  # another matplotlib: its own encoders
        return
    backend_pdf.PdfFile._writePng = _pdf_png(original_pdf)
    backend_svg.Image = _SvgImageModule
    try:
        yield
    finally:
        backend_pdf.PdfFile._writePng = original_pdf
        backend_svg.Image = original_svg
