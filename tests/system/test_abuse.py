"""Abuse resistance of the API itself (issue 28): slow clients and oversized bodies against a real gunicorn,
bodies bounded before they are parsed, JSON nesting and control characters, an .npz decompression bomb, and
the byte bound of the view caches.

The gunicorn test runs the server as the compose file does (``gunicorn api.wsgi:app`` from the repository root,
so gunicorn.conf.py applies; 2 workers) on 127.0.0.1 and asserts behaviour, not timings: /healthz and ordinary
reads keep answering while 4 slow-header sockets and 2 16 MB bodies hit it, and every attack request is refused
or dropped within a bound. It prints the /healthz latencies it saw (the README's Limits section quotes them).
"""

from __future__ import annotations

import io
import json
import os
import socket
import struct
import subprocess
import sys
import threading
import time
import zipfile
import zlib
from pathlib import Path

import numpy as np
import psutil
import pytest
import requests

from tests.helpers import create_key

REPO = Path(__file__).resolve().parents[2]
READ_TIMEOUT = 4  # SCALESCOPE_READ_TIMEOUT of the server under test: a slow client is dropped after this


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture()
def server(celery_env, tmp_path):
    """``gunicorn api.wsgi:app`` with gunicorn.conf.py (its worker class and threads), 2 workers, loopback."""
    port = free_port()
    log_path = tmp_path / "gunicorn.log"
    env = {**celery_env.env, "SCALESCOPE_LOG_LEVEL": "WARNING", "SCALESCOPE_READ_TIMEOUT": str(READ_TIMEOUT),
           "SCALESCOPE_READ_RATE_PER_MINUTE": "1000000",
           "GUNICORN_CMD_ARGS": f"--bind=127.0.0.1:{port} --workers=2"}
    with open(log_path, "wb") as log:
        proc = subprocess.Popen([sys.executable, "-m", "gunicorn", "api.wsgi:app"], cwd=REPO, env=env, stdout=log,
                                stderr=subprocess.STDOUT, start_new_session=True)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                if requests.get(f"{base}/readyz", timeout=5).status_code == 200:
                    break
            except requests.RequestException:
                pass
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"gunicorn did not become ready:\n{log_path.read_text()[-3000:]}")
            time.sleep(0.2)
        yield base, port, proc, log_path
    finally:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()


def _attack(port: int, head: bytes, body: bytes, results: list, index: int) -> None:
    """Send ``head`` and (from a second thread) ``body`` as far as the server lets it, while waiting for an
    answer or the close. ``results[index]``: (status or None when the connection was reset first, seconds)."""
    started = time.monotonic()
    status = None
    with socket.create_connection(("127.0.0.1", port), timeout=60) as sock:
        sock.sendall(head)

        def send_body() -> None:
            try:
                sock.sendall(body)
            except OSError:  # the server answered and closed while the body was still being sent
                pass

        sender = threading.Thread(target=send_body, daemon=True)
        if body:
            sender.start()
        try:
            data = sock.recv(4096)
            if data.startswith(b"HTTP/1.1 "):
                status = int(data[9:12])
            while data:
                data = sock.recv(65536)
        except OSError:  # reset: the server closed with the rest of the body unread
            pass
    results[index] = (status, time.monotonic() - started)


