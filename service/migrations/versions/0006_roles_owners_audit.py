"""Roles within a tenant and an audit log: a tenant key is a manager's (``api_keys.role`` NULL)
or a member's (``'member'``: it changes only the speakers it created, ``speakers.owner_key``);
``audit_log`` records who enrolled, made current, erased a speaker or issued and revoked its
keys."""

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"


def upgrade() -> None:
    op.add_column("api_keys", sa.Column("role", sa.Text(), nullable=True))
    op.add_column("speakers", sa.Column("owner_key", sa.Text(), nullable=True))
    op.execute(
        """CREATE TABLE IF NOT EXISTS audit_log (
        id TEXT PRIMARY KEY,
        tenant TEXT NOT NULL REFERENCES tenants(name) ON DELETE CASCADE,
        at DOUBLE PRECISION NOT NULL,
        actor TEXT NOT NULL,
        action TEXT NOT NULL,
        speaker TEXT,
        detail TEXT NOT NULL)"""
    )
    op.execute("CREATE INDEX IF NOT EXISTS audit_by_tenant ON audit_log (tenant, at)")
