"""Alembic migrations build exactly the models' schema, on PostgreSQL and on SQLite, and downgrade cleanly."""

from __future__ import annotations

import uuid

import pytest
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import inspect, text

from service.config import Settings
from service.storage.db import alembic_config, make_engine, upgrade
from service.storage.models import Base
from tests.helpers import create_database, drop_database, pg_unavailable

TABLES = {"datasets", "meshes", "spectra", "descriptors", "descriptor_sets", "analyses", "figures", "api_keys",
          "analysis_blocks", "dataset_grants"}


def _diff(engine) -> list:
    with engine.connect() as conn:
        context = MigrationContext.configure(conn, opts={"compare_type": True})
        return compare_metadata(context, Base.metadata)


@pytest.fixture()
def fresh_pg_url():
    reason = pg_unavailable()
    if reason:
        pytest.skip(reason)
    name = f"scalescope_migr_{uuid.uuid4().hex[:8]}"
    url = create_database(name)
    yield url
    drop_database(name)


@pytest.mark.services
def test_upgrade_head_on_empty_postgres_matches_models(fresh_pg_url):
    upgrade(Settings(database_url=fresh_pg_url))
    engine = make_engine(fresh_pg_url)
    try:
        assert TABLES <= set(inspect(engine).get_table_names())
        assert _diff(engine) == []
        with engine.connect() as conn:  # the results document is JSONB on PostgreSQL
            kind = conn.execute(text(
                "SELECT data_type FROM information_schema.columns WHERE table_name='analyses' AND column_name='results'"
            )).scalar()
        assert kind == "jsonb"
    finally:
        engine.dispose()


@pytest.mark.services
def test_downgrade_base_then_upgrade_again(fresh_pg_url):
    config = alembic_config(fresh_pg_url)
    command.upgrade(config, "head")
    command.downgrade(config, "base")
    engine = make_engine(fresh_pg_url)
    try:
        assert set(inspect(engine).get_table_names()) == {"alembic_version"}
        command.upgrade(config, "head")
        assert _diff(engine) == []
    finally:
        engine.dispose()


def test_sqlite_upgrade_matches_models_with_pragmas(tmp_path):
    url = f"sqlite:///{tmp_path / 'x.db'}"
    upgrade(Settings(database_url=url))
    engine = make_engine(url)
    try:
        assert _diff(engine) == []
        with engine.connect() as conn:
            assert conn.execute(text("PRAGMA foreign_keys")).scalar() == 1
            assert conn.execute(text("PRAGMA journal_mode")).scalar() == "wal"
    finally:
        engine.dispose()


def test_models_differ_from_an_empty_database_so_the_comparison_can_fail(tmp_path):
    engine = make_engine(f"sqlite:///{tmp_path / 'empty.db'}")
    try:
        added = {op[1].name for op in _diff(engine) if op[0] == "add_table"}
        assert added == TABLES
    finally:
        engine.dispose()
