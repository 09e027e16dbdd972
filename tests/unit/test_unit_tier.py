"""The unit tier's guard (tests/unit/conftest.py): no service from a unit test, other sockets untouched."""

from __future__ import annotations

import socket

import psycopg
import pytest
import redis


@pytest.mark.parametrize("port", [5432, 6379])
def test_a_socket_to_a_service_port_fails_the_test(port):
    with socket.socket() as s, pytest.raises(AssertionError, match="tests/integration"):
        s.connect(("127.0.0.1", port))


def test_redis_and_psycopg_connections_fail_the_test():
    with pytest.raises(AssertionError, match="tests/integration"):
        redis.Redis(host="127.0.0.1", port=6379, socket_connect_timeout=1).ping()
    with pytest.raises(AssertionError, match="PostgreSQL"):
        psycopg.connect("postgresql://postgres@127.0.0.1:5432/postgres", connect_timeout=1)


def test_other_sockets_still_connect():
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen(1)
        with socket.create_connection(server.getsockname(), timeout=5):
            pass


def test_every_unit_test_carries_the_unit_marker(request):
    assert request.node.get_closest_marker("unit") is not None


def test_sqlalchemy_on_postgresql_fails_the_test():
    import sqlalchemy

    engine = sqlalchemy.create_engine("postgresql+psycopg://postgres@127.0.0.1:5432/postgres")
    with pytest.raises(AssertionError, match="PostgreSQL"):
        engine.connect()
    engine.dispose()
