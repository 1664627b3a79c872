"""The audit log: who changed a tenant's speakers (enrolled one, made a version current, erased
one, issued or revoked its keys). Kept with the tenant (deleted with it). When a speaker is
erased its entries stay, under an opaque tag instead of its name and without their details (job
and version ids), so that nothing of the speaker remains on disk
(:func:`service.records.erased_tag`)."""

from __future__ import annotations

import time
import uuid

import sqlalchemy as sa
from sqlalchemy.engine import Connection

from service.records import AuditEntry, AuditNote
from service.stores.database import Database

__all__ = ["AuditStore", "insert_entry", "insert_note"]

#: The longest ``detail`` kept (a reason given for an override included).
MAX_DETAIL_CHARS = 500


def insert_entry(
    conn: Connection, tenant: str, *, actor: str, action: str, speaker: str | None, detail: str = ""
) -> None:
    """Add an entry within the caller's transaction (so that a change and its entry are kept, or
    lost, together)."""
    conn.execute(
        sa.text(
            "INSERT INTO audit_log (id, tenant, at, actor, action, speaker, detail) "
            "VALUES (:i, :t, :at, :a, :x, :s, :d)"
        ),
        {
            "i": uuid.uuid4().hex,
            "t": tenant,
            "at": time.time(),
            "a": actor,
            "x": action,
            "s": speaker,
            "d": detail[:MAX_DETAIL_CHARS],
        },
    )


def insert_note(
    conn: Connection, tenant: str, note: AuditNote | None, *, speaker: str | None, detail: str | None = None
) -> None:
    """:func:`insert_entry` of ``note`` (nothing for ``None``); ``detail``, the change's own
    (a job, version or key id), in place of the note's."""
    if note is not None:
        text = note.detail if detail is None else detail
        insert_entry(conn, tenant, actor=note.actor, action=note.action, speaker=speaker, detail=text)


class AuditStore:
    """The audit log of every tenant (table ``audit_log``)."""

    def __init__(self, db: Database) -> None:
        self.db = db

    def entries(self, tenant: str, *, limit: int = 100) -> list[AuditEntry]:
        """The tenant's latest ``limit`` entries, newest first."""
        with self.db.tx() as conn:
            rows = conn.execute(
                sa.text(
                    "SELECT at, actor, action, speaker, detail FROM audit_log WHERE tenant = :t "
                    "ORDER BY at DESC, id LIMIT :n"
                ),
                {"t": tenant, "n": limit},
            ).all()
        return [AuditEntry(float(r[0]), r[1], r[2], r[3], r[4]) for r in rows]
