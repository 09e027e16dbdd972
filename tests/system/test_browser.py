"""The dashboard in a real browser: headless Chromium (Debian's chromium + chromium-driver, through Selenium)
against a live gunicorn on the real PostgreSQL with a real Celery worker.

One journey, as a new user makes it: enter the key, create a dataset, upload meshes through the form (a class
per file, one of them hostile HTML) and watch them reach done without a reload, start an analysis and see the
report page appear, compare it with a second analysis, open a mesh page: the WebGL canvas is drawn (its pixels
are not uniform), moving the scale slider changes it, the nearest shapes show as thumbnails. No page may log a
console error. Screenshots of every page go to a temporary folder, or to $SCALESCOPE_SCREENSHOT_DIR when set
(``SCALESCOPE_SCREENSHOT_DIR=docs/screenshots`` refreshes the README's pictures; a plain test run leaves the checkout
unchanged).
"""

from __future__ import annotations

import io
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import requests

from tests.helpers import WorkerProcess, create_key, shrec_subset, unique_name
from tests.web_helpers import HOSTILE_LABEL, build_web_data

pytestmark = [pytest.mark.browser, pytest.mark.services, pytest.mark.shared, pytest.mark.timeout(900)]
REPO = Path(__file__).resolve().parents[2]
SHOTS = Path(os.environ.get("SCALESCOPE_SCREENSHOT_DIR") or Path(tempfile.gettempdir()) / "scalescope-screenshots")
TASK_TIME_LIMIT = 300  # a loaded machine must not hit the hard limit mid-analysis
WAIT = 240  # seconds any one step may take at most


def _chromium() -> tuple[str, str] | None:
    names = ("chromium", "chromium-browser", "google-chrome")
    browser = next((shutil.which(n) for n in names if shutil.which(n)), None)
    driver = shutil.which("chromedriver")
    return (browser, driver) if browser and driver else None


@pytest.fixture()
def browser(tmp_path):
    found = _chromium()
    if found is None:
        pytest.skip("no Chromium: apt-get install -y chromium chromium-driver (.ci/run does it as root)")
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        pytest.skip("selenium is not installed (the dev extra)")
    options = webdriver.ChromeOptions()
    options.binary_location = found[0]
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-dev-shm-usage",
                "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--window-size=1360,1000",
                f"--user-data-dir={tmp_path / 'chromium-profile'}"):
        options.add_argument(arg)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(found[1], log_output=str(tmp_path / "chromedriver.log")),
                              options=options)
    driver.set_page_load_timeout(60)
    try:
        yield driver
    finally:
        driver.quit()


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def start_gunicorn(env: dict, log_path: Path) -> tuple[subprocess.Popen, str]:
    """gunicorn (2 workers x 4 threads) on a free loopback port, once /readyz answers 200."""
    port = free_port()
    with open(log_path, "wb") as log:
        server = subprocess.Popen([sys.executable, "-m", "gunicorn", "-w", "2", "--threads", "4", "-b",
                                   f"127.0.0.1:{port}", "api.wsgi:app"], cwd=REPO, env=env, stdout=log,
                                  stderr=subprocess.STDOUT, start_new_session=True)
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while True:
        try:
            if requests.get(f"{base}/readyz", timeout=5).status_code == 200:
                return server, base
        except requests.RequestException:
            pass
        if server.poll() is not None or time.monotonic() > deadline:
            stop(server)
            raise RuntimeError(f"gunicorn did not become ready:\n{log_path.read_text()[-3000:]}")
        time.sleep(0.2)


def stop(server: subprocess.Popen) -> None:
    server.terminate()
    try:
        server.wait(15)
    except subprocess.TimeoutExpired:
        server.kill()


@pytest.fixture()
def live(celery_env, api_settings, tmp_path):
    """gunicorn and a Celery worker (2 processes) on this session's database, broker and queue."""
    from workers.celery_app import app, configure

    configure(app, replace(celery_env.settings, task_time_limit=TASK_TIME_LIMIT))
    env = {**celery_env.env, "SCALESCOPE_TASK_TIME_LIMIT": str(TASK_TIME_LIMIT), "SCALESCOPE_LOG_LEVEL": "WARNING"}
    worker = WorkerProcess(replace(celery_env, env=env), tmp_path / "worker.log", concurrency=2)
    server = None
    try:
        worker.wait_ready()
        server, base = start_gunicorn(env, tmp_path / "gunicorn.log")
        yield base
    finally:
        if server is not None:
            stop(server)
        worker.stop()
        configure(app, celery_env.settings)


