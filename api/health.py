"""Liveness (the process answers) and readiness (the database and the broker answer)."""

from __future__ import annotations

from flask import current_app

from api import schemas
from api.openapi import Blueprint
from api.state import settings, state
from service.storage import repository as repo

blp = Blueprint("health", __name__, description="Liveness and readiness probes")


@blp.route("/healthz")
@blp.response(200, schemas.Liveness)
def healthz():
    """Liveness: the API process is up (touches nothing else)."""
    return {"status": "ok"}


def _check_database() -> str:
    try:
        with state().sessions() as session:
            repo.ping(session)
        return "ok"
    except Exception as exc:  # any failure means not ready; say which
        current_app.logger.warning("readiness: database: %s", exc)
        return f"error: {type(exc).__name__}"


def _check_broker() -> str:
    url = settings().broker_url
    if not url:
        return "not configured (embedded local pool)"
    if not url.startswith(("redis://", "rediss://", "unix://")):
        return "not checked (not a Redis URL)"
    try:
        import redis

        client = redis.Redis.from_url(url, socket_timeout=2, socket_connect_timeout=2)
        try:
            client.ping()
        finally:
            client.close()
        return "ok"
    except Exception as exc:
        current_app.logger.warning("readiness: broker: %s", exc)
        return f"error: {type(exc).__name__}"


@blp.route("/readyz")
@blp.response(200, schemas.Readiness)
@blp.alt_response(503, schema=schemas.Readiness, description="a dependency does not answer")
def readyz():
    """Readiness: `SELECT 1` on the database and a Redis `PING` on the broker (when one is configured)."""
    checks = {"database": _check_database(), "broker": _check_broker()}
    ready = not any(value.startswith("error") for value in checks.values())
    return {"status": "ready" if ready else "unavailable", "checks": checks}, (200 if ready else 503)
