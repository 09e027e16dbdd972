"""Request limits applied before any view parses anything (one ``before_request`` hook, :func:`install_limits`).

- **Body size per endpoint**, decided before a byte of the body is read: uploads (mesh files, ``.npz``, search
  query meshes) ``SCALESCOPE_MAX_UPLOAD_BYTES`` + the multipart envelope; the neighbours batch
  ``MAX_BATCH_QUERIES x (BYTES_PER_NUMBER x D + BYTES_PER_QUERY)`` + ``SCALESCOPE_MAX_JSON_BYTES`` for the largest
  D the dataset can be searched with; every other body ``SCALESCOPE_MAX_JSON_BYTES``. A declared
  ``Content-Length`` beyond is a 413 at once; a chunked body is read up to the bound and is a 413 past it.
- **Read time**: the body is read here, into memory (or a temporary file past 1 MiB), so a client that stops
  sending answers 408 (``api.server.GuardedSocket`` bounds each read) and the views parse from the buffer.
- **JSON**: nesting deeper than ``SCALESCOPE_MAX_JSON_DEPTH`` is a 400 (``json_too_deep``) found by a scan of
  the bytes, before any recursive parser sees them; invalid UTF-8 or JSON a 400 (``invalid_json``).
- **Failed authentication**: after ``SCALESCOPE_AUTH_FAILURES_PER_MINUTE`` refused keys from one address in a
  minute, every request with a key from it is a 429 (``auth_rate_limited``) before the key is looked at.
- **Dashboard pages** count against the read rate of their client address, like API reads.
- **Control characters** (Unicode category Cc: NUL, C0, DEL, C1) in the path, a query parameter, a form field
  or any JSON string or key are a 400 (``control_character``): they are never meant in this API and
  PostgreSQL refuses NUL in text.
"""

from __future__ import annotations

import json
import re
import tempfile
from functools import lru_cache
from typing import Any

import numpy as np
from flask import Flask, current_app, request

from api.envelope import upload_body_bytes
from api.problems import AUTH_FAILURES, Problem, is_page_request
from api.state import db, settings, state
from service.config import Settings

CONTROL = re.compile("[\x00-\x1f\x7f-\x9f]")
BYTES_PER_NUMBER = 32  # the longest float64 repr (24 characters), a comma and blanks
BYTES_PER_QUERY = 64  # {"vector": []} or {"id": 2147483647} and separators
UPLOAD_ENDPOINTS = frozenset({"meshes.upload_meshes", "descriptors.import_descriptors", "search.search"})
BATCH_ENDPOINT = "neighbors.batch_neighbors"
_CHUNK = 64 * 1024
_IN_MEMORY = 1024 * 1024


def install_limits(app: Flask) -> None:
    """Register the hooks (after the request id is set, before authentication and rate limits)."""
    cfg = app.extensions["scalescope"].settings
    app.extensions[AUTH_FAILURES] = _failure_limiter(cfg)

    @app.before_request
    def _limits() -> None:
        check_text("the path", request.path)
        for key, values in request.args.lists():
            for value in (key, *values):
                check_text(f"query parameter {key[:40]!r}", value)
        check_auth_failures()
        if is_page_request():
            rate_limit_page()
        if _has_body():
            bound_body()


def _failure_limiter(cfg: Settings):
    from api.auth import MemoryRateLimiter, RedisRateLimiter

    url = cfg.broker_url or ""
    if url.startswith(("redis://", "rediss://", "unix://")):
        return RedisRateLimiter(url, cfg.auth_failures_per_minute, name="authfail")
    return MemoryRateLimiter(cfg.auth_failures_per_minute, name="authfail")