class Page:
    """Small helpers over the driver: waits bounded by WAIT, console checks, screenshots."""

    def __init__(self, driver, base: str):
        from selenium.webdriver.support.ui import WebDriverWait

        self.driver, self.base = driver, base
        self.wait = WebDriverWait(driver, WAIT, poll_frequency=0.25)

    def open(self, path: str) -> None:
        self.driver.get(self.base + path)

    def css(self, selector: str):
        from selenium.webdriver.common.by import By

        return self.driver.find_element(By.CSS_SELECTOR, selector)

    def all(self, selector: str):
        from selenium.webdriver.common.by import By

        return self.driver.find_elements(By.CSS_SELECTOR, selector)

    def until(self, predicate, what: str):
        from selenium.common.exceptions import TimeoutException

        try:
            return self.wait.until(lambda d: predicate())
        except TimeoutException:
            raise AssertionError(f"timed out after {WAIT} s waiting for {what} on {self.driver.current_url}") from None

    def no_console_errors(self) -> None:
        errors = [e for e in self.driver.get_log("browser") if e["level"] == "SEVERE"]
        assert not errors, f"{len(errors)} console errors on {self.driver.current_url}: {errors[:3]}"

    def shot_at(self, name: str, selector_text: tuple[str, str], height: int = 1000) -> None:
        """The viewport scrolled to the first ``selector`` element whose text starts with ``text``."""
        selector, text = selector_text
        target = next(e for e in self.all(selector) if e.text.startswith(text))
        self.driver.execute_script("arguments[0].scrollIntoView()", target)
        time.sleep(0.3)
        from PIL import Image

        image = Image.open(io.BytesIO(self.driver.get_screenshot_as_png())).convert("RGB")
        image.quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(SHOTS / f"{name}.png", optimize=True)

    def shot(self, name: str, max_height: int = 1800) -> None:
        """The page from its top, as tall as its content (at most ``max_height`` pixels)."""
        SHOTS.mkdir(parents=True, exist_ok=True)
        width, height = self.driver.get_window_size().values()
        content = self.driver.execute_script("return document.documentElement.scrollHeight")
        self.driver.set_window_size(width, min(max(content + 140, height), max_height))
        self.driver.execute_script("window.scrollTo(0, 0)")
        time.sleep(0.3)  # one frame for the resize
        from PIL import Image

        # 256 colours: a third of the size for the repository, and still crisp for text and the colour map
        image = Image.open(io.BytesIO(self.driver.get_screenshot_as_png())).convert("RGB")
        image.quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(SHOTS / f"{name}.png", optimize=True)
        self.driver.set_window_size(width, height)


def loaded(browser, image) -> bool:
    return bool(browser.execute_script("return arguments[0].complete && arguments[0].naturalWidth > 0", image))


def canvas_pixels(page: Page) -> np.ndarray:
    from PIL import Image

    png = page.css("#viewer-canvas").screenshot_as_png
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)


