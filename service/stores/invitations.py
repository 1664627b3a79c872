"""Rooms by invitation (table ``room_invitations``): a room with at least one invitation admits
only the speakers and tenant keys invited, and managers' keys; a room without any is open to
every key of its tenant (the policy before invitations, and the default)."""

from __future__ import annotations

import time
import uuid

import sqlalchemy as sa

from proto.keys import check_name
from service.records import AuditNote, ConflictError, InvitationRecord, NotFoundError
from service.stores.audit import insert_note
from service.stores.database import Database
from service.stores.tenants import TenantStore

__all__ = ["InvitationStore", "MAX_INVITATIONS_PER_ROOM"]

MAX_INVITATIONS_PER_ROOM = 1024
_COLUMNS = "id, tenant, room, speaker, key_id, created_by, created_at"


class InvitationStore:
    """Invitations to the rooms of every tenant."""

    def __init__(self, db: Database, tenants: TenantStore) -> None:
        self.db, self.tenants = db, tenants

    def invite(
        self,
        tenant: str,
        room: str,
        *,
        speaker: str | None = None,
        key_id: str | None = None,
        by: str,
        note: AuditNote | None = None,
    ) -> InvitationRecord:
        """Invite ``speaker`` (its own keys then join ``room`` to send) or the tenant key
        ``key_id`` (it then joins to receive): exactly one of them. ``NotFoundError`` for a
        speaker or key the tenant does not have, ``ConflictError`` when already invited."""
        check_name(room, what="room")
        if (speaker is None) == (key_id is None):
            raise ValueError("invite a speaker or a tenant key (by its id), one of them")
        with self.db.tx() as conn:
            self.tenants.require(conn, tenant)
            if speaker is not None:
                found = conn.execute(
                    sa.text("SELECT 1 FROM speakers WHERE tenant = :t AND name = :s"),
                    {"t": tenant, "s": speaker},
                ).first()
                if found is None:
                    raise NotFoundError(f"no speaker {speaker!r}")
            else:
                found = conn.execute(
                    sa.text(
                        "SELECT 1 FROM api_keys WHERE tenant = :t AND id = :k AND speaker IS NULL "
                        "AND revoked_at IS NULL"
                    ),
                    {"t": tenant, "k": key_id},
                ).first()
                if found is None:
                    raise NotFoundError(f"no tenant key {key_id!r} in use")
            rows = conn.execute(
                sa.text("SELECT speaker, key_id FROM room_invitations WHERE tenant = :t AND room = :r"),
                {"t": tenant, "r": room},
            ).all()
            if (speaker, key_id) in {(r[0], r[1]) for r in rows}:
                raise ConflictError(f"{speaker or 'key ' + str(key_id)} is already invited to room {room}")
            if len(rows) >= MAX_INVITATIONS_PER_ROOM:
                raise ConflictError(f"room {room} has {MAX_INVITATIONS_PER_ROOM} invitations")
            record = InvitationRecord(uuid.uuid4().hex, tenant, room, speaker, key_id, by, time.time())
            conn.execute(
                sa.text(f"INSERT INTO room_invitations ({_COLUMNS}) VALUES (:i, :t, :r, :s, :k, :b, :c)"),
                {
                    "i": record.id,
                    "t": tenant,
                    "r": room,
                    "s": speaker,
                    "k": key_id,
                    "b": by,
                    "c": record.created_at,
                },
            )
            insert_note(
                conn, tenant, note, speaker=speaker, detail=f"room {room}: {speaker or 'key ' + str(key_id)}"
            )
        return record

    def revoke(
        self, tenant: str, room: str, invitation_id: str, *, note: AuditNote | None = None
    ) -> InvitationRecord:
        """Withdraw an invitation; ``NotFoundError`` when the room has no such invitation."""
        with self.db.tx() as conn:
            row = conn.execute(
                sa.text(
                    f"SELECT {_COLUMNS} FROM room_invitations WHERE tenant = :t AND room = :r AND id = :i"
                ),
                {"t": tenant, "r": room, "i": invitation_id},
            ).first()
            if row is None:
                raise NotFoundError(f"no invitation {invitation_id!r} to room {room}")
            conn.execute(sa.text("DELETE FROM room_invitations WHERE id = :i"), {"i": invitation_id})
            record = InvitationRecord(*row)
            who = record.speaker or f"key {record.key_id}"
            insert_note(conn, tenant, note, speaker=record.speaker, detail=f"room {room}: {who}")
        return record

    def of_room(self, tenant: str, room: str) -> list[InvitationRecord]:
        """The room's invitations, oldest first (none: the room is open to the tenant)."""
        with self.db.tx() as conn:
            rows = conn.execute(
                sa.text(
                    f"SELECT {_COLUMNS} FROM room_invitations WHERE tenant = :t AND room = :r "
                    "ORDER BY created_at, id"
                ),
                {"t": tenant, "r": room},
            ).all()
        return [InvitationRecord(*r) for r in rows]

    def admits(
        self, tenant: str, room: str, *, speaker: str | None, key_id: str | None, manager: bool
    ) -> bool:
        """Whether a caller may join ``room``: a speaker's key (``speaker``) when its speaker is
        invited, a tenant key when it is invited (``key_id``) or a manager's; anyone of the
        tenant when the room has no invitation."""
        invitations = self.of_room(tenant, room)
        if not invitations:
            return True
        if speaker is not None:
            return any(i.speaker == speaker for i in invitations)
        return manager or any(i.key_id == key_id for i in invitations)
