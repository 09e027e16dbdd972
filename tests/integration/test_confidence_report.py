"""The rendered report opens with the claims' summary and lists every claim with its verdict."""

from __future__ import annotations

from service.report import write_report
from service.report.claims import CLAIM_IDS
from tests.unit import test_confidence as unit

suites = unit.suites  # the fixture: the suite run on the help and hurt cases


def test_the_report_opens_with_the_summary_and_lists_every_claim(suites, tmp_path):
    text = write_report(suites["hurt"], tmp_path).read_text()
    head = text.split("## The paper's claims on this data")[0]
    assert "**Summary.** Of the paper's" in head and "`weighting_improves_overall`" in head  # it fails: named
    for key in CLAIM_IDS:
        line = next(line for line in text.splitlines() if f"`{key}` —" in line)
        assert line.startswith("- **")
    assert "resampling *classes*" in text and "Holm" in text
    assert (tmp_path / "figures" / "fig3_saliency.png").is_file()

