"""scalescope analyses list and scalescope report against a stored analysis whose results and figures come from a
real audit rendered for the test (SQLite)."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from cli import cli
from tests.unit import test_cli_consistency as unit

sqlite_env, toy = unit.sqlite_env, unit.toy  # the fixtures: a SQLite database, a dataset of 8 meshes in it


@pytest.fixture()
def stored(toy, sqlite_env, tmp_path):
    """One finished analysis of ``toy`` stored as the job stores it: the results document and figures of a real
    ``scalescope.audit`` run."""
    import scalescope as ss
    from service.storage import repository as repo
    from service.storage.db import session_scope

    rng = np.random.default_rng(0)
    X = np.abs(rng.normal(size=(8, 8)) + np.repeat([[0.0], [1.0]], 4, axis=0).repeat(2, axis=0)[:8])
    result = ss.audit({"mine": X}, [f"c{i % 2}" for i in range(8)], n_boot=20, n_shapley=0, n_random=3)
    out = result.report(tmp_path / "made")
    with session_scope(sqlite_env) as session:
        analysis = repo.create_analysis(session, repo.require_dataset(session, "toy"),
                                        {"K": 100, "T": 32, "seed": 0, "descriptors": ["mine"], "n_boot": 20})
        analysis.results, analysis.report, analysis.status = result.to_dict(), out.read_text(), "done"
        repo.replace_figures(session, analysis.id, {p.name: p.read_bytes()
                                                    for p in (tmp_path / "made" / "figures").glob("*.png")})
        analysis_id = analysis.id
    return {"analysis_id": analysis_id, "mAP": result.mAP, "figures": sorted(
        p.name for p in (tmp_path / "made" / "figures").glob("*.png"))}



@pytest.mark.slow  # ~15-40 s: a real audit and its report are rendered to be stored
def test_analyses_list_and_report_from_the_database(stored, sqlite_env, tmp_path):
    listed = CliRunner().invoke(cli, ["analyses", "list"])
    assert listed.exit_code == 0, listed.output
    assert f"{stored['analysis_id']:>5}  toy  done" in listed.output
    assert f"mine={stored['mAP']['mine']:.3f}" in listed.output and "seed=0" in listed.output
    as_json = CliRunner().invoke(cli, ["analyses", "list", "--json", "--dataset", "toy"])
    assert '"verdicts"' in as_json.output and '"mine"' in as_json.output
    assert "no dataset named 'nope'" in str(CliRunner().invoke(cli, ["analyses", "list", "--dataset", "nope"])
                                            .exception)
    out = tmp_path / "exported"
    written = CliRunner().invoke(cli, ["report", str(stored["analysis_id"]), "--out", str(out)])
    assert written.exit_code == 0, written.output
    assert (out / "report.md").read_text().strip() and (out / "report.html").is_file()
    assert sorted(p.name for p in (out / "figures").glob("*.png")) == stored["figures"]

