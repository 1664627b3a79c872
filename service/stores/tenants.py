"""Tenants and their API keys (hashes only)."""

from __future__ import annotations

import secrets
import time
import uuid
from typing import Any

import sqlalchemy as sa
from sqlalchemy.engine import Connection

from proto.keys import check_name
from service.records import (
    AuditNote,
    ConflictError,
    KeyOwner,
    KeyRecord,
    NotFoundError,
    TenantRecord,
    hash_key,
)
from service.stores.audit import insert_note
from service.stores.database import Database


class TenantStore:
    """Tenants and their API keys (hashes only)."""

    def __init__(self, db: Database) -> None:
        self.db = db

    def create(self, name: str) -> TenantRecord:
        check_name(name, what="tenant")
        if name.startswith("_"):
            raise ValueError(f"tenant {name!r}: names starting with '_' are reserved")
        now = time.time()
        with self.db.tx() as conn:
            if conn.execute(sa.text("SELECT 1 FROM tenants WHERE name = :n"), {"n": name}).first():
                raise ConflictError(f"tenant {name!r} already exists")
            conn.execute(
                sa.text("INSERT INTO tenants (name, created_at) VALUES (:n, :t)"), {"n": name, "t": now}
            )
        return TenantRecord(name, now)

    def all(self) -> list[TenantRecord]:
        with self.db.tx() as conn:
            rows = conn.execute(sa.text("SELECT name, created_at FROM tenants ORDER BY name")).all()
        return [TenantRecord(r[0], float(r[1])) for r in rows]

    def require(self, conn: Connection, tenant: str) -> None:
        if not conn.execute(sa.text("SELECT 1 FROM tenants WHERE name = :n"), {"n": tenant}).first():
            raise NotFoundError(f"no tenant {tenant!r}")

    def issue_key(
        self,
        tenant: str,
        *,
        speaker: str | None = None,
        role: str | None = None,
        note: AuditNote | None = None,
    ) -> tuple[KeyRecord, str]:
        """A new API key for ``tenant`` (with ``speaker``: that speaker's own key, which may only
        send as it; with ``role="member"``: a tenant key that changes only the speakers it
        creates): its record and the secret (shown once, never stored)."""
        if role not in (None, "member"):
            raise ValueError(f"key role {role!r}: a tenant key is a manager's (no role) or 'member'")
        secret = "fck_" + secrets.token_urlsafe(32)
        record = KeyRecord(
            id=uuid.uuid4().hex[:16],
            tenant=tenant,
            created_at=time.time(),
            revoked_at=None,
            speaker=speaker,
            role=role,
        )
        with self.db.tx() as conn:
            self.require(conn, tenant)
            if (
                speaker is not None
                and not conn.execute(
                    sa.text("SELECT 1 FROM speakers WHERE tenant = :t AND name = :s"),
                    {"t": tenant, "s": speaker},
                ).first()
            ):
                raise NotFoundError(f"no speaker {speaker!r}")
            conn.execute(
                sa.text(
                    "INSERT INTO api_keys (id, tenant, key_hash, created_at, speaker, role) "
                    "VALUES (:i, :t, :h, :c, :s, :r)"
                ),
                {
                    "i": record.id,
                    "t": tenant,
                    "h": hash_key(secret),
                    "c": record.created_at,
                    "s": speaker,
                    "r": role,
                },
            )
            insert_note(conn, tenant, note, speaker=speaker, detail=record.id)
        return record, secret

    def keys(self, tenant: str, *, speaker: str | None = None) -> list[KeyRecord]:
        """The tenant's keys: its tenant keys, or with ``speaker`` that speaker's keys."""
        with self.db.tx() as conn:
            self.require(conn, tenant)
            which = "speaker IS NULL" if speaker is None else "speaker = :s"
            rows = conn.execute(
                sa.text(
                    "SELECT id, tenant, created_at, revoked_at, speaker, role FROM api_keys "
                    f"WHERE tenant = :t AND {which} ORDER BY created_at"
                ),
                {"t": tenant, "s": speaker},
            ).all()
        return [_key(r) for r in rows]

    def revoke_key(
        self, tenant: str, key_id: str, *, speaker: str | None = None, note: AuditNote | None = None
    ) -> KeyRecord:
        """Revoke a tenant key (or, with ``speaker``, one of that speaker's keys)."""
        which = "speaker IS NULL" if speaker is None else "speaker = :s"
        with self.db.tx() as conn:
            row = conn.execute(
                sa.text(
                    "SELECT id, tenant, created_at, revoked_at, speaker, role FROM api_keys "
                    f"WHERE id = :i AND tenant = :t AND {which}"
                ),
                {"i": key_id, "t": tenant, "s": speaker},
            ).first()
            if row is None:
                owner = f"speaker {speaker!r}" if speaker is not None else f"tenant {tenant!r}"
                raise NotFoundError(f"{owner} has no key {key_id!r}")
            revoked = float(row[3]) if row[3] is not None else time.time()
            conn.execute(
                sa.text("UPDATE api_keys SET revoked_at = :r WHERE id = :i"), {"r": revoked, "i": key_id}
            )
            insert_note(conn, tenant, note, speaker=speaker, detail=key_id)
        return KeyRecord(row[0], row[1], float(row[2]), revoked, row[4], row[5])

    def owner_of(self, secret: str) -> KeyOwner | None:
        """Whose a valid, unrevoked key is; ``None`` otherwise."""
        with self.db.tx() as conn:
            row = conn.execute(
                sa.text(
                    "SELECT tenant, id, speaker, role FROM api_keys "
                    "WHERE key_hash = :h AND revoked_at IS NULL"
                ),
                {"h": hash_key(secret)},
            ).first()
        return None if row is None else KeyOwner(str(row[0]), str(row[1]), row[2], row[3])


def _key(row: Any) -> KeyRecord:
    return KeyRecord(row[0], row[1], float(row[2]), None if row[3] is None else float(row[3]), row[4], row[5])
