"""The dashboard's blueprint and what every page shares: its headers (CSP), the keyed-reads gate, the template
filters and globals, the 404 of a page its viewer may not see, and the saliency curves of a results document."""

from __future__ import annotations

import math
from typing import NoReturn

from flask import Blueprint, Response, abort, make_response, render_template, request
from jinja2.exceptions import UndefinedError

from api.state import current_caller, settings
from service import access
from service.errors import NotFoundError

bp = Blueprint("web", __name__, template_folder="templates", static_folder="static",
               static_url_path="/assets")

CSP = ("default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; "
       "connect-src 'self'; object-src 'none'; base-uri 'none'; frame-ancestors 'none'; form-action 'self'")


@bp.after_request
def _headers(response: Response) -> Response:
    response.headers["Content-Security-Policy"] = CSP
    response.headers["X-Content-Type-Options"] = "nosniff"
    response.headers["Referrer-Policy"] = "same-origin"
    return response


@bp.before_request
def _keyed_reads():
    """With keyed reads a page needs ``Authorization`` too; without one, the shell that fetches it with the key."""
    if not settings().read_requires_key or request.endpoint == "web.static":
        return None
    if not request.headers.get("Authorization"):
        return render_template("locked.html"), 401, {"WWW-Authenticate": 'Bearer realm="scalescope"'}
    current_caller()  # a wrong key is the API's 401 problem
    return None


@bp.app_template_filter("pct")
def _pct(value) -> str:
    return f"{100.0 * float(value or 0.0):.0f}%"


@bp.app_template_filter("num")
def _num(value, digits: int = 3) -> str:
    try:
        x = float(value)
    except (TypeError, ValueError, UndefinedError):  # a metric only one of two compared analyses has
        return "n/a"
    return "n/a" if not math.isfinite(x) else f"{x:.{digits}f}"


def not_found() -> NoReturn:
    """Answer 404: the "key needed" shell for an anonymous viewer (the tab's key may see more), else the plain
    404 page."""
    if not request.headers.get("Authorization"):
        abort(make_response(render_template("locked.html", missing=True), 404))
    abort(404)


def readable(session, principal, dataset_id: int) -> bool:
    try:
        access.require_dataset_access(session, principal, dataset_id)
    except NotFoundError:
        return False
    return True


@bp.app_context_processor
def _template_globals() -> dict:
    # a page fetched with a key (keyed reads, or a private dataset's page loaded by the "key needed" shell) loads
    # its images with the key too
    return {"config_read_requires_key": settings().read_requires_key or bool(request.headers.get("Authorization"))}



def saliency_curves(results: dict | None) -> dict[str, list[float]]:
    """The saliency curves s_i of a results document by descriptor kind (the well-formed ones: non-empty lists of
    numbers)."""
    out = {}
    for kind, values in ((results or {}).get("saliency") or {}).items():
        if isinstance(values, list) and values and all(isinstance(v, (int, float)) for v in values):
            out[kind] = [float(v) for v in values]
    return out
