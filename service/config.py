"""Settings read once from environment variables, shared by the CLI, the workers and the API.

Every variable, its default and its meaning is listed in the README's configuration table.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field


def _int(name: str, default: int) -> int:
    raw = os.environ.get(name)
    if raw is None or raw == "":
        return default
    try:
        return int(raw)
    except ValueError as exc:  # a typo in the environment must not pass silently
        raise ValueError(f"environment variable {name}={raw!r} is not an integer") from exc


def _bool(name: str, default: bool) -> bool:
    raw = os.environ.get(name)
    if raw is None or raw == "":
        return default
    return raw.strip().lower() in {"1", "true", "yes", "on"}


@dataclass(frozen=True)
class Settings:
    """All configuration. Build with :func:`get_settings` (environment) or directly in tests."""

    database_url: str = "sqlite:///scalescope.db"
    broker_url: str | None = None  # None: the embedded local process pool, no servers
    result_backend: str | None = None
    k_max: int = 150
    k: int = 100
    t: int = 32
    max_upload_bytes: int = 50 * 1024 * 1024
    max_vertices: int = 200_000
    search_max_vertices: int = 20_000  # on-the-spot descriptor for POST /search
    workers: int = field(default_factory=lambda: os.cpu_count() or 1)
    read_requires_key: bool = False
    api_keys: tuple[str, ...] = ()  # extra keys from the environment (hashed on use, never stored)
    upload_rate_per_minute: int = 600
    log_level: str = "INFO"
    task_time_limit: int = 3600
    # On Celery: analyses of fewer shapes run their query blocks in the analysis task's own process (below it the
    # dispatch and database round trips of a block cost more than its work; the blocks are the same).
    distributed_min_shapes: int = 1000


def get_settings() -> Settings:
    """Read :class:`Settings` from the environment (documented defaults when unset)."""
    env = os.environ.get
    keys = tuple(k.strip() for k in env("SCALESCOPE_API_KEYS", "").split(",") if k.strip())
    return Settings(
        database_url=env("DATABASE_URL") or "sqlite:///scalescope.db",
        broker_url=env("CELERY_BROKER_URL") or None,
        result_backend=env("CELERY_RESULT_BACKEND") or None,
        k_max=_int("SCALESCOPE_K_MAX", 150),
        k=_int("SCALESCOPE_K", 100),
        t=_int("SCALESCOPE_T", 32),
        max_upload_bytes=_int("SCALESCOPE_MAX_UPLOAD_BYTES", 50 * 1024 * 1024),
        max_vertices=_int("SCALESCOPE_MAX_VERTICES", 200_000),
        search_max_vertices=_int("SCALESCOPE_SEARCH_MAX_VERTICES", 20_000),
        workers=_int("SCALESCOPE_WORKERS", os.cpu_count() or 1),
        read_requires_key=_bool("SCALESCOPE_READ_REQUIRES_KEY", False),
        api_keys=keys,
        upload_rate_per_minute=_int("SCALESCOPE_UPLOAD_RATE_PER_MINUTE", 600),
        log_level=env("SCALESCOPE_LOG_LEVEL") or "INFO",
        task_time_limit=_int("SCALESCOPE_TASK_TIME_LIMIT", 3600),
        distributed_min_shapes=_int("SCALESCOPE_DISTRIBUTED_MIN_SHAPES", 1000),
    )
