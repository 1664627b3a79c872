"""${message}"""

revision = ${repr(up_revision)}
down_revision = ${repr(down_revision)}

from alembic import op  # noqa: E402


def upgrade() -> None:
    ${upgrades if upgrades else "pass"}
