"""``scalescope bench descriptors --quick`` in a subprocess writes a valid results document and leaves the
checkout's measured results untouched."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from tests.unit.test_bench_cli import REPO, _mtime


def test_quick_descriptor_benchmark_writes_valid_json(tmp_path):
    scalescope = Path(sys.executable).with_name("scalescope")
    before = _mtime(REPO / "bench" / "results" / "descriptors.json")
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    done = subprocess.run([str(scalescope), "bench", "descriptors", "--quick", "--results", str(tmp_path)],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    doc = json.loads((tmp_path / "descriptors.json").read_text())
    assert doc["benchmark"] == "descriptors"
    assert doc["machine"]["cores"] == os.cpu_count()
    assert doc["machine"]["OPENBLAS_NUM_THREADS"] == "1"
    assert len(doc["rows"]) == 2
    for row in doc["rows"]:
        assert row["n_sets"] == 18
        assert row["n_vertices"] == 642
        # the cached spectrum truncated per K gives the descriptors of a fresh solve at that K
        assert row["max_abs_descriptor_diff"] < 1e-8
        assert all(t > 0 for t in row["median_wall_s"].values())
    assert doc["summary"]["median_ratio_cached_vs_per_K"] > 0
    # --results honoured: the measured results in the checkout are untouched by a smoke run
    assert _mtime(REPO / "bench" / "results" / "descriptors.json") == before