def test_a_new_user_uploads_analyses_and_explores_in_the_browser(browser, live, api_settings, tmp_path):
    from selenium.webdriver.common.keys import Keys
    from selenium.webdriver.support.ui import Select

    page = Page(browser, live)
    _, key = create_key(api_settings)

    # ---- home: enter the key once (sessionStorage), create a dataset through the form
    page.open("/")
    page.css("#key-input").send_keys(key)
    page.css("#key-save").click()
    page.until(lambda: "in this tab" in page.css("#key-state").text, "the key to be kept")
    assert browser.execute_script("return document.cookie") == ""  # never a cookie
    name = unique_name("browser")
    page.css("#dataset-name").send_keys(name)
    page.css("#create-dataset button").click()
    page.until(lambda: "/datasets/" in browser.current_url, "the dataset page")
    dataset_id = int(browser.current_url.rstrip("/").rsplit("/", 1)[1])
    assert key not in browser.current_url

    # ---- upload 12 meshes (3 classes x 4) through the form, a class per file; follow them to done without reload
    files = shrec_subset(3, 4)
    hostile = files[0][1]
    broken = tmp_path / "broken.off"
    broken.write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n")  # truncated: refused at upload with its reason
    page.css("#upload-files").send_keys("\n".join([*(str(p) for p, _ in files), str(broken)]))
    page.until(lambda: len(page.all("#upload-list tbody tr")) == len(files) + 1, "one row per chosen file")
    for row, (_, label) in zip(page.all("#upload-list tbody tr")[: len(files)], files, strict=True):
        field = row.find_element("css selector", ".label-input")
        field.clear()
        field.send_keys(HOSTILE_LABEL if label == hostile else label)
    marker = browser.execute_script("window.__same_page = 1; return window.__same_page")
    page.css("#upload-start").click()
    page.until(lambda: page.css("#upload-message").text.startswith(f"{len(files)} of {len(files) + 1} uploaded"),
               "every good file accepted")
    refused = page.all("#upload-list tbody tr")[-1].find_element("css selector", ".state")
    assert "broken.off" in refused.text and "error" in refused.get_attribute("class")
    page.until(lambda: page.css("#counts [data-count='done']").text == str(len(files)), "every mesh done")
    assert browser.execute_script("return window.__same_page") == marker  # followed without a reload
    page.until(lambda: len(page.all("#meshes tbody tr .status-done")) == len(files), "the table to show done")
    assert HOSTILE_LABEL in page.css("#meshes").text  # shown as text, never run
    errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
    # the refused file's 422 is the one error the browser may log on this page
    assert all("422" in e["message"] for e in errors), errors[:3]
    page.shot("dataset")

    # ---- start an analysis; the analysis page follows it and shows the report
    page.css("#analysis-start").click()
    page.until(lambda: "/analyses/" in browser.current_url, "the analysis page")
    analysis_id = int(browser.current_url.rsplit("/", 1)[1])
    page.until(lambda: page.all("#report table"), "the report to appear")
    assert len(page.all("#report table")) > 5 and page.all("#report .verdict")
    images = page.all("#report img")
    assert images
    page.until(lambda: all(loaded(browser, i)
                           for i in images), "every figure to load")
    page.no_console_errors()
    page.shot("analysis")
    page.shot_at("analysis-tables", ("#report h2", "Table 2"))

    # ---- a second analysis (through the API with the same key, K = 50), compared side by side
    second = requests.post(f"{live}/api/v1/datasets/{dataset_id}/analyses", json={"K": 50, "n_random": 5},
                           headers={"Authorization": f"Bearer {key}"})
    assert second.status_code == 202
    other = second.json()["id"]
    deadline = time.monotonic() + WAIT
    while requests.get(f"{live}/api/v1/analyses/{other}").json()["status"] not in ("done", "failed"):
        assert time.monotonic() < deadline, "second analysis"
        time.sleep(0.5)
    page.open(f"/analyses/{analysis_id}")
    Select(page.css("#compare-select")).select_by_value(str(other))
    page.until(lambda: "compare=" in browser.current_url and page.all("#compare-table"), "the comparison")
    rows = page.all("#compare-table tbody tr")
    assert len(rows) >= 4 and "HKS" in rows[0].text
    plot = page.css("#compare-plot")
    page.until(lambda: browser.execute_script("return arguments[0].naturalWidth > 0", plot), "the saliency plot")
    page.no_console_errors()
    page.shot("compare", max_height=1100)

    # ---- home again: the dataset with its counts and analyses
    page.open("/")
    row = page.css(f"#datasets tr[data-dataset-id='{dataset_id}']")
    assert str(len(files)) in row.text and f"#{analysis_id}" in row.text
    page.no_console_errors()
    page.shot("index")

    # ---- a mesh page: the 3D view is drawn and the slider changes it; neighbours as thumbnails
    mesh_id = requests.get(f"{live}/api/v1/datasets/{dataset_id}/meshes").json()["items"][5]["id"]
    page.open(f"/meshes/{mesh_id}")
    canvas = page.css("#viewer-canvas")
    page.until(lambda: canvas.get_attribute("data-scale") not in (None, "", "none"), "the first colouring")
    before = canvas_pixels(page)
    assert before.reshape(-1, 3).std(axis=0).max() > 10, "the canvas is uniform: nothing was drawn"
    assert len(np.unique(before.reshape(-1, 3), axis=0)) > 50
    first_scale = canvas.get_attribute("data-scale")
    slider = page.css("#signature-scale")
    slider.send_keys(Keys.END)  # a real keyboard move of the range input: to the last scale
    last = str(int(slider.get_attribute("max")))
    page.until(lambda: canvas.get_attribute("data-scale") == last, "the recolouring at the last scale")
    assert first_scale != last
    after = canvas_pixels(page)
    assert np.abs(after - before).sum(axis=2).astype(bool).mean() > 0.01, "moving the slider did not change the view"
    page.until(lambda: len(page.all("#neighbours li img")) == 8, "eight neighbour thumbnails")
    page.until(lambda: all(loaded(browser, i)
                           for i in page.all("#neighbours li img")), "the thumbnails to load")
    Select(page.css("#neighbours-weights")).select_by_value(f"saliency:{analysis_id}")
    page.css("#neighbours-form button").click()
    page.until(lambda: "saliency weights" in page.css("#neighbours-message").text, "saliency-weighted neighbours")
    slider.send_keys(Keys.LEFT * (int(last) - 12))  # back to a mid scale for the screenshot
    page.until(lambda: canvas.get_attribute("data-scale") == "12", "the recolouring at scale 12")
    page.no_console_errors()
    page.shot("mesh")
    href = page.css("#neighbours li a").get_attribute("href")
    page.open(href.replace(live, ""))
    page.until(lambda: page.css("#viewer-canvas").get_attribute("data-scale") not in (None, "", "none"),
               "a neighbour's page")
    page.no_console_errors()


