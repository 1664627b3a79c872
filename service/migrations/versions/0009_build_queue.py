"""The build queue's tables on PostgreSQL: procrastinate's schema (``service/build_queue.py``).

The schema is the one of the procrastinate release pinned in ``pyproject.toml``; moving to a
release whose schema differs needs its migrations applied in a new revision. SQLite has no
task queue (builds run in the service's own threads there): nothing to do.
"""

from alembic import op

revision = "0009"
down_revision = "0008"


def upgrade() -> None:
    bind = op.get_bind()
    if bind.dialect.name != "postgresql":
        return
    from procrastinate.schema import SchemaManager

    # Sent as it is, on the migration's transaction, by the driver's own cursor: given no
    # parameters at all, psycopg reads no '%' in it as a placeholder.
    driver = bind.connection.dbapi_connection
    assert driver is not None  # a connection in use
    cursor = driver.cursor()
    try:
        cursor.execute(SchemaManager.get_schema())
    finally:
        cursor.close()
