"""import scalescope: the audit's whole report (report.md, report.html, results.json, figures) from arrays."""

from __future__ import annotations

import json

import scalescope as ss
from tests.unit.test_library import _arrays


def test_report_and_results_json(tmp_path):
    X, Y, labels = _arrays(2)
    result = ss.audit({"WKS": X, "mine": Y}, labels, n_boot=20, n_shapley=0, n_random=3)
    report = result.report(tmp_path / "out")
    assert report.name == "report.md" and report.read_text().strip()
    assert (tmp_path / "out" / "report.html").is_file()
    assert json.loads((tmp_path / "out" / "results.json").read_text())["config"]["descriptors"] == ["WKS", "mine"]
    assert any((tmp_path / "out" / "figures").glob("*.png"))