@pytest.mark.slow
@pytest.mark.services
def test_slow_clients_and_big_bodies_do_not_stop_the_api(server, api_settings):
    base, port, proc, log_path = server
    _, key = create_key(api_settings)
    auth = {"Authorization": f"Bearer {key}"}
    created = requests.post(f"{base}/api/v1/datasets", json={"name": f"abuse-{time.time_ns()}"}, headers=auth)
    assert created.status_code == 201, created.text
    dataset_id = created.json()["id"]
    path = f"/api/v1/datasets/{dataset_id}/neighbors"

    slow_head = (f"POST {path} HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                 "Content-Length: 100000\r\n\r\n").encode()
    queries = [{"vector": [0] * 100_000} for _ in range(80)]  # the 80 vectors of 100,000 numbers
    big = json.dumps({"descriptor": "WKS", "queries": queries}, separators=(",", ":")).encode()
    assert len(big) > 16_000_000
    big_head = (f"POST {path} HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                f"Content-Length: {len(big)}\r\n\r\n").encode()
    attacks = [(slow_head, b"")] * 4 + [(big_head, big)] * 2
    results: list = [None] * len(attacks)
    threads = [threading.Thread(target=_attack, args=(port, h, b, results, i), daemon=True)
               for i, (h, b) in enumerate(attacks)]
    for t in threads:
        t.start()
    time.sleep(0.3)  # every attack socket is open and stuck in the server

    latencies, reads = [], []
    with requests.Session() as session:
        until = time.monotonic() + READ_TIMEOUT + 1
        while time.monotonic() < until:
            t0 = time.perf_counter()
            assert session.get(f"{base}/healthz", timeout=10).status_code == 200
            latencies.append(time.perf_counter() - t0)
            reads.append(session.get(f"{base}/api/v1/datasets/{dataset_id}", timeout=10).status_code)
            time.sleep(0.02)
    for t in threads:
        t.join(READ_TIMEOUT * 3 + 10)
    assert all(not t.is_alive() for t in threads), "an attack connection was never answered nor closed"
    assert set(reads) == {200}
    p50, p99 = np.percentile(np.array(latencies) * 1000, [50, 99])
    print(f"\n/healthz during the attack: {len(latencies)} requests, p50 {p50:.1f} ms, p99 {p99:.1f} ms, "
          f"max {max(latencies) * 1000:.1f} ms; attacks answered {[r[0] for r in results]} in "
          f"{[round(r[1], 2) for r in results]} s")
    bound = READ_TIMEOUT * 2 + 5
    for (status, seconds), (head, _) in zip(results, attacks, strict=True):
        assert seconds < bound, (status, seconds)
        # the slow ones get a 408 once the read timeout passes; the big ones a 413 from their Content-Length
        # (or a reset, when the server's close overtakes the answer while the client still sends)
        assert status in ((408,) if head is slow_head else (413, None)), status
    assert any(status == 413 for status, _ in results[4:]), results
    assert proc.poll() is None


@pytest.mark.slow
@pytest.mark.services
def test_a_trickled_header_is_dropped(server):
    """A client that sends its request line and headers a byte at a time never finishes: it is dropped once
    the header deadline passes, although every byte came within the idle timeout."""
    base, port, _, _ = server
    started = time.monotonic()
    line = b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Padding: " + b"a" * 4000
    with socket.create_connection(("127.0.0.1", port), timeout=30) as sock:
        try:
            for i in range(len(line)):
                sock.sendall(line[i:i + 1])
                time.sleep(0.5)
                if time.monotonic() - started > READ_TIMEOUT * 3:
                    break
            sock.recv(100)
        except OSError:
            pass
    assert time.monotonic() - started < READ_TIMEOUT * 2 + 3
    assert requests.get(f"{base}/healthz", timeout=5).status_code == 200


# ---------------------------------------------------------------- bodies, nesting, control characters (in-process)
def problem(response, status: int, code: str | None = None) -> dict:
    assert response.status_code == status, (response.status_code, response.get_data(as_text=True)[:300])
    assert response.headers["Content-Type"] == "application/problem+json"
    body = response.get_json()
    if code is not None:
        assert body["code"] == code, body
    return body


@pytest.mark.services
def test_bodies_are_bounded_per_endpoint_before_they_are_read(client, auth):
    created = client.post("/api/v1/datasets", json={"name": f"bounds-{time.time_ns()}"}, headers=auth)
    dataset_id = created.get_json()["id"]
    # a small JSON endpoint: 64 KiB, declared or chunked
    problem(client.post("/api/v1/datasets", data=b" " * 70_000, content_type="application/json", headers=auth),
            413, "body_too_large")
    problem(client.post("/api/v1/datasets", input_stream=io.BytesIO(b" " * 70_000), content_type="application/json",
                        headers={**auth, "Transfer-Encoding": "chunked"}), 413, "body_too_large")
    # the batch takes 1,000 queries of the largest D: 2 MB is fine (parsed, then refused for what it says)
    queries = [{"vector": [0.5] * 64}] * 1000
    body = json.dumps({"descriptor": "WKS", "queries": queries}).encode()
    assert len(body) > 64 * 1024
    response = client.post(f"/api/v1/datasets/{dataset_id}/neighbors", data=body, content_type="application/json")
    assert response.status_code != 413, response.get_json()
    problem(client.post(f"/api/v1/datasets/{dataset_id}/neighbors", data=b" " * 20_000_000,
                        content_type="application/json"), 413, "body_too_large")
    # a chunked body within the bound is read and parsed as usual
    ok = client.post("/api/v1/datasets", input_stream=io.BytesIO(json.dumps({"name": f"chunked-{time.time_ns()}"})
                                                                  .encode()),
                     content_type="application/json", headers={**auth, "Transfer-Encoding": "chunked"})
    assert ok.status_code == 201, ok.get_json()


@pytest.mark.services
@pytest.mark.parametrize("depth", [33, 1000, 100_000])
def test_deep_json_is_a_400_before_any_parser_recurses(client, auth, depth):
    created = client.post("/api/v1/datasets", json={"name": f"deep-{time.time_ns()}"}, headers=auth)
    dataset_id = created.get_json()["id"]
    for opener, closer in (("[", "]"), ('{"a":', "}")):
        text = '{"queries": ' + opener * depth + "1" + closer * depth + "}"
        # past the small endpoints' 64 KiB the size decides first (413), never a RecursionError (500)
        small = (400, "json_too_deep") if len(text) <= 64 * 1024 else (413, "body_too_large")
        problem(client.post("/api/v1/datasets", data=text, content_type="application/json", headers=auth), *small)
        problem(client.post(f"/api/v1/datasets/{dataset_id}/analyses", data=text, content_type="application/json",
                            headers=auth), *small)
        problem(client.post(f"/api/v1/datasets/{dataset_id}/neighbors", data=text, content_type="application/json"),
                400, "json_too_deep")
    # brackets inside strings do not count, escaped quotes do not end a string
    text = json.dumps({"name": "[" * 100 + '\\"' + "{" * 100})
    response = client.post("/api/v1/datasets", data=text, content_type="application/json", headers=auth)
    assert response.status_code != 400 or response.get_json()["code"] != "json_too_deep"


@pytest.mark.services
@pytest.mark.parametrize("char", ["\x00", "\x01", "\x1f", "\x7f", "\x85"])
def test_control_characters_are_a_400_everywhere(client, auth, char):
    created = client.post("/api/v1/datasets", json={"name": f"ctl-{time.time_ns()}"}, headers=auth)
    dataset_id = created.get_json()["id"]
    quoted = requests.utils.quote(char.encode("utf-8"))
    for url in (f"/api/v1/datasets?name={quoted}", f"/api/v1/datasets/{dataset_id}/meshes?class=a{quoted}",
                f"/api/v1/datasets/{dataset_id}/meshes?name={quoted}", f"/api/v1/datasets?{quoted}=1",
                f"/api/v1/meshes/1/neighbors?descriptor={quoted}", f"/datasets/{quoted}"):
        problem(client.get(url), 400, "control_character")
    for doc in ({"name": f"a{char}b"}, {"name": "ok", f"k{char}": 1}):
        problem(client.post("/api/v1/datasets", json=doc, headers=auth), 400, "control_character")
    for doc in ({"descriptors": [f"WKS{char}"]}, {"primary": f"W{char}KS"}):
        problem(client.post(f"/api/v1/datasets/{dataset_id}/analyses", json=doc, headers=auth), 400,
                "control_character")
    form = {"label": f"x{char}", "file": (io.BytesIO(b"OFF\n"), "a.off")}
    problem(client.post(f"/api/v1/datasets/{dataset_id}/meshes", data=form, headers=auth), 400, "control_character")


@pytest.mark.services
def test_request_integers_are_integers(client, auth):
    created = client.post("/api/v1/datasets", json={"name": f"ints-{time.time_ns()}"}, headers=auth)
    dataset_id = created.get_json()["id"]
    url = f"/api/v1/datasets/{dataset_id}/neighbors"
    for k in (2.5, 2.0, True, "2.5"):
        body = problem(client.post(url, json={"k": k, "queries": [{"id": 1}]}), 400, "invalid_request")
        assert "k" in body["errors"]
    for seed in (1.5, False):
        body = problem(client.post(f"/api/v1/datasets/{dataset_id}/analyses", json={"seed": seed}, headers=auth),
                       400, "invalid_request")
        assert "seed" in body["errors"]
    problem(client.get("/api/v1/meshes/1/neighbors?k=2.5"), 400, "invalid_request")


# ---------------------------------------------------------------- .npz decompression bomb
def _member(name: str, payload: bytes, method: int, size: int, crc: int, offset: int) -> tuple[bytes, bytes]:
    """(local header + payload, central directory entry) of one zip member (no zip64: size < 4 GiB)."""
    fname = name.encode()
    local = struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, method, 0, 0, crc, len(payload), size, len(fname), 0)
    central = struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, 0, method, 0, 0, crc, len(payload), size,
                          len(fname), 0, 0, 0, 0, 0, offset)
    return local + fname + payload, central + fname


