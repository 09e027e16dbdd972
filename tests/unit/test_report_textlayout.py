"""The report's text-layout memo (service/report/textlayout.py) changes nothing drawn: a figure with rotated,
multi-line, aligned and repeated texts gives the same PNG, PDF and SVG bytes with and without it, and matplotlib's
own layout method is back after the block."""

from __future__ import annotations

import functools
import io
from contextlib import nullcontext

import pytest
from matplotlib import rc_context
from matplotlib.figure import Figure
from matplotlib.text import Text

from service.report.figures import STYLE
from service.report.textlayout import shared_text_layout


def _figure() -> Figure:
    fig = Figure(figsize=(4, 3), layout="constrained")
    ax_a, ax_b = fig.subplots(1, 2)
    ax_a.plot([0, 1, 2], [1, 3, 2], label="one")
    ax_a.set_yticks([1, 2, 3], ["short", "a longer label", "two\nlines"], rotation=90, va="center",
                    multialignment="center")
    ax_a.set(xlabel="x (same text)", ylabel="y")
    ax_b.set(xlabel="x (same text)", title="right")
    ax_b.text(0.5, 0.5, "centred, 30°", rotation=30, ha="center", va="center", transform=ax_b.transAxes)
    for k, (angle, ha) in enumerate([(0, "left"), (45, "left"), (45, "right"), (90, "center")]):
        ax_b.text(0.2 * k, 0.8, "same text", rotation=angle, ha=ha)  # equal strings: the memo must tell them apart
    ax_b.text(0.1, 0.1, "wrapped " * 12, wrap=True, fontsize=7)  # laid out afresh: its lines depend on its place
    ax_a.legend(loc="best")
    return fig


@functools.cache  # drawn once per setting for the three tests
def _files(memo: bool) -> dict[str, bytes]:
    out = {}
    metadata = {"pdf": {"CreationDate": None}, "svg": {"Date": None}, "png": {}}
    with rc_context({**STYLE, "svg.hashsalt": "t"}):
        fig = _figure()
        for ext in ("png", "pdf", "svg"):
            buf = io.BytesIO()
            with shared_text_layout() if memo else nullcontext():
                fig.savefig(buf, format=ext, dpi=100, metadata=metadata[ext])
            out[ext] = buf.getvalue()
    return out


@pytest.mark.parametrize("ext", ["png", "pdf", "svg"])
def test_the_memo_draws_the_same_bytes(ext):
    assert _files(memo=True)[ext] == _files(memo=False)[ext]


def test_the_memo_answers_repeats_and_is_gone_after_the_block():
    original = Text._get_layout
    calls = []

    def counting(self, renderer):
        calls.append(self.get_text())
        return original(self, renderer)

    Text._get_layout = counting
    try:
        with rc_context(STYLE), shared_text_layout():
            _figure().savefig(io.BytesIO(), format="png")
        assert Text._get_layout is counting  # put back as it was found
        with_memo = len(calls)
        calls.clear()
        with rc_context(STYLE):
            _figure().savefig(io.BytesIO(), format="png")
        assert 0 < with_memo < len(calls)
    finally:
        Text._get_layout = original
