"""Runs you can browse and compare, and a report's files: the /analyses list, the comparison of up to 8 analyses
(server side and in headless Chromium), the running analysis' stage and fraction, and GET .../files."""

from __future__ import annotations

import csv
import io
import json
import re
import threading
import time
from dataclasses import replace

import pytest

from tests.system.test_browser import browser  # noqa: F401  (the headless Chromium fixture)
from tests.web_helpers import HOSTILE_LABEL, build_web_data

pytestmark = [pytest.mark.services, pytest.mark.shared]
INLINE_SCRIPT = re.compile(r"<script(?![^>]*\bsrc=)(?![^>]*application/json)[^>]*>", re.I)


@pytest.fixture(scope="module")
def web_settings(pg_settings):
    return replace(pg_settings, log_level="WARNING")


@pytest.fixture(scope="module")
def runs(web_settings):
    """One dataset, three finished analyses (seeds 0, 1 and T = 16) and one queued."""
    from service.storage import repository as repo
    from service.storage.db import session_scope
    from workers.tasks import analysis_parameters, run_analysis_job

    data = build_web_data(web_settings)
    ids = [data.analysis_id]
    with session_scope(web_settings) as session:
        dataset = repo.get_dataset(session, data.dataset_name)
        for seed, T in ((1, web_settings.t), (0, 16)):
            params = analysis_parameters(K=web_settings.k, T=T, seed=seed, n_random=3)
            ids.append(repo.create_analysis(session, dataset, params).id)
        queued = repo.create_analysis(session, dataset, analysis_parameters(K=web_settings.k, T=web_settings.t,
                                                                            seed=7, n_random=3)).id
    for analysis_id in ids[1:]:
        run_analysis_job(analysis_id, settings=web_settings)
    return data, ids, queued


@pytest.fixture(scope="module")
def client(web_settings):
    from api import create_app

    return create_app(web_settings).test_client()


def page(client, path: str, status: int = 200) -> str:
    response = client.get(path)
    assert response.status_code == status, (path, response.get_data(as_text=True)[:500])
    text = response.get_data(as_text=True)
    if status == 200:
        assert not INLINE_SCRIPT.search(text), f"{path} has an inline script"
    return text


def test_runs_page_lists_every_analysis_with_parameters_metrics_and_verdicts(client, runs, web_settings):
    from service.storage import repository as repo
    from service.storage.db import session_scope

    data, ids, queued = runs
    text = page(client, "/analyses")
    rows = {int(m.group(1)): m.group(0) for m in re.finditer(r'<tr data-analysis-id="(\d+)".*?</tr>', text, re.S)}
    assert set(ids) | {queued} <= set(rows)
    with session_scope(web_settings) as session:
        results = repo.get_analysis(session, ids[2]).results
    row = rows[ids[2]]
    assert f'data-value="{results["retrieval"]["WKS"]["mAP"]}"' in row  # the primary's mAP, exact for sorting
    reproduced = sum(c["verdict"] == "REPRODUCED" for c in results["claims"])
    assert re.search(rf'class="num verdict-count" data-value="{reproduced}"', row)
    assert '<td class="num" data-value="16">16</td>' in row  # T
    assert "disabled" in rows[queued] and "queued" in rows[queued]
    assert HOSTILE_LABEL not in text


def test_compare_up_to_eight_side_by_side(client, runs):
    data, ids, _ = runs
    text = page(client, f"/analyses/compare?ids={','.join(map(str, ids))}")
    blob = text.split('<script type="application/json" id="compare-data">')[1].split("</script>")[0]
    doc = json.loads(blob)
    assert [r["id"] for r in doc["runs"]] == ids
    wks = [r["saliency"]["WKS"] for r in doc["runs"]]
    assert [len(w["values"]) for w in wks] == [32, 32, 16]
    # the scales' own values: WKS energies above ln lambda_1 from 0 to the median ln(lambda_K / lambda_1)
    assert wks[0]["scale"]["values"][0] == 0 and wks[0]["scale"]["values"][-1] > 1
    assert wks[2]["scale"]["values"][-1] == pytest.approx(wks[0]["scale"]["values"][-1])  # same K: same range
    hks = doc["runs"][0]["saliency"]["HKS"]["scale"]["values"]
    assert hks[-1] == 0 and hks[0] < 0
    params = text.split('id="compare-params"')[1].split("</table>")[0]
    differing = re.findall(r'<tr class="differs"><th scope="row">([^<]+)</th>', params)
    assert {"seed", "T"} <= set(differing) and "K" not in differing
    retrieval = text.split('id="compare-retrieval"')[1].split("</table>")[0]
    assert retrieval.count("Δ mAP") == len(ids) - 1 and "WKS saliency-weighted" in retrieval
    verdicts = text.split('id="compare-verdicts"')[1].split("</table>")[0]
    assert verdicts.count('<tr data-claim="') == len(doc["runs"][0]["claims"])


