"""Baseline: the schema the store created before migrations existed (tenants, API keys,
speakers, jobs, models)."""

from alembic import op

revision = "0001"
down_revision = None

STATEMENTS = [
    """CREATE TABLE IF NOT EXISTS tenants (
        name TEXT PRIMARY KEY,
        created_at DOUBLE PRECISION NOT NULL)""",
    """CREATE TABLE IF NOT EXISTS api_keys (
        id TEXT PRIMARY KEY,
        tenant TEXT NOT NULL REFERENCES tenants(name) ON DELETE CASCADE,
        key_hash TEXT NOT NULL UNIQUE,
        created_at DOUBLE PRECISION NOT NULL,
        revoked_at DOUBLE PRECISION)""",
    """CREATE TABLE IF NOT EXISTS speakers (
        tenant TEXT NOT NULL REFERENCES tenants(name) ON DELETE CASCADE,
        name TEXT NOT NULL,
        created_at DOUBLE PRECISION NOT NULL,
        current_version TEXT,
        PRIMARY KEY (tenant, name))""",
    """CREATE TABLE IF NOT EXISTS jobs (
        id TEXT PRIMARY KEY,
        tenant TEXT NOT NULL,
        speaker TEXT NOT NULL,
        state TEXT NOT NULL,
        stage TEXT NOT NULL,
        percent DOUBLE PRECISION NOT NULL,
        log TEXT NOT NULL,
        error TEXT,
        report TEXT,
        corpus_sha256 TEXT NOT NULL,
        version_id TEXT,
        created_at DOUBLE PRECISION NOT NULL,
        updated_at DOUBLE PRECISION NOT NULL,
        FOREIGN KEY (tenant, speaker) REFERENCES speakers(tenant, name) ON DELETE CASCADE)""",
    """CREATE TABLE IF NOT EXISTS models (
        tenant TEXT NOT NULL,
        speaker TEXT NOT NULL,
        version_id TEXT NOT NULL,
        blob_sha256 TEXT NOT NULL,
        size_bytes BIGINT NOT NULL,
        report TEXT NOT NULL,
        job_id TEXT,
        created_at DOUBLE PRECISION NOT NULL,
        PRIMARY KEY (tenant, speaker, version_id),
        FOREIGN KEY (tenant, speaker) REFERENCES speakers(tenant, name) ON DELETE CASCADE)""",
    "CREATE INDEX IF NOT EXISTS jobs_by_speaker ON jobs (tenant, speaker)",
]


def upgrade() -> None:
    for statement in STATEMENTS:
        op.execute(statement)
