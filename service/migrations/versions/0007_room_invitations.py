"""Rooms by invitation: a room with invitations admits only the speakers and tenant keys invited
(and managers' keys); a room without any stays open to every key of its tenant."""

from alembic import op

revision = "0007"
down_revision = "0006"


def upgrade() -> None:
    op.execute(
        """CREATE TABLE IF NOT EXISTS room_invitations (
        id TEXT PRIMARY KEY,
        tenant TEXT NOT NULL REFERENCES tenants(name) ON DELETE CASCADE,
        room TEXT NOT NULL,
        speaker TEXT,
        key_id TEXT,
        created_by TEXT NOT NULL,
        created_at DOUBLE PRECISION NOT NULL)"""
    )
    op.execute("CREATE INDEX IF NOT EXISTS room_invitations_by_room ON room_invitations (tenant, room)")


def downgrade() -> None:
    op.execute("DROP TABLE IF EXISTS room_invitations")
