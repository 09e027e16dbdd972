"""Engine and sessions built from :class:`service.config.Settings`, plus schema upgrade through Alembic.

PostgreSQL URLs are normalised to the psycopg 3 driver (``postgresql+psycopg://``); SQLite connections get WAL
(readers do not block the single writer of the local pool), enforced foreign keys (SQLite ignores them by
default, and ON DELETE CASCADE depends on them) and a busy timeout (several processes write the same file).
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from sqlalchemy import Engine, create_engine, event, text
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session, sessionmaker

from service.config import Settings, get_settings

_ENGINES: dict[str, Engine] = {}
_LOCK = threading.Lock()
_UPGRADED: set[str] = set()


def normalize_url(url: str) -> str:
    """Map ``postgres://`` / ``postgresql://`` (and psycopg2) URLs to the psycopg 3 driver; others unchanged."""
    if url.startswith("postgres://"):
        url = "postgresql://" + url[len("postgres://") :]
    parsed = make_url(url)
    if parsed.get_backend_name() == "postgresql" and parsed.get_driver_name() != "psycopg":
        parsed = parsed.set(drivername="postgresql+psycopg")
    return parsed.render_as_string(hide_password=False)


def backend_name(url: str) -> str:
    """``"postgresql"`` or ``"sqlite"`` (or whatever other backend the URL names)."""
    return make_url(normalize_url(url)).get_backend_name()


def _sqlite_pragmas(dbapi_connection, _record) -> None:
    # pysqlite's own transaction handling emits no BEGIN before a SAVEPOINT, so a released savepoint
    # (begin_nested) committed at once and a later rollback could not undo it. SQLAlchemy's documented fix:
    # the driver in autocommit mode and BEGIN emitted by SQLAlchemy (``_sqlite_begin``).
    dbapi_connection.isolation_level = None
    cursor = dbapi_connection.cursor()
    # Spectra are ~3 MB blobs: 64 KiB pages write them in 16x fewer overflow pages and WAL frames (~15% less
    # CPU per stored mesh, measured). Takes effect only on a new file (before WAL is set); a no-op otherwise.
    cursor.execute("PRAGMA page_size=65536")
    cursor.execute("PRAGMA journal_mode=WAL")
    cursor.execute("PRAGMA foreign_keys=ON")
    cursor.execute("PRAGMA busy_timeout=30000")
    cursor.execute("PRAGMA synchronous=NORMAL")  # safe with WAL; a crash loses at most the last commit
    cursor.close()


def _sqlite_begin(connection) -> None:
    connection.exec_driver_sql("BEGIN")


def make_engine(url: str) -> Engine:
    """A new engine for ``url`` (no caching; tests and :func:`get_engine` use it)."""
    url = normalize_url(url)
    if backend_name(url) == "sqlite":
        database = make_url(url).database
        if database and database != ":memory:":
            Path(database).expanduser().resolve().parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(url, connect_args={"timeout": 30})
        event.listen(engine, "connect", _sqlite_pragmas)
        event.listen(engine, "begin", _sqlite_begin)
        return engine
    return create_engine(url, pool_pre_ping=True, pool_size=5, max_overflow=5)


def get_engine(settings: Settings | None = None) -> Engine:
    """The process-wide engine for the configured ``DATABASE_URL`` (one per URL and process)."""
    url = normalize_url((settings or get_settings()).database_url)
    with _LOCK:
        engine = _ENGINES.get(url)
        if engine is None:
            engine = _ENGINES[url] = make_engine(url)
        return engine


def dispose_engines() -> None:
    """Forget every cached engine (after a fork: a child must not reuse the parent's connections)."""
    with _LOCK:
        for engine in _ENGINES.values():
            engine.dispose(close=False)
        _ENGINES.clear()


def session_factory(settings: Settings | None = None) -> sessionmaker[Session]:
    return sessionmaker(bind=get_engine(settings), expire_on_commit=False)


@contextmanager
def unit_of_work(sessions: sessionmaker[Session]) -> Iterator[Session]:
    """A session from ``sessions`` that commits on success and rolls back on any exception."""
    session = sessions()
    try:
        yield session
        session.commit()
    except BaseException:
        session.rollback()
        raise
    finally:
        session.close()


def session_scope(settings: Settings | None = None):
    """One unit of work on the database of ``settings``: commit on success, roll back on any exception."""
    return unit_of_work(session_factory(settings))


def alembic_config(url: str):
    """An Alembic config pointing at the packaged ``migrations/`` folder (works without alembic.ini)."""
    from alembic.config import Config

    import migrations

    config = Config()
    config.set_main_option("script_location", str(Path(migrations.__file__).resolve().parent))
    # ``%`` is ConfigParser interpolation: escape it in passwords.
    config.set_main_option("sqlalchemy.url", normalize_url(url).replace("%", "%%"))
    return config


def upgrade(settings: Settings | None = None, revision: str = "head") -> None:
    """Run ``alembic upgrade head`` on the configured database."""
    from alembic import command

    command.upgrade(alembic_config((settings or get_settings()).database_url), revision)


def ensure_schema(settings: Settings | None = None) -> None:
    """Upgrade the schema once per process and URL (the CLI calls it so that SQLite needs no setup step)."""
    url = normalize_url((settings or get_settings()).database_url)
    if url in _UPGRADED:
        return
    upgrade(settings or get_settings())
    _UPGRADED.add(url)


def ping(session: Session) -> None:
    """One round trip to the database (readiness); raises whatever the driver raises when it is not there."""
    session.execute(text("SELECT 1")).scalar_one()