def test_compare_refuses_bad_ids(client, runs):
    data, ids, _ = runs
    for query in ("", "ids=", "ids=a,b", f"ids={','.join(str(ids[0]) for _ in range(1))},x",
                  "ids=" + ",".join(str(i) for i in range(1, 10))):
        assert client.get(f"/analyses/compare?{query}").status_code == 400, query
    assert client.get("/analyses/compare?ids=2147483000").status_code == 404
    text = page(client, f"/analyses/compare?ids={ids[0]}")
    blob = text.split('id="compare-data">')[1].split("</script>")[0]
    assert "<" not in blob and json.loads(blob)["runs"][0]["id"] == ids[0]  # nothing can close the JSON block


def test_report_files_are_listed_and_served(client, runs):
    data, ids, queued = runs
    listing = client.get(f"/api/v1/analyses/{ids[0]}/files").get_json()
    paths = {f["path"]: f for f in listing}
    for stem in ("fig2_pr", "fig3_saliency", "fig4_fingerprints", "fig5_overlap", "fig6_wks_vertices"):
        assert {f"figures/{stem}.{ext}" for ext in ("png", "pdf", "svg")} <= set(paths)
    assert {"tables/table2_retrieval.tex", "tables/table2_retrieval.csv"} <= set(paths)
    for path, f in paths.items():
        response = client.get(f"/api/v1/analyses/{ids[0]}/files/{path}")
        assert response.status_code == 200 and len(response.data) == f["size"] > 0, path
        assert response.mimetype == f["media_type"]
    assert paths["figures/fig2_pr.pdf"]["media_type"] == "application/pdf"
    rows = list(csv.reader(io.StringIO(client.get(f"/api/v1/analyses/{ids[0]}/files/tables/table2_retrieval.csv")
                                       .get_data(as_text=True))))
    assert rows[0][0] == "Method" and any(r[0] == "WKS" for r in rows)
    png = client.get(f"/api/v1/analyses/{ids[0]}/figures/fig2_pr.png")  # the old URL still works
    same = client.get(f"/api/v1/analyses/{ids[0]}/files/figures/fig2_pr.png").data
    assert png.status_code == 200 and png.data == same
    doc = client.get(f"/api/v1/analyses/{ids[0]}").get_json()
    assert sorted(doc["figures"]) == ["fig2_pr", "fig3_saliency", "fig4_fingerprints", "fig5_overlap",
                                      "fig6_wks_vertices"]  # the PNG figures, as before
    assert client.get(f"/api/v1/analyses/{ids[0]}/files/figures/fig2_pr.png%00").status_code in (400, 404)
    for bad in ("figures/../report.md", "figures/fig2_pr.exe", "tables/nothing.tex", "report.md",
                "figures/sub/fig2_pr.png", "figures/fig2_pr.png.tex"):
        response = client.get(f"/api/v1/analyses/{ids[0]}/files/{bad}")
        assert response.status_code == 404, bad
        assert response.get_json()["code"] == "report_file_not_found"
    assert client.get(f"/api/v1/analyses/{ids[0]}/figures/fig2_pr.pdf.png").status_code == 404
    assert client.get(f"/api/v1/analyses/{queued}/files").status_code == 409
    assert client.get("/api/v1/analyses/2147483000/files").status_code == 404
    spec = client.get("/openapi.json").get_json()["paths"]
    assert "/api/v1/analyses/{analysis_id}/files" in spec and "/api/v1/analyses/{analysis_id}/files/{path}" in spec


def test_export_writes_every_format_and_table(runs, web_settings, tmp_path):
    from service.usecases import export_analysis

    data, ids, _ = runs
    export_analysis(ids[0], tmp_path, settings=web_settings)
    assert (tmp_path / "figures" / "fig4_fingerprints.svg").is_file()
    assert (tmp_path / "figures" / "fig4_fingerprints.pdf").read_bytes()[:5] == b"%PDF-"
    assert "\\toprule" in (tmp_path / "tables" / "table2_retrieval.tex").read_text()
    html = (tmp_path / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 5


# ---- in headless Chromium -----------------------------------------------------------------------------------------
@pytest.fixture()
def served(web_settings, runs):
    """The dashboard on a loopback port (werkzeug in a thread, over this session's database)."""
    from werkzeug.serving import make_server

    from api import create_app

    server = make_server("127.0.0.1", 0, create_app(web_settings), threaded=True)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_port}"
    finally:
        server.shutdown()
        thread.join(10)


