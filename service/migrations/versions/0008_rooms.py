"""Meeting rooms in the database (``service/stores/rooms.py``): shared by every service
instance on one PostgreSQL, kept over a restart on SQLite."""

import sqlalchemy as sa
from alembic import op

revision = "0008"
down_revision = "0007"


def upgrade() -> None:
    op.create_table(
        "rooms",
        sa.Column("tenant", sa.Text(), nullable=False),
        sa.Column("room", sa.Text(), nullable=False),
        # The room as JSON; its sender keys sealed with the room-key secret (AES-GCM).
        sa.Column("state", sa.Text(), nullable=False),
        sa.Column("oldest_seen", sa.Float(), nullable=True),
        sa.Column("settle_at", sa.Float(), nullable=True),
        sa.PrimaryKeyConstraint("tenant", "room"),
    )
    op.create_index("rooms_by_oldest_seen", "rooms", ["oldest_seen"])
    op.create_table(
        "room_leave_tokens",
        sa.Column("caller", sa.Text(), primary_key=True),
        sa.Column("tokens", sa.Float(), nullable=False),
        sa.Column("counted_at", sa.Float(), nullable=False),
    )
    op.create_table(
        "room_secret_check",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("sealed", sa.Text(), nullable=False),
    )
