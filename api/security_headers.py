"""Response headers every answer carries: no MIME sniffing, no framing, no referrer leaks.

``X-Content-Type-Options: nosniff`` on every response (a JSON or text body is never run as a script or a page);
``X-Frame-Options: DENY`` and ``Content-Security-Policy: frame-ancestors 'none'`` (no clickjacking of the
dashboard); ``Referrer-Policy: same-origin`` (ids in URLs stay on this server). TLS and HSTS belong to the proxy
in front (README, Security model).
"""

from __future__ import annotations

from flask import Flask

HEADERS = {
    "X-Content-Type-Options": "nosniff",
    "X-Frame-Options": "DENY",
    "Referrer-Policy": "same-origin",
}


def install_security_headers(app: Flask) -> None:
    @app.after_request
    def _security_headers(response):
        for name, value in HEADERS.items():
            response.headers.setdefault(name, value)
        if "Content-Security-Policy" not in response.headers:
            response.headers["Content-Security-Policy"] = "frame-ancestors 'none'"
        return response