def bomb(x_bytes: int) -> bytes:
    """A descriptor .npz whose X.npy member inflates to ``x_bytes`` of zeros from ~1/1000 of that: one deflated
    MiB of zeros ended by a full flush, repeated (each copy inflates on its own). X's CRC is left 0: computing
    it over gigabytes costs seconds, and nothing must read that far (if a reader did, memory would show it)."""
    rows = x_bytes // (8 * 65536)
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False, "shape": (rows, 65536)})
    head = header.getvalue()
    comp = zlib.compressobj(9, zlib.DEFLATED, -15)
    first = comp.compress(head) + comp.flush(zlib.Z_FULL_FLUSH)
    block = comp.compress(bytes(1 << 20)) + comp.flush(zlib.Z_FULL_FLUSH)
    data = rows * 8 * 65536
    tail = comp.compress(bytes(data % (1 << 20))) + comp.flush(zlib.Z_FINISH)
    deflated = first + block * (data >> 20) + tail
    members = []
    for name in ("names.npy", "labels.npy"):
        small = io.BytesIO()
        np.save(small, np.array([f"s{i}" for i in range(rows)]))
        members.append((name, small.getvalue(), 0, len(small.getvalue()), zlib.crc32(small.getvalue())))
    members.append(("X.npy", deflated, 8, len(head) + data, 0))
    body, directory = b"", b""
    for name, payload, method, size, crc in members:
        local, central = _member(name, payload, method, size, crc, len(body))
        body += local
        directory += central
    end = struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, len(members), len(members), len(directory), len(body), 0)
    return body + directory + end


