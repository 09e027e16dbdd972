"""The report drawn in the forked pool of figure processes writes the same files as drawn in this process."""

from __future__ import annotations

from service.report import report_files, write_report
from tests.unit.test_report import make_results, sphere_provider


def test_pool_and_serial_rendering_write_identical_files(tmp_path):
    results = make_results(seed=4)
    a, b = tmp_path / "pool", tmp_path / "serial"
    write_report(results, a, mesh_provider=sphere_provider(), processes=2)
    write_report(results, b, mesh_provider=sphere_provider(), processes=1)
    fa, fb = report_files(a), report_files(b)
    assert sorted(fa) == sorted(fb) and len(fa) == 5 * 3 + len([n for n in fa if n.startswith("tables/")])
    assert all(fa[n] == fb[n] for n in fa), [n for n in fa if fa[n] != fb[n]]
    assert (a / "report.md").read_text() == (b / "report.md").read_text()

