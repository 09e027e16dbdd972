"""The README's "Audit your own descriptors" walkthrough, run as written (smaller dataset) against PostgreSQL.

The README's sh block is extracted and executed line by line up to `descriptors list` (the analysis line belongs
to the per-descriptor suite and is only checked for its documented form); the example exporter's file is what
gets imported.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys

import numpy as np
import pytest

from tests.helpers import REPO, unique_name

pytestmark = pytest.mark.services


def readme_block() -> list[str]:
    text = (REPO / "README.md").read_text()
    section = text.split("## Audit your own descriptors", 1)[1].split("\n## ", 1)[0]
    block = re.search(r"```sh\n(.*?)```", section, re.S).group(1)
    return [line.split("  #", 1)[0].strip() for line in block.splitlines() if line.strip()]


def test_readme_walkthrough_exports_imports_and_lists(pg_settings, tmp_path):
    lines = readme_block()
    assert any(line.startswith("python docs/examples/export_descriptors.py") for line in lines)
    assert lines[-1] == "scalescope analyze synthetic --descriptor D2 --out demo/d2-report"
    dataset = unique_name("readme")
    env = {**os.environ, "DATABASE_URL": pg_settings.database_url, "OPENBLAS_NUM_THREADS": "1"}
    scalescope = str(REPO / ".venv" / "bin" / "scalescope") if (REPO / ".venv" / "bin" / "scalescope").exists() \
        else "scalescope"
    outputs = []
    for line in lines[:-1]:
        line = line.replace("--classes 10 --per-class 10", "--classes 3 --per-class 3")
        argv = shlex.split(line)
        # the dataset NAME "synthetic" (not the `dataset synthetic` subcommand) becomes this test's own name
        argv = [dataset if a == "synthetic" and argv[i - 1] != "dataset" else a for i, a in enumerate(argv)]
        argv[0] = {"scalescope": scalescope, "python": sys.executable}[argv[0]]
        argv = [str(REPO / a) if a.startswith("docs/") else a for a in argv]  # run from the repository root
        proc = subprocess.run(argv, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, (line, proc.stderr[-2000:])
        outputs.append(proc.stdout)

    # the exported file follows the format and is what was stored
    exported = np.load(tmp_path / "demo" / "d2.npz")
    assert exported["X"].shape == (9, 16) and exported["scales"].tolist() == list(range(16))
    imported = next(o for o in outputs if o.startswith("imported 'D2'"))
    assert "9 shapes x 16 dims, 16 scales (9 matched to stored shapes, 0 new descriptor-only)" in imported
    assert "D2" in outputs[-1] and " 16 " in outputs[-1]

    from service.storage import repository as repo
    from service.storage.db import session_scope

    with session_scope(pg_settings) as session:
        ds = repo.require_dataset(session, dataset)
        matrix = repo.load_descriptor_set_matrix(session, ds.id, "D2")
    assert matrix.names == exported["names"].tolist()  # ingest order = labels.csv order
    np.testing.assert_array_equal(matrix.X, exported["X"].astype(np.float64))
    assert matrix.labels == exported["labels"].tolist()
