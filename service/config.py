"""Settings read once from environment variables, shared by the CLI, the workers and the API.

Each :class:`Settings` field declares its variable, its default and its parser in one place (:func:`setting`);
:func:`get_settings` reads them all. Parsing is strict: a value that does not parse (``SCALESCOPE_K=abc``,
``SCALESCOPE_READ_REQUIRES_KEY=ture``) raises :class:`service.errors.ConfigError` naming the variable, never a
silent default. An unset or empty variable means the default. The README's configuration table lists them all.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from typing import Any

from service.errors import ConfigError

_TRUE = {"1", "true", "yes", "on"}
_FALSE = {"0", "false", "no", "off"}


def parse_int(name: str, raw: str) -> int:
    try:
        return int(raw)
    except ValueError as exc:
        raise ConfigError(f"environment variable {name}={raw!r} is not an integer") from exc


def parse_positive_int(name: str, raw: str) -> int:
    value = parse_int(name, raw)
    if value < 1:
        raise ConfigError(f"environment variable {name}={raw!r} must be a positive integer")
    return value


def parse_non_negative_int(name: str, raw: str) -> int:
    value = parse_int(name, raw)
    if value < 0:
        raise ConfigError(f"environment variable {name}={raw!r} must be a non-negative integer")
    return value


def parse_bool(name: str, raw: str) -> bool:
    value = raw.strip().lower()
    if value in _TRUE:
        return True
    if value in _FALSE:
        return False
    raise ConfigError(f"environment variable {name}={raw!r} is not a boolean (use one of "
                      f"{', '.join(sorted(_TRUE))} or {', '.join(sorted(_FALSE))})")


def parse_str(name: str, raw: str) -> str:
    return raw


def parse_queue(name: str, raw: str) -> str:
    """A Celery queue name: non-blank, no whitespace (a stray space would name a queue no worker consumes)."""
    if not raw.strip() or raw != raw.strip() or any(c.isspace() for c in raw):
        raise ConfigError(f"environment variable {name}={raw!r} is not a queue name (non-empty, no whitespace)")
    return raw


def parse_keys(name: str, raw: str) -> tuple[str, ...]:
    return tuple(k.strip() for k in raw.split(",") if k.strip())


def parse_log_level(name: str, raw: str) -> str:
    level = raw.strip().upper()
    if level not in {"DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL"}:
        raise ConfigError(f"environment variable {name}={raw!r} is not a log level (DEBUG, INFO, WARNING, ERROR, "
                          f"CRITICAL)")
    return level


def setting(env: str, default: Any = None, parse: Callable[[str, str], Any] = parse_str, *,
            default_factory: Callable[[], Any] | None = None) -> Any:
    """A Settings field read from ``env`` with ``parse(name, raw)``; unset or empty means the default."""
    metadata = {"env": env, "parse": parse}
    if default_factory is not None:
        return field(default_factory=default_factory, metadata=metadata)
    return field(default=default, metadata=metadata)


@dataclass(frozen=True)
class Settings:
    """All configuration. Build with :func:`get_settings` (environment) or directly in tests."""

    database_url: str = setting("DATABASE_URL", "sqlite:///scalescope.db")
    broker_url: str | None = setting("CELERY_BROKER_URL")  # None: the embedded local process pool, no servers
    result_backend: str | None = setting("CELERY_RESULT_BACKEND")
    # lets deployments share one Redis
    celery_queue: str = setting("SCALESCOPE_CELERY_QUEUE", "scalescope", parse_queue)
    k_max: int = setting("SCALESCOPE_K_MAX", 150, parse_positive_int)
    k: int = setting("SCALESCOPE_K", 100, parse_positive_int)
    t: int = setting("SCALESCOPE_T", 32, parse_positive_int)
    max_upload_bytes: int = setting("SCALESCOPE_MAX_UPLOAD_BYTES", 50 * 1024 * 1024, parse_positive_int)
    max_vertices: int = setting("SCALESCOPE_MAX_VERTICES", 200_000, parse_positive_int)
    # on-the-spot descriptor for POST /search
    search_max_vertices: int = setting("SCALESCOPE_SEARCH_MAX_VERTICES", 20_000, parse_positive_int)
    workers: int = setting("SCALESCOPE_WORKERS", parse=parse_positive_int, default_factory=lambda: os.cpu_count() or 1)
    read_requires_key: bool = setting("SCALESCOPE_READ_REQUIRES_KEY", False, parse_bool)
    # extra keys from the environment (hashed on use, never stored)
    api_keys: tuple[str, ...] = setting("SCALESCOPE_API_KEYS", (), parse_keys)
    upload_rate_per_minute: int = setting("SCALESCOPE_UPLOAD_RATE_PER_MINUTE", 600, parse_positive_int)
    log_level: str = setting("SCALESCOPE_LOG_LEVEL", "INFO", parse_log_level)
    task_time_limit: int = setting("SCALESCOPE_TASK_TIME_LIMIT", 3600, parse_positive_int)
    # On Celery: analyses of fewer shapes run their query blocks in the analysis task's own process (the same
    # blocks). Measured (bench/analysis_scale.py --compare-local, bench/README.md): dispatching costs ~30 % more
    # CPU at 600 shapes (+1.3-2.0 s of 5-7 s) and ~20 % at 2,000 (+4-6 s of 26-31 s), while only free worker
    # processes can divide the wall time: the break-even on 2 free processes lies between 600 and 2,000 shapes.
    distributed_min_shapes: int = setting("SCALESCOPE_DISTRIBUTED_MIN_SHAPES", 1000, parse_non_negative_int)
    # neighbour index (service/neighbors/): shared memory-mapped files, a per-process byte bound (LRU)
    neighbors_cache_bytes: int = setting("SCALESCOPE_NEIGHBORS_CACHE_BYTES", 2 * 1024**3, parse_positive_int)
    neighbors_cache_dir: str = setting("SCALESCOPE_NEIGHBORS_CACHE_DIR",
                                       default_factory=lambda: default_neighbors_dir())
    neighbors_reconcile_seconds: int = setting("SCALESCOPE_NEIGHBORS_RECONCILE_SECONDS", 60, parse_non_negative_int)
    # threads one neighbours request uses: a batch's parts, or a full pass's row ranges (1: the request's own)
    neighbors_batch_threads: int = setting("SCALESCOPE_NEIGHBORS_BATCH_THREADS", 2, parse_positive_int)
    # reads per minute per key (or per client address when reads are open)
    read_rate_per_minute: int = setting("SCALESCOPE_READ_RATE_PER_MINUTE", 6000, parse_positive_int)
    # deliveries of a mesh job that died (worker lost) before the mesh is failed as a poison mesh
    max_attempts: int = setting("SCALESCOPE_MAX_ATTEMPTS", 3, parse_positive_int)
    # the SI-HKS and ShapeDNA families of every mesh (beyond the paper; about a quarter of a mesh's CPU)
    families: bool = setting("SCALESCOPE_FAMILIES", True, parse_bool)
    # recovery (workers/leases.py, workers/reconcile.py): a worker holds a mesh or analysis job for this long and
    # renews it while the job runs; the reconciler in every `scalescope worker` looks this often (0: never) for
    # work whose lease expired or whose message the broker lost
    lease_seconds: int = setting("SCALESCOPE_LEASE_SECONDS", 60, parse_positive_int)
    reconcile_seconds: int = setting("SCALESCOPE_RECONCILE_SECONDS", 10, parse_non_negative_int)
    # abuse limits of the API (README, Security model: Limits): slow clients, bodies, JSON, .npz, caches
    read_timeout: int = setting("SCALESCOPE_READ_TIMEOUT", 10, parse_positive_int)
    min_body_rate: int = setting("SCALESCOPE_MIN_BODY_RATE", 64 * 1024, parse_positive_int)
    max_json_bytes: int = setting("SCALESCOPE_MAX_JSON_BYTES", 64 * 1024, parse_positive_int)
    max_json_depth: int = setting("SCALESCOPE_MAX_JSON_DEPTH", 32, parse_positive_int)
    max_npz_uncompressed_bytes: int = setting("SCALESCOPE_MAX_NPZ_UNCOMPRESSED_BYTES", 1024**3, parse_positive_int)
    view_cache_bytes: int = setting("SCALESCOPE_VIEW_CACHE_BYTES", 256 * 1024**2, parse_positive_int)
    auth_failures_per_minute: int = setting("SCALESCOPE_AUTH_FAILURES_PER_MINUTE", 30, parse_positive_int)


def default_neighbors_dir() -> str:
    """``$TMPDIR/scalescope-neighbors`` (put it on a disk, not a tmpfs: the float64 copy is read from there)."""
    return os.path.join(tempfile.gettempdir(), "scalescope-neighbors")


def environment_variables() -> dict[str, str]:
    """``{field name: environment variable}`` of every setting (the README table is checked against it)."""
    return {f.name: f.metadata["env"] for f in fields(Settings)}


def get_settings(environ: dict[str, str] | None = None) -> Settings:
    """Read :class:`Settings` from the environment (``environ``, default ``os.environ``); documented defaults when
    unset. Raises :class:`ConfigError` naming the first variable whose value does not parse."""
    env = os.environ if environ is None else environ
    values = {}
    for f in fields(Settings):
        raw = env.get(f.metadata["env"])
        if raw is not None and raw != "":
            values[f.name] = f.metadata["parse"](f.metadata["env"], raw)
    return Settings(**values)
