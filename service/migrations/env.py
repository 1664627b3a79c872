"""Alembic's environment: the connection comes from :func:`service.migrations.migrate_to_head`
(no alembic.ini, no logging set-up, no URL of its own)."""

from alembic import context

connection = context.config.attributes["connection"]
context.configure(connection=connection, target_metadata=None, transactional_ddl=True)
with context.begin_transaction():
    context.run_migrations()
