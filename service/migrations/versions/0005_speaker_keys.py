"""An API key may be a speaker's own (``api_keys.speaker``): the credential of that speaker's
encoder devices, which may send as that speaker and do nothing else."""

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"


def upgrade() -> None:
    op.add_column("api_keys", sa.Column("speaker", sa.Text(), nullable=True))
