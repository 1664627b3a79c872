"""The schema migrations (service/migrations/, Alembic) on SQLite: from an empty database and
from the schema the store created before migrations existed (PostgreSQL: test_postgres.py)."""

from __future__ import annotations

import importlib

import sqlalchemy as sa

from service.store import Store

#: The store's schema before migrations (commit 8302afc), as a database of that time has it.
BEFORE_MIGRATIONS = importlib.import_module("service.migrations.versions.0001_baseline").STATEMENTS


def test_an_empty_database_is_migrated_to_the_newest_revision(tmp_path):
    store = Store(tmp_path)
    assert store.schema_version == "0009"
    indexes = {i["name"] for i in sa.inspect(store.db.engine).get_indexes("jobs")}
    assert {"jobs_by_speaker", "jobs_by_state"} <= indexes
    store.close()
    assert Store(tmp_path).schema_version == "0009"  # a second start changes nothing


def test_a_database_from_before_migrations_is_stamped_and_upgraded_keeping_its_rows(tmp_path):
    path = tmp_path / "facecodec.sqlite3"
    engine = sa.create_engine(f"sqlite:///{path}")
    with engine.begin() as conn:
        for statement in BEFORE_MIGRATIONS:
            conn.execute(sa.text(statement))
        conn.execute(sa.text("INSERT INTO tenants (name, created_at) VALUES ('acme', 1.0)"))
        conn.execute(sa.text("INSERT INTO speakers (tenant, name, created_at) VALUES ('acme', 'bob', 1.0)"))
    engine.dispose()
    store = Store(tmp_path)
    assert store.schema_version == "0009"
    assert [t.name for t in store.tenants.all()] == ["acme"]
    assert store.speakers.get("acme", "bob").name == "bob"
    assert "jobs_by_state" in {i["name"] for i in sa.inspect(store.db.engine).get_indexes("jobs")}
    store.close()