def check_auth_failures() -> None:
    """429 before any key is checked once this address had ``SCALESCOPE_AUTH_FAILURES_PER_MINUTE`` refused keys
    in the last minute (the failures are counted by ``api.problems.note_failed_auth``)."""
    if not request.headers.get("Authorization"):
        return
    limiter = current_app.extensions[AUTH_FAILURES]
    rate = limiter.check("addr:" + (request.remote_addr or "unknown"), 0)
    if rate.remaining <= 0:
        raise Problem(429, f"{rate.limit} refused API keys from this address in the last minute; retry in "
                           f"{rate.reset:.1f} s", code="auth_rate_limited",
                      headers={"Retry-After": str(rate.retry_after)})


def rate_limit_page() -> None:
    """A dashboard page counts as one read of its client address (the page itself carries no key: its
    scripts send the tab's key with their API reads, which count as usual)."""
    rate = state().read_limiter.check("addr:" + (request.remote_addr or "unknown"), 1)
    if not rate.allowed:
        raise Problem(429, f"read rate limit of {rate.limit} per minute reached; retry in {rate.reset:.1f} s",
                      code="rate_limited", headers={"Retry-After": str(rate.retry_after)})


def check_text(where: str, value: str) -> None:
    """400 ``control_character`` when ``value`` holds a Cc character."""
    found = CONTROL.search(value)
    if found:
        raise Problem(400, f"{where} contains the control character U+{ord(found.group()):04X}; control "
                           "characters are not accepted in any string", code="control_character")


def _has_body() -> bool:
    env = request.environ
    return bool(env.get("CONTENT_LENGTH") not in (None, "", "0") or "chunked" in env.get(
        "HTTP_TRANSFER_ENCODING", "").lower())


def _close_connection() -> None:
    """Ask the gunicorn worker (``api.server``) to close the connection after the answer: the rest of an unread
    body must not be taken for the next request, nor read at all."""
    sock = request.environ.get("gunicorn.socket")
    if hasattr(sock, "close_after_response"):
        sock.close_after_response = True


@lru_cache(maxsize=8)
def builtin_max_dims(cfg: Settings) -> int:
    """The largest D of a descriptor the workers store (every family over the server's (K, T) grid)."""
    from service.descriptors import DescriptorParams
    from service.pipeline import descriptor_grid, descriptor_keys

    dims = [DescriptorParams.from_key(key).n_dims
            for key in descriptor_keys(descriptor_grid(cfg.k, cfg.t), "4pi2", families=True)]
    return max(dims)


def batch_bound(D: int, cfg: Settings) -> int:
    from api.schemas import MAX_BATCH_QUERIES

    return MAX_BATCH_QUERIES * (BYTES_PER_NUMBER * D + BYTES_PER_QUERY) + cfg.max_json_bytes


def _imported_max_dims(dataset_id: int) -> int:
    from service.storage import repository as repo

    with db() as session:
        return max((int(s.n_dims) for s in repo.list_descriptor_sets(session, dataset_id)), default=0)


def body_limit(declared: int | None) -> int:
    """The largest body of this endpoint (``declared``: the Content-Length, to skip a lookup when it fits)."""
    cfg = settings()
    endpoint = request.endpoint or ""
    if endpoint in UPLOAD_ENDPOINTS:
        return upload_body_bytes(cfg)
    if endpoint == BATCH_ENDPOINT:
        limit = batch_bound(builtin_max_dims(cfg), cfg)
        if declared is None or declared > limit:  # an imported set of a larger D may need more
            dataset_id = (request.view_args or {}).get("dataset_id")
            if dataset_id is not None:
                limit = max(limit, batch_bound(_imported_max_dims(dataset_id), cfg))
        return limit
    return cfg.max_json_bytes


def _too_large(limit: int, what: str) -> Problem:
    _close_connection()
    return Problem(413, f"the request body {what}, over this endpoint's limit of {limit} bytes",
                   code="body_too_large")