def test_an_npz_bomb_is_refused_from_its_headers():
    from service.descriptor_files import read_descriptor_file
    from service.errors import DescriptorFileNotNpzError, DescriptorNpzTooLargeError

    data = bomb(256 * 1024**2)
    assert len(data) * 900 < 256 * 1024**2  # about 1,000:1
    with pytest.raises(DescriptorNpzTooLargeError):
        read_descriptor_file(data, max_uncompressed_bytes=64 * 1024**2)
    # the same archive whose directory lies about X's size: corrupt, not read
    lying = io.BytesIO()
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False, "shape": (512, 65536)})
    names = io.BytesIO()
    np.save(names, np.array([f"s{i}" for i in range(512)]))
    with zipfile.ZipFile(lying, "w", zipfile.ZIP_DEFLATED) as dst:
        dst.writestr("names.npy", names.getvalue())
        dst.writestr("labels.npy", names.getvalue())
        dst.writestr("X.npy", header.getvalue() + bytes(1000))  # the header promises 256 MiB, it holds 1,000 bytes
    with pytest.raises(DescriptorFileNotNpzError, match="corrupt"):
        read_descriptor_file(lying.getvalue(), max_uncompressed_bytes=2**40)


def test_truncated_or_corrupt_members_are_not_npz():
    """Issue 24's item: a damaged member is `descriptor_not_npz`, not a pickle message."""
    from service.descriptor_files import read_descriptor_file
    from service.errors import DescriptorArrayError, DescriptorImportError

    buffer = io.BytesIO()
    names = np.array(["a", "b", "c"])
    np.savez_compressed(buffer, names=names, labels=names, X=np.random.default_rng(0).random((3, 4)))
    good = buffer.getvalue()
    assert read_descriptor_file(good).n_shapes == 3
    rng = np.random.default_rng(28)
    for _ in range(40):  # flipped bytes anywhere, and truncations
        damaged = bytearray(good)
        for i in rng.integers(0, len(good), 3):
            damaged[i] ^= 0xFF
        for data in (bytes(damaged), good[: int(rng.integers(10, len(good) - 1))]):
            try:  # any other exception type (zlib.error, struct.error, KeyError, ...) fails the test
                read_descriptor_file(data)
            except DescriptorImportError as exc:
                assert "pickle" not in exc.detail, exc.detail
    obj = io.BytesIO()
    np.savez(obj, names=np.array(["a", "b"], dtype=object), labels=np.array(["x", "y"]), X=np.zeros((2, 2)))
    with pytest.raises(DescriptorArrayError, match="pickle"):
        read_descriptor_file(obj.getvalue())


