"""An index for the retention query (failed and cancelled jobs by their last update)."""

from alembic import op

revision = "0002"
down_revision = "0001"


def upgrade() -> None:
    op.execute("CREATE INDEX IF NOT EXISTS jobs_by_state ON jobs (state, updated_at)")