@pytest.mark.browser
def test_browse_sort_filter_and_compare_in_chromium(browser, served, runs):  # noqa: F811
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    data, ids, queued = runs
    wait = WebDriverWait(browser, 60, poll_frequency=0.2)
    browser.get(f"{served}/analyses")
    visible = lambda: [int(r.get_attribute("data-analysis-id")) for r in  # noqa: E731
                       browser.find_elements(By.CSS_SELECTOR, "#runs tbody tr[data-analysis-id]") if r.is_displayed()]
    header = {th.text.strip(): th for th in browser.find_elements(By.CSS_SELECTOR, "#runs thead th")}
    header["T"].click()  # numbers sort descending first
    order = visible()
    assert order.index(ids[2]) > order.index(ids[0])  # T = 16 after T = 32
    header["#"].click()
    header["#"].click()
    assert visible()[:0] == [] and sorted(visible()) == visible()  # ascending ids
    browser.find_element(By.ID, "runs-text").send_keys(data.dataset_name)
    assert set(visible()) == set(ids) | {queued}
    browser.find_element(By.ID, "runs-status").send_keys("done")
    wait.until(lambda d: queued not in visible())
    for analysis_id in ids:
        browser.find_element(By.CSS_SELECTOR, f'input.pick[value="{analysis_id}"]').click()
    browser.find_element(By.ID, "runs-compare").click()
    wait.until(lambda d: "/analyses/compare" in d.current_url and d.find_elements(By.CSS_SELECTOR, "svg.compare-chart"))
    charts = {c.get_attribute("data-kind"): c for c in browser.find_elements(By.CSS_SELECTOR, "svg.compare-chart")}
    assert {"HKS", "WKS"} <= set(charts)
    curves = charts["WKS"].find_elements(By.CSS_SELECTOR, "polyline.curve")
    assert [int(c.get_attribute("data-analysis-id")) for c in curves] == ids

    def last_x(kind: str, analysis_id: int) -> float:
        selector = f'svg[data-kind="{kind}"] polyline[data-analysis-id="{analysis_id}"]'
        line = browser.find_element(By.CSS_SELECTOR, selector)
        return float(line.get_attribute("points").split()[-1].split(",")[0])

    # relative position: T = 32 and T = 16 end at the same x
    assert last_x("WKS", ids[0]) == pytest.approx(last_x("WKS", ids[2]), abs=0.2)
    browser.find_element(By.CSS_SELECTOR, 'input[name=axis][value="values"]').click()
    wait.until(lambda d: d.find_element(By.ID, "compare-charts").get_attribute("data-mode") == "values")
    assert "e − ln λ1" in browser.find_element(By.CSS_SELECTOR, 'svg[data-kind="WKS"]').text
    assert last_x("WKS", ids[0]) == pytest.approx(last_x("WKS", ids[2]), abs=0.2)  # same K: same energy range
    rows = browser.find_elements(By.CSS_SELECTOR, "#compare-verdicts tr[data-claim]")
    browser.find_element(By.ID, "compare-only-differences").click()
    shown = [r for r in rows if r.is_displayed()]
    assert len(shown) == sum("differs" in (r.get_attribute("class") or "") for r in rows) < len(rows)
    errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
    assert not errors, errors[:3]


@pytest.mark.browser
def test_running_analysis_shows_stage_and_fraction_in_chromium(browser, served, runs, web_settings):  # noqa: F811
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    from service.storage import repository as repo
    from service.storage.db import session_scope

    _, _, queued = runs
    browser.get(f"{served}/analyses/{queued}")
    assert browser.find_element(By.ID, "analysis-stage").text == "waiting for a worker"
    with session_scope(web_settings) as session:
        repo.set_analysis_progress(session, queued, stage="saliency", progress=0.42, status="running")
    wait = WebDriverWait(browser, 60, poll_frequency=0.2)
    wait.until(lambda d: d.find_element(By.ID, "analysis-stage").text == "saliency")
    assert browser.find_element(By.ID, "analysis-pct").text == "42%"
    assert float(browser.find_element(By.ID, "analysis-progress").get_attribute("value")) == pytest.approx(0.42)
    assert browser.find_element(By.ID, "analysis-status").text == "running"
    with session_scope(web_settings) as session:
        repo.set_analysis_progress(session, queued, stage="writing report", progress=0.9)
    wait.until(lambda d: d.find_element(By.ID, "analysis-pct").text == "90%")
    with session_scope(web_settings) as session:  # leave it queued for the other tests of the module
        repo.set_analysis_progress(session, queued, stage="", progress=0.0, status="queued")
    time.sleep(0.1)
