"""Uploads in progress hold their share of the tenant's quota (``uploads``), and a job records
the size of its corpus (``jobs.corpus_bytes``) so that the quota is counted in SQL alone."""

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"


def upgrade() -> None:
    op.execute(
        """CREATE TABLE IF NOT EXISTS uploads (
        id TEXT PRIMARY KEY,
        tenant TEXT NOT NULL REFERENCES tenants(name) ON DELETE CASCADE,
        speaker TEXT NOT NULL,
        reserved_bytes BIGINT NOT NULL,
        started_at DOUBLE PRECISION NOT NULL,
        expires_at DOUBLE PRECISION NOT NULL)"""
    )
    op.execute("CREATE INDEX IF NOT EXISTS uploads_by_tenant ON uploads (tenant, expires_at)")
    op.add_column("jobs", sa.Column("corpus_bytes", sa.BigInteger(), nullable=True))