@pytest.mark.services
def test_an_npz_bomb_costs_the_api_neither_time_nor_memory(make_app, auth):
    app = make_app(max_npz_uncompressed_bytes=1024**3)
    client = app.test_client()
    created = client.post("/api/v1/datasets", json={"name": f"bomb-{time.time_ns()}"}, headers=auth)
    dataset_id = created.get_json()["id"]
    data = bomb(3 * 1024**3)  # 3 GiB of zeros in ~3 MB
    assert len(data) * 900 < 3 * 1024**3
    process = psutil.Process(os.getpid())
    before = process.memory_info().rss
    started = time.monotonic()
    response = client.post(f"/api/v1/datasets/{dataset_id}/descriptors", headers=auth,
                           data={"name": "BOMB", "file": (io.BytesIO(data), "bomb.npz")})
    seconds = time.monotonic() - started
    grown = process.memory_info().rss - before
    problem(response, 413, "npz_too_large")
    assert grown < 50 * 1024**2, grown
    print(f"\nbomb of {len(data)} bytes -> 3 GiB refused in {seconds:.3f} s, RSS +{grown / 2**20:.1f} MiB")


# ---------------------------------------------------------------- cache bounds
def test_the_view_caches_are_bounded_in_bytes():
    from api.signature import LRU

    cache = LRU(1000, lambda v: len(v))
    for i in range(50):
        cache.put(i, b"x" * 300)
        assert cache.nbytes <= 1000
    assert len(cache) == 3 and cache.get(49) is not None and cache.get(0) is None
    cache.put("huge", b"x" * 5000)  # larger than the bound: not kept, nothing evicted for it
    assert cache.get("huge") is None and len(cache) == 3
    cache.put(49, b"y" * 10)  # replacing a key counts its new size only
    assert cache.nbytes == 610


# ---------------------------------------------------------------- labels in the report show as text
def test_labels_in_report_tables_render_as_their_text():
    """report.md (and the dashboard's HTML of it) show a label like ``[text](https://example.org/x)`` as that
    text: no link, image, autolink, emphasis or code span from a label, whatever characters it mixes."""
    import html as html_mod
    import re

    from service.report.html import report_body_html
    from service.report.markdown import table_cell

    rng = np.random.default_rng(28)
    alphabet = list("[]()!<>*_`&|\\#:/.ab ~-=+") + ["https://e.org/x", "](", "![", "&amp;", "dino_ske"]
    labels = ["[text](https://example.org/x)", "![x](https://example.org/i.png)", "<https://example.org>",
              "<b>bold</b>", "*a*", "_a_", "`a`", "a|b", "dino_ske"]
    labels += ["".join(rng.choice(alphabet, size=int(rng.integers(1, 12)))) for _ in range(300)]
    for label in labels:
        label = label.strip()  # a cell's surrounding blanks are not part of it
        if not label:
            continue
        body = report_body_html(f"| class |\n|---|\n| {table_cell(label)} |\n", lambda name: None)
        cell = re.search(r"<td[^>]*>(.*?)</td>", body, re.S).group(1)
        assert "<a " not in cell and "<img" not in cell and "<em>" not in cell and "<code>" not in cell, (label, cell)
        assert html_mod.unescape(cell) == label, (label, table_cell(label), cell)


