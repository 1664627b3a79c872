"""Tenants and their API keys (hashes only)."""

from __future__ import annotations

import secrets
import time
import uuid

import sqlalchemy as sa
from sqlalchemy.engine import Connection

from proto.keys import check_name
from service.records import (
    ConflictError,
    KeyRecord,
    NotFoundError,
    TenantRecord,
    hash_key,
)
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

    def issue_key(self, tenant: str) -> tuple[KeyRecord, str]:
        """A new API key for ``tenant``: its record and the secret (shown once, never stored)."""
        secret = "fck_" + secrets.token_urlsafe(32)
        record = KeyRecord(id=uuid.uuid4().hex[:16], tenant=tenant, created_at=time.time(), revoked_at=None)
        with self.db.tx() as conn:
            self.require(conn, tenant)
            conn.execute(
                sa.text("INSERT INTO api_keys (id, tenant, key_hash, created_at) VALUES (:i, :t, :h, :c)"),
                {"i": record.id, "t": tenant, "h": hash_key(secret), "c": record.created_at},
            )
        return record, secret

    def keys(self, tenant: str) -> list[KeyRecord]:
        with self.db.tx() as conn:
            self.require(conn, tenant)
            rows = conn.execute(
                sa.text(
                    "SELECT id, tenant, created_at, revoked_at FROM api_keys "
                    "WHERE tenant = :t ORDER BY created_at"
                ),
                {"t": tenant},
            ).all()
        return [KeyRecord(r[0], r[1], float(r[2]), None if r[3] is None else float(r[3])) for r in rows]

    def revoke_key(self, tenant: str, key_id: str) -> KeyRecord:
        with self.db.tx() as conn:
            row = conn.execute(
                sa.text(
                    "SELECT id, tenant, created_at, revoked_at FROM api_keys WHERE id = :i AND tenant = :t"
                ),
                {"i": key_id, "t": tenant},
            ).first()
            if row is None:
                raise NotFoundError(f"tenant {tenant!r} has no key {key_id!r}")
            revoked = float(row[3]) if row[3] is not None else time.time()
            conn.execute(
                sa.text("UPDATE api_keys SET revoked_at = :r WHERE id = :i"), {"r": revoked, "i": key_id}
            )
        return KeyRecord(row[0], row[1], float(row[2]), revoked)

    def for_key(self, secret: str) -> str | None:
        """The tenant of a valid, unrevoked key; ``None`` otherwise."""
        digest = hash_key(secret)
        with self.db.tx() as conn:
            row = conn.execute(
                sa.text("SELECT tenant, key_hash FROM api_keys WHERE key_hash = :h AND revoked_at IS NULL"),
                {"h": digest},
            ).first()
        if row is None:
            return None
        return str(row[0])
