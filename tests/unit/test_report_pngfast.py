"""The report's own PNG encoder (service/report/pngfast.py): files Pillow decodes to the very pixels given, with
the pixel density Pillow writes; inside ``fast_png_images`` the images matplotlib embeds in a PDF or an SVG keep
their pixels, and matplotlib's own encoders are back after the block. Figure 6's PixelImage rasterises to the
pixels imshow (interpolation "none") gives at 1:1, at whole and half-pixel offsets."""

from __future__ import annotations

import base64
import io
import re
import zlib

import numpy as np
import pytest
from matplotlib.backends import backend_pdf, backend_svg
from matplotlib.figure import Figure
from PIL import Image

from service.report import pngfast

RNG = np.random.default_rng(7)


@pytest.mark.parametrize("channels", [1, 3, 4])
def test_encode_png_decodes_to_the_same_pixels(channels):
    pixels = RNG.integers(0, 256, size=(37, 53, channels), dtype=np.uint8)
    pixels[5:20] = 255  # flat rows, as in a plot, next to noise
    image = Image.open(io.BytesIO(pngfast.encode_png(pixels, dpi=130)))
    assert image.mode == {1: "L", 3: "RGB", 4: "RGBA"}[channels]
    assert np.array_equal(np.asarray(image).reshape(pixels.shape), pixels)
    assert image.info["dpi"] == pytest.approx((130, 130), abs=0.01)


def test_encode_png_refuses_what_it_cannot_write():
    with pytest.raises(ValueError):
        pngfast.encode_png(np.zeros((4, 4, 2), np.uint8))
    with pytest.raises(ValueError):
        pngfast.encode_png(np.zeros((4, 4, 3), np.float64))


def _unfilter(data: bytes, width: int, channels: int) -> np.ndarray:
    """Scanlines filtered as pngfast writes them (row 0 none, the others up) back to pixels (h, w * c)."""
    rows = np.frombuffer(data, np.uint8).reshape(-1, width * channels + 1)
    assert rows[0, 0] == 0 and np.all(rows[1:, 0] == 2)
    return np.cumsum(rows[:, 1:], axis=0, dtype=np.uint8)  # uint8 sums wrap, undoing the modulo-256 differences


def test_pdf_images_keep_their_pixels_and_the_encoders_come_back():
    pixels = RNG.integers(0, 256, size=(24, 40, 3), dtype=np.uint8)  # > 256 colours: an RGB image, not indexed
    original_pdf, original_svg = backend_pdf.PdfFile._writePng, backend_svg.Image
    with pngfast.fast_png_images():
        data, bit_depth, palette = backend_pdf.PdfFile._writePng(None, Image.fromarray(pixels))
        assert backend_svg.Image is not original_svg
    assert (bit_depth, palette) == (8, None)
    assert np.array_equal(_unfilter(zlib.decompress(data), 40, 3), pixels.reshape(24, -1))
    assert backend_pdf.PdfFile._writePng is original_pdf and backend_svg.Image is original_svg


def _svg_images(pixels: np.ndarray, fast: bool) -> list[np.ndarray]:
    fig = Figure(figsize=(2, 2), dpi=72)
    fig.add_axes((0, 0, 1, 1)).imshow(pixels, interpolation="none")
    out = io.BytesIO()
    if fast:
        with pngfast.fast_png_images():
            fig.savefig(out, format="svg")
    else:
        fig.savefig(out, format="svg")
    found = re.findall(rb'data:image/png;base64,\s*([A-Za-z0-9+/=\s]+)"', out.getvalue())
    return [np.asarray(Image.open(io.BytesIO(base64.b64decode(b))).convert("RGBA")) for b in found]


def test_svg_images_keep_their_pixels():
    pixels = RNG.integers(0, 256, size=(30, 30, 3), dtype=np.uint8)
    fast, plain = _svg_images(pixels, True), _svg_images(pixels, False)
    assert len(fast) == len(plain) == 1
    assert np.array_equal(fast[0], plain[0])


@pytest.mark.parametrize("left", [0.5, 0.505])  # whole and half-pixel offsets at 100 dpi
def test_fig6_pixel_image_draws_what_imshow_draws(left):
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from service.report.meshfig import PixelImage

    rgb = RNG.integers(0, 256, size=(120, 90, 3), dtype=np.uint8)

    def raster(pixel: bool) -> np.ndarray:
        fig = Figure(figsize=(2, 2), dpi=100)
        ax = fig.add_axes((left / 2, 0.2, 0.9 / 2, 1.2 / 2))  # 90 x 120 pixels
        if pixel:
            ax.add_image(PixelImage(ax, rgb, extent=(0, 3, 4, 0)))
            ax.set(xlim=(0, 3), ylim=(4, 0))
        else:
            ax.imshow(rgb, extent=(0, 3, 4, 0), aspect="auto", interpolation="none")
        canvas = FigureCanvasAgg(fig)
        canvas.draw()
        return np.asarray(canvas.buffer_rgba()).copy()

    assert np.array_equal(raster(True), raster(False))
