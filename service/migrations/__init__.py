"""The service database's schema migrations (Alembic), applied at start by
:func:`migrate_to_head` (:class:`service.store.Store` calls it): from an empty database, and from
a database made before migrations existed (its tables, no ``alembic_version``: it is at the
baseline ``0001``, stamped so, then upgraded). Revisions live in ``versions/``; a new one is
``versions/NNNN_what.py`` with ``revision``, ``down_revision`` and ``upgrade()``.
"""

from __future__ import annotations

from pathlib import Path

import sqlalchemy as sa
from alembic import command
from alembic.config import Config
from sqlalchemy.engine import Engine

__all__ = ["BASELINE", "migrate_to_head"]

#: The revision whose schema is the one the store created before migrations existed.
BASELINE = "0001"


def _config(connection: sa.Connection) -> Config:
    config = Config()
    config.set_main_option("script_location", str(Path(__file__).parent))
    config.attributes["connection"] = connection
    return config


def migrate_to_head(engine: Engine) -> str:
    """Bring the database to the newest revision; returns it."""
    with engine.begin() as connection:
        config = _config(connection)
        tables = set(sa.inspect(connection).get_table_names())
        if "tenants" in tables and "alembic_version" not in tables:
            command.stamp(config, BASELINE)  # made before migrations: today's baseline schema
        command.upgrade(config, "head")
        version = connection.execute(sa.text("SELECT version_num FROM alembic_version")).scalar_one()
    return str(version)
