"""The schema comes from the Alembic migrations, and they agree with the models."""

from __future__ import annotations

from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import inspect

from backend import db
from backend.models import Base

# Alembic cannot compare expression indexes (`score DESC`) with what it reflects; that one is
# checked by its definition instead.
EXPRESSION_INDEXES = {"ix_pairs_open"}


def _skip_expression_indexes(obj, name, type_, reflected, compare_to):
    return not (type_ == "index" and name in EXPRESSION_INDEXES)


def test_migrations_and_models_agree(database_url):
    engine = db.make_engine(database_url)
    with engine.connect() as conn:
        context = MigrationContext.configure(
            conn, opts={"include_object": _skip_expression_indexes}
        )
        diff = compare_metadata(context, Base.metadata)
        if engine.dialect.name == "sqlite":
            definition = conn.exec_driver_sql(
                "SELECT sql FROM sqlite_master WHERE name = 'ix_pairs_open'"
            ).scalar_one()
        else:
            definition = conn.exec_driver_sql(
                "SELECT indexdef FROM pg_indexes WHERE indexname = 'ix_pairs_open'"
            ).scalar_one()
    engine.dispose()
    assert diff == []
    normalized = " ".join(definition.replace('"', "").split()).lower()
    assert "score desc, id" in normalized and "pending" in normalized and "where" in normalized


def test_upgrade_from_empty_and_downgrade_to_empty(tmp_path):
    url = f"sqlite:///{tmp_path / 'fresh.sqlite3'}"
    db.upgrade(url)
    engine = db.make_engine(url)
    assert db.current_revision(engine) == db.head_revision(url)
    assert set(Base.metadata.tables) <= set(inspect(engine).get_table_names())
    from alembic import command

    command.downgrade(db.alembic_config(url), "base")
    assert set(inspect(engine).get_table_names()) == {"alembic_version"}
    engine.dispose()


def test_sqlite_runs_in_wal_mode_with_foreign_keys(tmp_path):
    url = f"sqlite:///{tmp_path / 'pragmas.sqlite3'}"
    engine = db.make_engine(url)
    with engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
    engine.dispose()


def test_service_refuses_a_database_behind_the_migrations(tmp_path):
    import pytest
    from fastapi.testclient import TestClient

    from backend.app import SchemaOutOfDateError, create_app
    from backend.settings import ServiceSettings

    settings = ServiceSettings(data_dir=tmp_path, migrate_on_start=False)
    with (
        pytest.raises(SchemaOutOfDateError, match="ubp2 db upgrade"),
        TestClient(create_app(settings)),
    ):
        pass