def test_keyed_reads_load_every_page_with_the_key_of_the_tab(browser, celery_env, pg_settings, tmp_path):
    """SCALESCOPE_READ_REQUIRES_KEY=true: a page asks for the key, then loads itself, its figures, geometry and
    thumbnails with it (sessionStorage, Authorization header); nothing is shown before."""
    data = build_web_data(pg_settings)
    _, key = create_key(pg_settings)
    env = {**celery_env.env, "SCALESCOPE_READ_REQUIRES_KEY": "true", "SCALESCOPE_LOG_LEVEL": "WARNING"}
    server, base = start_gunicorn(env, tmp_path / "gunicorn-keyed.log")
    try:
        page = Page(browser, base)
        page.open(f"/analyses/{data.analysis_id}")
        assert "needs an API key" in page.css("main").text and not page.all("#report")
        page.css("#key-input").send_keys(key)
        page.css("#key-save").click()
        page.until(lambda: page.all("#report table"), "the report loaded with the key")
        page.until(lambda: all(loaded(browser, i)
                               for i in page.all("#report img")), "the figures fetched with the key")
        page.open(f"/meshes/{data.mesh_ids[4]}")  # a new page of the same tab: the key is still there
        page.until(lambda: (page.all("#viewer-canvas") or [None])[0] is not None
                   and page.css("#viewer-canvas").get_attribute("data-scale") not in (None, "", "none"),
                   "the 3D view with the key")
        assert canvas_pixels(page).reshape(-1, 3).std(axis=0).max() > 10
        page.until(lambda: len(page.all("#neighbours li img")) == 8 and all(
            loaded(browser, i)
            for i in page.all("#neighbours li img")), "the thumbnails fetched with the key")
        # the only errors allowed: each page's own 401 before the key was used
        errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE" and "401" not in e["message"]]
        assert not errors, errors[:3]
    finally:
        stop(server)


def test_a_folder_with_labels_csv_is_uploaded_with_its_classes(browser, celery_env, pg_settings, tmp_path):
    """The folder picker: exactly the files of the folder's labels.csv, in its order, each with its class."""
    from service.storage import repository as repo
    from service.storage.db import session_scope

    folder = tmp_path / "my-meshes"
    (folder / "meshes").mkdir(parents=True)
    picked = shrec_subset(2, 2)
    rows = ["file,class"]
    for path, label in reversed(picked):  # not alphabetical: the CSV's order must win
        (folder / "meshes" / path.name).write_bytes(path.read_bytes())
        rows.append(f"meshes/{path.name},{label}")
    (folder / "meshes" / "unlisted.obj").write_bytes(picked[0][0].read_bytes())  # not in labels.csv: skipped
    (folder / "labels.csv").write_text("\n".join(rows) + "\n")
    with session_scope(pg_settings) as session:
        dataset_id = repo.get_or_create_dataset(session, unique_name("folder")).id
    _, key = create_key(pg_settings, role="admin")  # the dataset is the operator's: an admin writes into it
    env = {**celery_env.env, "SCALESCOPE_LOG_LEVEL": "WARNING"}
    server, base = start_gunicorn(env, tmp_path / "gunicorn-folder.log")
    try:
        page = Page(browser, base)
        page.open(f"/datasets/{dataset_id}")
        page.css("#key-input").send_keys(key)
        page.css("#key-save").click()
        page.css("#upload-folder").send_keys(str(folder))
        page.until(lambda: len(page.all("#upload-list tbody tr")) == len(picked), "the listed files")
        shown = [(r.find_element("css selector", "td").text,
                  r.find_element("css selector", ".label-input").get_attribute("value"))
                 for r in page.all("#upload-list tbody tr")]
        assert shown == [(p.name, c) for p, c in reversed(picked)]
        page.css("#upload-start").click()
        page.until(lambda: page.css("#upload-message").text.startswith(f"{len(picked)} of {len(picked)} uploaded"),
                   "the folder uploaded")
        page.until(lambda: len(page.all("#meshes tbody tr")) == len(picked), "the meshes in the table")
        page.no_console_errors()
    finally:
        stop(server)
    with session_scope(pg_settings) as session:
        meshes, _ = repo.list_meshes(session, dataset_id=dataset_id, offset=0, limit=10)
    # the classes are uploaded side by side (several requests in flight), each class in the CSV's order: the
    # positions within a class, which define its folds, follow labels.csv
    expected = [(p.name, c) for p, c in reversed(picked)]
    assert sorted((m.name, m.label) for m in meshes) == sorted(expected)
    for label in {c for _, c in picked}:
        assert [m.name for m in meshes if m.label == label] == [n for n, c in expected if c == label]
