"""The API's WSGI application for an installed wheel (``gunicorn scalescope.wsgi:app``): ``api.wsgi.app`` after
:mod:`scalescope` made the core names importable."""

from __future__ import annotations

import scalescope  # noqa: F401  (installs the core import hook first)
from api.wsgi import app

__all__ = ["app"]
