"""docs/audit.ipynb runs top to bottom (nbclient, a kernel on this interpreter) and shows what it promises."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
NOTEBOOK = REPO / "docs" / "audit.ipynb"


def _kernel_spec(tmp_path: Path) -> str:
    """A kernel spec whose python is this interpreter (the .venv), in a private JUPYTER_PATH."""
    folder = tmp_path / "jupyter" / "kernels" / "scalescope-test"
    folder.mkdir(parents=True)
    (folder / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "scalescope test", "language": "python"}))
    return "scalescope-test"


@pytest.mark.slow  # ~30-60 s: 20 spectra, the audit with 200 bootstrap resamples, the report
def test_the_audit_notebook_runs(tmp_path, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    name = _kernel_spec(tmp_path)
    monkeypatch.setenv("JUPYTER_PATH", str(tmp_path / "jupyter"))
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))
    notebook = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(notebook, kernel_name=name, timeout=300,
                                     resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
    outputs = {}
    for index, cell in enumerate(notebook.cells):
        if cell.cell_type == "code":
            assert not [o for o in cell.outputs if o.output_type == "error"], cell.source
            outputs[index] = "".join(o.get("text", "") or o.get("data", {}).get("text/plain", "") for o in cell.outputs)
    text = "\n".join(outputs.values())
    assert "(20, 32)" in text and "(20, 20)" in text  # 20 shapes, HKS/WKS (2T = 32), mine (20,)
    assert "'mine'" in text and "HKS+WKS" in text  # the mAP of every descriptor
    assert "REPRODUCED" in text or "INCONCLUSIVE" in text or "CONTRADICTED" in text  # claim verdicts
    assert "'report.md'" in text and "'results.json'" in text and "'figures'" in text
    assert "fig2_pr.png" in text
