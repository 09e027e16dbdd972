"""The unit tier runs without services: a test here that asks for one of them fails the collection, and an
in-process connection to PostgreSQL's or Redis's port (or any psycopg connection) fails the test (move such a test
to tests/integration or tests/system)."""

from __future__ import annotations

import socket
from pathlib import Path

import psycopg
import pytest

UNIT = Path(__file__).resolve().parent
# The fixtures of tests/conftest.py that reach a service (pytest's fixture closure makes fixtures built on them
# count too); shared_datasets (files only) is allowed.
SERVICE_FIXTURES = frozenset({
    "pg_url", "pg_settings", "pg_engine", "db_session", "celery_env", "start_worker", "celery_settings",
    "api_settings", "make_app", "app", "client", "api_key", "auth",
})
SERVICE_PORTS = frozenset({5432, 6379})


def service_fixtures(item: pytest.Item) -> list[str]:
    """The service fixtures ``item`` requests, directly or through other fixtures."""
    return sorted(SERVICE_FIXTURES.intersection(getattr(item, "fixturenames", ())))


def pytest_collection_modifyitems(config, items):
    bad = []
    for item in items:
        if item.path.resolve().is_relative_to(UNIT) and service_fixtures(item):
            bad.append(f"{item.nodeid} uses {', '.join(service_fixtures(item))}")
    if bad:
        raise pytest.UsageError("unit tests must not use services (move them to tests/integration or "
                                "tests/system):\n  " + "\n  ".join(bad))


@pytest.fixture(autouse=True)
def _no_service_sockets(monkeypatch):
    """Refuse connections to PostgreSQL's and Redis's ports from the test's own process."""
    connect = socket.socket.connect

    def guarded(self, address):
        if isinstance(address, tuple) and len(address) >= 2 and address[1] in SERVICE_PORTS:
            raise AssertionError(f"a unit test connected to {address[0]}:{address[1]} (a service): move it to "
                                 "tests/integration or tests/system")
        return connect(self, address)

    monkeypatch.setattr(socket.socket, "connect", guarded)
    # libpq opens its socket in C, past the guard above: refuse PostgreSQL connections where psycopg makes them.
    for cls in (psycopg.Connection, psycopg.AsyncConnection):
        monkeypatch.setattr(cls, "connect", classmethod(_refuse_postgresql))
    monkeypatch.setattr(psycopg, "connect", psycopg.Connection.connect)  # the module's alias, bound at import


def _refuse_postgresql(cls, *args, **kwargs):
    raise AssertionError("a unit test connected to PostgreSQL (a service): move it to tests/integration or "
                         "tests/system")
