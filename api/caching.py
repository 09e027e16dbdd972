"""Validators for immutable responses: a strong ETag, ``Cache-Control`` and 304 for a matching ``If-None-Match``.

The ETag is the sha256 of what identifies the bytes (the body itself, or a stored content hash plus the render
parameters), so it is correct across gunicorn workers and restarts. Werkzeug's ``make_conditional`` answers the
conditional request (304 without a body). Reads behind a key are ``private`` (no shared cache may keep them).
"""

from __future__ import annotations

import hashlib

from flask import Response, request

from api.state import settings

MAX_AGE = 3600  # seconds a client may reuse without asking; afterwards it revalidates (cheap 304)


def etag_of(*parts: bytes | str) -> str:
    """sha256 hex (first 32 characters) over ``parts``."""
    digest = hashlib.sha256()
    for part in parts:
        digest.update(part.encode("utf-8") if isinstance(part, str) else part)
        digest.update(b"\x00")
    return digest.hexdigest()[:32]


def immutable(response: Response, etag: str, *, max_age: int = MAX_AGE) -> Response:
    """``response`` with ``ETag`` and ``Cache-Control``, turned into a 304 when the client holds this version."""
    response.set_etag(etag)
    scope = "private" if settings().read_requires_key else "public"
    response.headers["Cache-Control"] = f"{scope}, max-age={max_age}"
    return response.make_conditional(request)
