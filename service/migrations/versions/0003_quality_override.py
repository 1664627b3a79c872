"""A build job may override the quality gate's refusal of an earlier job: who asked and why."""

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"


def upgrade() -> None:
    op.add_column("jobs", sa.Column("override_reason", sa.Text(), nullable=True))
    op.add_column("jobs", sa.Column("overrides_job", sa.Text(), nullable=True))