def bound_body() -> None:
    """Read the body up to its endpoint's bound into a buffer the views parse from; 413 past the bound, 408
    when the client stops sending, then the JSON and form checks."""
    raw_length = request.environ.get("CONTENT_LENGTH")
    declared = int(raw_length) if raw_length and raw_length.isdigit() else None
    limit = body_limit(declared)
    if declared is not None and declared > limit:
        raise _too_large(limit, f"declares {declared} bytes")
    buffer = _read(request.environ["wsgi.input"], limit)
    size = buffer.tell()
    buffer.seek(0)
    env = request.environ
    env["wsgi.input"] = buffer
    env["CONTENT_LENGTH"] = str(size)
    env.pop("HTTP_TRANSFER_ENCODING", None)
    request.max_content_length = max(limit, size)
    if request.is_json:
        check_json(buffer.read(), settings().max_json_depth)
        buffer.seek(0)
    elif request.mimetype in ("multipart/form-data", "application/x-www-form-urlencoded"):
        _check_form()


def _read(stream, limit: int):
    buffer = tempfile.SpooledTemporaryFile(max_size=_IN_MEMORY)
    total = 0
    try:
        while True:
            chunk = stream.read(min(_CHUNK, limit + 1 - total))
            if not chunk:
                return buffer
            total += len(chunk)
            if total > limit:
                buffer.close()
                raise _too_large(limit, "is larger than that")
            buffer.write(chunk)
    except (TimeoutError, ConnectionError) as exc:
        buffer.close()
        _close_connection()
        raise Problem(408, f"the request body did not arrive in time ({exc})", code="request_timeout") from exc


def json_depth(data: bytes) -> int:
    """The deepest nesting of arrays and objects in JSON text ``data`` (brackets inside strings skipped), in
    linear time without recursion: a quote opens or closes a string unless an odd run of backslashes precedes it."""
    codes = np.frombuffer(data, dtype=np.uint8)
    if codes.size == 0:
        return 0
    positions = np.arange(codes.size)
    backslash = codes == 0x5C
    last_other = np.maximum.accumulate(np.where(backslash, -1, positions))  # last non-backslash at or before i
    run_before = np.empty(codes.size, dtype=np.int64)
    run_before[0] = 0
    run_before[1:] = positions[:-1] - last_other[:-1]  # backslashes right before i
    quote = (codes == 0x22) & (run_before % 2 == 0)
    in_string = (np.cumsum(quote) % 2 == 1) & ~quote
    opens = np.isin(codes, (0x5B, 0x7B)) & ~in_string
    closes = np.isin(codes, (0x5D, 0x7D)) & ~in_string
    return int(np.cumsum(opens.astype(np.int32) - closes.astype(np.int32)).max(initial=0))


def check_json(data: bytes, max_depth: int) -> Any:
    """The parsed body, or a 400: too deep, not UTF-8, not JSON, or a string with a control character."""
    depth = json_depth(data)
    if depth > max_depth:
        raise Problem(400, f"the JSON body is nested {depth} levels deep; at most {max_depth}", code="json_too_deep")
    try:
        doc = json.loads(data.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise Problem(400, f"the JSON body is not UTF-8: {exc}", code="invalid_json") from exc
    except ValueError as exc:
        raise Problem(400, f"the body is not JSON: {exc}", code="invalid_json") from exc
    _check_strings(doc)
    return doc


def _check_strings(doc: Any) -> None:
    stack = [doc]
    while stack:
        node = stack.pop()
        if isinstance(node, str):
            check_text("a JSON string", node)
        elif isinstance(node, dict):
            for key, value in node.items():
                check_text("a JSON key", key)
                if not isinstance(value, (int, float)):
                    stack.append(value)
        elif isinstance(node, list):
            stack.extend(x for x in node if not isinstance(x, (int, float)))


def _check_form() -> None:
    for key, values in request.form.lists():
        for value in (key, *values):
            check_text(f"form field {key[:40]!r}", value)
    for key in request.files:  # file names are cleaned by the upload (a base name without control characters)
        check_text("a form field name", key)
