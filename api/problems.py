"""RFC 9457 problem documents: every error the API returns is ``application/problem+json``.

One place maps errors to responses: :class:`Problem` (raised by the views), the core's
:class:`service.errors.ScaleScopeError` hierarchy (``code`` -> ``type``, ``http_status`` -> ``status``) and
werkzeug's HTTP exceptions (404 for an unknown route, 405, 413 from ``MAX_CONTENT_LENGTH``, webargs' 400). A
dashboard URL (``api/web``) that does not exist is an HTML 404 page (``error.html``) instead. A refused key (401) is
counted against the client address for the failed-authentication limit (``api.limits``).
"""

from __future__ import annotations

import logging
from http import HTTPStatus
from typing import Any

from flask import Flask, Response, current_app, g, json, render_template, request
from werkzeug.exceptions import HTTPException

from service.errors import ScaleScopeError

PROBLEM_CONTENT_TYPE = "application/problem+json"
TYPE_BASE = "https://scalescope.dev/problems/"  # a stable namespace for ``type``; not dereferenced

log = logging.getLogger("api.problems")

# werkzeug's generic descriptions say nothing about this API: precise defaults per status.
_DEFAULT_DETAIL = {
    404: "no such resource: check the path and the id",
    405: "this method is not allowed on this path",
    413: "the request body is larger than the upload limit",
}


class Problem(Exception):
    """An error response: ``raise Problem(404, "mesh 7 does not exist", code="mesh_not_found")``.

    ``extra`` members are added to the document (RFC 9457 extension members, e.g. ``existing_id``);
    ``headers`` to the response (e.g. ``Retry-After``).
    """

    def __init__(
        self,
        status: int,
        detail: str,
        *,
        code: str | None = None,
        title: str | None = None,
        headers: dict[str, str] | None = None,
        **extra: Any,
    ):
        super().__init__(detail)
        self.status = int(status)
        self.detail = detail
        phrase = HTTPStatus(self.status).phrase
        self.code = code or phrase.lower().replace(" ", "_").replace("-", "_")
        self.title = title or phrase
        self.headers = headers or {}
        self.extra = extra


def problem_response(problem: Problem) -> Response:
    """The ``application/problem+json`` response for ``problem`` (with the request id for support)."""
    body: dict[str, Any] = {
        "type": TYPE_BASE + problem.code,
        "title": problem.title,
        "status": problem.status,
        "detail": problem.detail,
        "code": problem.code,
    }
    request_id = g.get("request_id")
    if request_id:
        body["request_id"] = request_id
    body.update(problem.extra)
    response = Response(json.dumps(body), status=problem.status, mimetype=PROBLEM_CONTENT_TYPE)
    for name, value in problem.headers.items():
        response.headers[name] = value
    return response


PAGE_PREFIXES = ("/datasets/", "/analyses/", "/meshes/")


def is_page_request() -> bool:
    """A dashboard page (``api/web``), also one whose id did not parse: its errors are HTML pages, not JSON."""
    if request.blueprint == "web":
        return request.endpoint != "web.static"
    return request.blueprint is None and request.path.startswith(PAGE_PREFIXES)


def page_response(problem: Problem) -> Response:
    """The HTML page of ``problem`` (same status and headers)."""
    body = render_template("error.html", status=problem.status, title=problem.title, detail=problem.detail,
                           code=problem.code, request_id=g.get("request_id"))
    response = Response(body, status=problem.status, mimetype="text/html")
    for name, value in problem.headers.items():
        response.headers[name] = value
    return response


def respond(problem: Problem) -> Response:
    """problem+json, except an HTML 404 page for a dashboard URL of nothing."""
    note_failed_auth(problem)
    return page_response(problem) if problem.status == 404 and is_page_request() else problem_response(problem)


def note_failed_auth(problem: Problem) -> None:
    """Count a refused key against the client address (``api.limits.check_auth_failures`` stops the next ones)."""
    if problem.status == 401 and problem.code in FAILED_AUTH_CODES:
        limiter = current_app.extensions.get(AUTH_FAILURES)
        if limiter is not None:
            limiter.check("addr:" + (request.remote_addr or "unknown"), 1)


AUTH_FAILURES = "scalescope.auth_failures"  # app.extensions key of the failed-authentication limiter
FAILED_AUTH_CODES = frozenset({"invalid_api_key", "revoked_api_key", "malformed_authorization"})


def from_core_error(exc: ScaleScopeError) -> Problem:
    """Map a core error once: its ``code`` and ``http_status`` are the contract (e.g. 415, 413, 422)."""
    return Problem(exc.http_status, exc.detail, code=exc.code)


def _validation_detail(messages: Any) -> str:
    """Flatten webargs' ``{location: {field: [msg]}}`` into one readable sentence."""
    parts: list[str] = []

    def walk(node: Any, path: list[str]) -> None:
        if isinstance(node, dict):
            for key, value in node.items():
                walk(value, path + [str(key)])
        elif isinstance(node, (list, tuple)) and node and all(isinstance(x, str) for x in node):
            where = ".".join(p for p in path if p not in {"json", "query", "querystring", "multipart", "form"})
            parts.append(f"{where or 'request'}: {' '.join(node)}")
        elif isinstance(node, (list, tuple)):
            for i, value in enumerate(node):
                walk(value, path + [str(i)])
        else:
            parts.append(f"{'.'.join(path) or 'request'}: {node}")

    walk(messages, [])
    return "; ".join(parts) or "malformed request"


def from_http_exception(exc: HTTPException) -> Problem:
    """werkzeug/webargs HTTP errors as problems; validation messages become ``detail`` and ``errors``."""
    status = exc.code or 500
    data = getattr(exc, "data", None) or {}
    messages = data.get("messages") or data.get("errors")
    if messages:
        detail = _validation_detail(messages)
        # webargs nests messages under the location: expose them flat by field for clients.
        errors = {}
        for location_messages in messages.values() if isinstance(messages, dict) else []:
            if isinstance(location_messages, dict):
                errors.update(location_messages)
        return Problem(status, detail, code="invalid_request" if status == 400 else None, errors=errors)
    detail = data.get("message") or _DEFAULT_DETAIL.get(status) or (exc.description or HTTPStatus(status).phrase)
    return Problem(status, str(detail), headers=dict(data.get("headers") or {}))


def register_error_handlers(app: Flask) -> None:
    """Install the handlers on ``app`` (after flask-smorest's, so that these win)."""

    @app.errorhandler(Problem)
    def _problem(exc: Problem):
        return respond(exc)

    @app.errorhandler(ScaleScopeError)
    def _core(exc: ScaleScopeError):
        if exc.http_status >= 500:
            log.error("core error %s: %s", exc.code, exc.detail)
        return respond(from_core_error(exc))

    @app.errorhandler(HTTPException)
    def _http(exc: HTTPException):
        return respond(from_http_exception(exc))

    @app.errorhandler(Exception)
    def _unexpected(exc: Exception):
        # The traceback goes to the log (with the request id), never to the client.
        log.exception("unhandled error")
        return respond(Problem(500, "internal error; the request id identifies it in the server log"))
