"""The ScaleScope REST API: ``create_app(settings=None)`` builds the Flask app (gunicorn: ``api.wsgi:app``)."""

from __future__ import annotations

from flask import Flask, request

from api.envelope import MULTIPART_OVERHEAD, upload_body_bytes
from service.config import Settings, get_settings

API_VERSION = "1.0"


def _description(settings: Settings) -> str:
    return (
        "Frequency-scale saliency audits of HKS/WKS shape retrieval as a batch service.\n\n"
        "Errors are RFC 9457 `application/problem+json` documents (`type`, `title`, `status`, `detail`, `code`).\n"
        "Write operations need `Authorization: Bearer <key>` (keys from `scalescope apikey create NAME`); reads are "
        + ("keyed too on this server.\n" if settings.read_requires_key else "open on this server.\n")
        + "\nKeys have a role: a reader reads; a writer creates datasets (their owner) and writes into its own and the "
        "ones shared with it; an admin does everything. A `private` dataset is its owner's, its grantees' and the "
        "admins': for anyone else it and everything in it answer 404, as for an id that does not exist; a refused "
        "write to a dataset the caller may read answers 403 (`forbidden`).\n"
        + f"\nLimits: a request body of at most {settings.max_upload_bytes} bytes per file "
        f"(+{MULTIPART_OVERHEAD} bytes of multipart envelope per request, 413 beyond); at most "
        f"{settings.max_vertices} vertices per stored mesh; `POST /api/v1/search` computes the query's spectrum on "
        f"the spot and accepts at most {settings.search_max_vertices} vertices (413 beyond); "
        f"{settings.upload_rate_per_minute} uploaded files per minute per key (429 beyond); "
        f"{settings.read_rate_per_minute} reads per minute per "
        + ("key" if settings.read_requires_key else "client address")
        + " (each query of a neighbours batch counts; `RateLimit-*` headers, 429 with `Retry-After` beyond)."
    )


def create_app(settings: Settings | None = None) -> Flask:
    """The app for ``settings`` (default: from the environment). Does not touch the database until a request."""
    from api import analyses, datasets, descriptors, health, meshes, neighbors, search, signature
    from api.auth import make_rate_limiter
    from api.limits import install_limits
    from api.openapi import IdConverter, ScaleScopeApi, id_param_schema
    from api.problems import register_error_handlers
    from api.request_log import configure_logging, install_request_logging
    from api.security_headers import install_security_headers
    from api.serialize import StrictJSONProvider
    from api.state import EXTENSION, ApiState, current_caller, rate_headers, rate_limit_reads
    from api.web import bp as web_pages
    from service.neighbors import NeighborIndex
    from service.storage.db import session_factory

    settings = settings or get_settings()
    app = Flask("scalescope.api")
    app.json = StrictJSONProvider(app)  # no NaN/Infinity in any body (api/serialize.py)
    app.config.update(
        API_TITLE="ScaleScope",
        API_VERSION=API_VERSION,
        OPENAPI_VERSION="3.0.3",
        OPENAPI_URL_PREFIX="/",
        OPENAPI_JSON_PATH="openapi.json",
        MAX_CONTENT_LENGTH=upload_body_bytes(settings),
        JSON_SORT_KEYS=False,
        API_SPEC_OPTIONS={
            "info": {"description": _description(settings)},
            "components": {"securitySchemes": {"bearerAuth": {"type": "http", "scheme": "bearer"}}},
        },
    )
    configure_logging(settings.log_level)
    sessions = session_factory(settings)
    app.extensions[EXTENSION] = ApiState(
        settings=settings,
        sessions=sessions,
        index=NeighborIndex(settings.neighbors_cache_dir, settings.neighbors_cache_bytes,
                            namespace=settings.database_url,
                            reconcile_seconds=settings.neighbors_reconcile_seconds, sessions=sessions,
                            batch_threads=settings.neighbors_batch_threads),
        limiter=make_rate_limiter(settings),
        read_limiter=make_rate_limiter(settings, "read"),
    )
    install_request_logging(app)
    install_limits(app)  # bodies, JSON nesting, control characters: before anything reads or authenticates
    install_security_headers(app)

    @app.before_request
    def _authenticate() -> None:
        # keyed reads need a key; with open reads a request that sends one is still that key's (its private
        # datasets), so it is checked here, before any view opens its unit of work
        if request.path.startswith("/api/") and (settings.read_requires_key or request.headers.get("Authorization")):
            current_caller()

    @app.before_request
    def _read_rate() -> None:
        if neighbors.rate_limited_request():
            rate_limit_reads(1)

    @app.after_request
    def _read_rate_headers(response):
        from flask import g

        rate = g.get("read_rate")
        if rate is not None:
            response.headers.update(rate_headers(rate))
        return response

    app.url_map.converters["id"] = IdConverter
    api = ScaleScopeApi(app)
    api.register_converter(IdConverter, id_param_schema)
    for module in (health, datasets, meshes, signature, descriptors, neighbors, analyses, search):
        api.register_blueprint(module.blp)
    app.register_blueprint(web_pages)  # the dashboard pages: plain Flask, not part of the OpenAPI document
    register_error_handlers(app)  # after flask-smorest's: problem+json wins
    return app