# ---------------------------------------------------------------- the dashboard's labels.csv parser
def test_the_dashboard_reads_labels_csv_as_python_does(tmp_path):
    """api/web/static/dataset.js's CSV reader (run by Node) against Python's csv module on seeded CSVs with
    quoted commas, doubled quotes, line breaks inside quotes and CRLF rows."""
    import csv
    import re
    import shutil

    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed")
    source = (REPO / "api" / "web" / "static" / "dataset.js").read_text()
    function = re.search(r"^function csvRows\(text\) \{.*?^\}\n", source, re.S | re.M).group(0)
    rng = np.random.default_rng(28)
    pieces = ["a", "b", "x y", ",", '"', "\n", "é", "1.off", "sub/dir", "  "]
    tables = [[["file", "class"], ["a.off", "a,b"], ["q.off", 'say "hi"']]]
    for _ in range(60):
        tables.append([["file", "class"]] + [["".join(rng.choice(pieces, size=int(rng.integers(1, 5))))
                                              for _ in range(2)] for _ in range(int(rng.integers(1, 6)))])
    texts = []
    for i, table in enumerate(tables):
        buffer = io.StringIO()
        csv.writer(buffer, lineterminator="\r\n" if i % 2 else "\n").writerows(table)
        texts.append(buffer.getvalue())
    script = tmp_path / "csv.js"
    script.write_text(function + "\nconst texts = JSON.parse(require('fs').readFileSync(0, 'utf8'));\n"
                      "process.stdout.write(JSON.stringify(texts.map(csvRows)));\n")
    out = subprocess.run([node, str(script)], input=json.dumps(texts), capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    for text, rows in zip(texts, json.loads(out.stdout), strict=True):
        expected = [r for r in csv.reader(io.StringIO(text, newline="")) if any(c.strip() for c in r)]
        assert rows == expected, (text, rows, expected)


# ---------------------------------------------------------------- pages, headers, failed keys
@pytest.mark.services
def test_unknown_dashboard_ids_are_html_404_pages(client):
    for url in ("/datasets/999999999", "/analyses/999999999", "/meshes/999999999", "/datasets/abc"):
        response = client.get(url)
        assert response.status_code == 404, url
        assert response.mimetype == "text/html", (url, response.mimetype)
        assert "<h1>" in response.get_data(as_text=True)
    api = client.get("/api/v1/datasets/999999999")  # the API stays problem+json
    assert api.status_code == 404 and api.headers["Content-Type"] == "application/problem+json"


@pytest.mark.services
def test_security_headers(client):
    for url in ("/api/v1/datasets", "/api/v1/datasets/999999999", "/healthz", "/openapi.json", "/"):
        response = client.get(url)
        assert response.headers["X-Content-Type-Options"] == "nosniff", url
        assert response.headers["X-Frame-Options"] == "DENY", url
        assert "frame-ancestors 'none'" in response.headers["Content-Security-Policy"], url


@pytest.mark.services
def test_pages_count_against_the_read_limit(make_app):
    client = make_app(read_rate_per_minute=5, broker_url=None).test_client()
    statuses = [client.get("/").status_code for _ in range(8)]
    assert statuses[:5] == [200] * 5 and set(statuses[5:]) == {429}, statuses


@pytest.mark.services
def test_refused_keys_are_rate_limited_per_address(make_app, api_settings):
    _, key = create_key(api_settings)
    client = make_app(auth_failures_per_minute=4, broker_url=None).test_client()
    bad = {"Authorization": "Bearer ss_not-a-key"}
    statuses = [client.get("/api/v1/datasets", headers=bad).status_code for _ in range(6)]
    assert statuses == [401] * 4 + [429] * 2, statuses
    refused = client.get("/api/v1/datasets", headers={"Authorization": f"Bearer {key}"})
    assert refused.status_code == 429 and refused.get_json()["code"] == "auth_rate_limited"  # no lookup at all
    assert int(refused.headers["Retry-After"]) >= 1
    assert client.get("/api/v1/datasets").status_code == 200  # reads without a key are not affected


# ---------------------------------------------------------------- a mesh deleted while it computes
@pytest.mark.services
def test_a_mesh_deleted_while_it_computes_ends_quietly(client, auth, api_settings, caplog):
    """DELETE of a computing mesh: the worker's finished computation is dropped with one INFO line, no ERROR
    and no traceback, and nothing of it is stored."""
    import logging

    from service.storage import repository as repo
    from service.storage.db import session_scope
    from workers.tasks import claim_mesh, compute_work, store_outcome

    created = client.post("/api/v1/datasets", json={"name": f"gone-{time.time_ns()}"}, headers=auth)
    dataset_id = created.get_json()["id"]
    from tests.helpers import ellipsoid_off

    unique = ellipsoid_off(seed=time.time_ns() % 2**31)  # never computed before: no stored result to reuse
    upload = client.post(f"/api/v1/datasets/{dataset_id}/meshes", headers=auth,
                         data={"file": (io.BytesIO(unique), "e.off")})
    mesh_id = upload.get_json()["id"]
    work = claim_mesh(mesh_id, settings=api_settings)
    assert work is not None
    outcome = compute_work(work)
    assert client.delete(f"/api/v1/meshes/{mesh_id}", headers=auth).status_code in (204, 409)
    with session_scope(api_settings) as session:
        if repo.get_mesh(session, mesh_id) is not None:  # the API refused to delete a computing mesh
            pytest.skip("this server refuses to delete a computing mesh")
    with caplog.at_level(logging.INFO):
        assert store_outcome(outcome, api_settings) == "deleted"
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR or r.exc_info], caplog.records
    assert any("deleted while it computed" in r.getMessage() for r in caplog.records)
