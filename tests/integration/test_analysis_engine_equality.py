"""The block engine reproduces the (T, N, N) suite's results.json to 1e-12 (every key), at N = 600 and 2,000.

Expected values: tests/fixtures/analysis_golden.json, written by ``python -m tests.golden_analysis`` with the old
implementation (commit 01ac27a) on the seeded inputs that this test regenerates (input digests are compared
first, so a different input can never pass or fail silently; for the solver-computed SHREC input the digest covers
names, labels and keys, see ``tests/golden_analysis.COMPUTED``).
"""

from __future__ import annotations

import json
import math

import pytest

from service.analysis import run_analysis
from tests.golden_analysis import COMPUTED, FIXTURE, INPUTS, RUN, input_digest

GOLDEN = json.loads(FIXTURE.read_text())


def assert_same(got, want, path="", tol=1e-12):
    """Every key of ``want`` present in ``got`` with the same value (floats to ``tol`` absolute)."""
    if isinstance(want, dict):
        assert isinstance(got, dict), path
        missing = set(want) - set(got)
        assert not missing, f"{path}: keys {sorted(missing)} missing"
        for k in want:
            assert_same(got[k], want[k], f"{path}.{k}", tol)
    elif isinstance(want, list):
        assert isinstance(got, list) and len(got) == len(want), f"{path}: length {len(got)} != {len(want)}"
        for i, (g, w) in enumerate(zip(got, want, strict=False)):
            assert_same(g, w, f"{path}[{i}]", tol)
    elif isinstance(want, float) and not isinstance(want, bool):
        assert isinstance(got, (int, float)) and math.isfinite(got), f"{path}: {got!r} != {want!r}"
        assert abs(got - want) <= tol, f"{path}: {got!r} != {want!r} (diff {got - want:.3g})"
    else:
        assert got == want, f"{path}: {got!r} != {want!r}"


def _check(name: str, runner=None) -> dict:
    coll = INPUTS[name](None)
    if name in COMPUTED:
        assert input_digest(coll, matrices=False) == GOLDEN[name]["digest_without_matrices"], \
            "the input's names, labels or keys are not those the fixture was made from"
    else:
        assert input_digest(coll) == GOLDEN[name]["digest"], "the seeded input is not the one the fixture was made from"
    doc = run_analysis(coll, **RUN, runner=runner)
    want = GOLDEN[name]["results"]
    want.pop("notes", None), doc.pop("notes")  # wording checked elsewhere; numbers here
    assert_same(doc, want)
    return doc


def test_synthetic_600_equals_the_old_suite():
    _check("synthetic-600")


@pytest.mark.slow
def test_synthetic_2000_equals_the_old_suite():
    _check("synthetic-2000")


@pytest.mark.slow
def test_shrec_600_equals_the_old_suite():
    from tests.helpers import shared_dataset

    shared_dataset("shrec11-simplified")
    _check("shrec-600")
