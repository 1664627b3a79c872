"""Speakers, and their erasure (rows, corpora, artifacts)."""

from __future__ import annotations

import logging
import shutil
import time

import sqlalchemy as sa
from sqlalchemy.engine import Connection

from proto.keys import check_name
from service.records import (
    AuditNote,
    ConflictError,
    NotFoundError,
    SpeakerRecord,
    erased_tag,
)
from service.stores.audit import insert_entry, insert_note
from service.stores.database import Database
from service.stores.tenants import TenantStore

log = logging.getLogger("facecodec.service.store")


class SpeakerStore:
    """Speakers, and their erasure (rows, corpora, artifacts)."""

    def __init__(self, db: Database, tenants: TenantStore) -> None:
        self.db, self.tenants = db, tenants

    def create(
        self, tenant: str, name: str, *, owner_key: str | None = None, note: AuditNote | None = None
    ) -> SpeakerRecord:
        check_name(name, what="speaker")
        now = time.time()
        with self.db.tx() as conn:
            self.tenants.require(conn, tenant)
            exists = conn.execute(
                sa.text("SELECT 1 FROM speakers WHERE tenant = :t AND name = :n"), {"t": tenant, "n": name}
            ).first()
            if exists:
                raise ConflictError(f"speaker {name!r} already exists")
            conn.execute(
                sa.text("INSERT INTO speakers (tenant, name, created_at, owner_key) VALUES (:t, :n, :c, :o)"),
                {"t": tenant, "n": name, "c": now, "o": owner_key},
            )
            insert_note(conn, tenant, note, speaker=name)
        return SpeakerRecord(tenant, name, now, None, owner_key)

    def all(self, tenant: str) -> list[SpeakerRecord]:
        with self.db.tx() as conn:
            rows = conn.execute(
                sa.text(
                    "SELECT tenant, name, created_at, current_version, owner_key FROM speakers "
                    "WHERE tenant = :t ORDER BY name"
                ),
                {"t": tenant},
            ).all()
        return [SpeakerRecord(r[0], r[1], float(r[2]), r[3], r[4]) for r in rows]

    def get(self, tenant: str, name: str) -> SpeakerRecord:
        with self.db.tx() as conn:
            return self.row(conn, tenant, name)

    def row(self, conn: Connection, tenant: str, name: str) -> SpeakerRecord:
        row = conn.execute(
            sa.text(
                "SELECT tenant, name, created_at, current_version, owner_key FROM speakers "
                "WHERE tenant = :t AND name = :n"
            ),
            {"t": tenant, "n": name},
        ).first()
        if row is None:
            raise NotFoundError(
                f'no speaker {name!r}: create it first (POST /v1/speakers {{"name": "{name}"}})'
            )
        return SpeakerRecord(row[0], row[1], float(row[2]), row[3], row[4])

    def delete(self, tenant: str, name: str, *, actor: str | None = None) -> None:
        """Erase a speaker: rows (overwritten on disk by ``secure_delete``), corpora and artifacts
        no other speaker references, and any job working directory; with ``actor`` (a key id),
        the erasure's audit entry in the same transaction. Active jobs must have been
        cancelled first (the caller's job runner does that). Works on a full disk (the space
        reserve is released for it and made again when there is room)."""
        self.db.with_space(lambda: self._delete(tenant, name, actor))
        if self.db.is_sqlite:
            try:
                with self.db.engine.connect() as conn:
                    # Give freed pages back to the file system (secure_delete zeroed them already).
                    conn.execute(sa.text("VACUUM"))
            except sa.exc.OperationalError as exc:  # VACUUM needs room for a copy: later, then
                log.warning("VACUUM after deleting %s/%s: %s", tenant, name, exc)
        self.db.make_space_reserve()

    def _delete(self, tenant: str, name: str, actor: str | None) -> None:
        with self.db.blob_lock:
            with self.db.tx() as conn:
                self.row(conn, tenant, name)
                params = {"t": tenant, "n": name}
                jobs = conn.execute(
                    sa.text("SELECT id, corpus_sha256 FROM jobs WHERE tenant = :t AND speaker = :n"), params
                ).all()
                models = conn.execute(
                    sa.text("SELECT blob_sha256 FROM models WHERE tenant = :t AND speaker = :n"), params
                ).all()
                conn.execute(sa.text("DELETE FROM api_keys WHERE tenant = :t AND speaker = :n"), params)
                conn.execute(
                    sa.text("DELETE FROM room_invitations WHERE tenant = :t AND speaker = :n"), params
                )
                conn.execute(
                    # What was done stays, not whose it was: no name, job or version of it.
                    sa.text(
                        "UPDATE audit_log SET speaker = :tag, detail = '' WHERE tenant = :t AND speaker = :n"
                    ),
                    {**params, "tag": erased_tag(tenant, name)},
                )
                if actor is not None:
                    insert_entry(
                        conn, tenant, actor=actor, action="speaker erased", speaker=erased_tag(tenant, name)
                    )
                conn.execute(sa.text("DELETE FROM models WHERE tenant = :t AND speaker = :n"), params)
                conn.execute(sa.text("DELETE FROM jobs WHERE tenant = :t AND speaker = :n"), params)
                conn.execute(sa.text("DELETE FROM speakers WHERE tenant = :t AND name = :n"), params)
            for job_id, _ in jobs:
                shutil.rmtree(self.db.work_dir / job_id, ignore_errors=True)
            for digest in {j[1] for j in jobs} | {m[0] for m in models}:
                if not self.db.referenced(digest):
                    self.db.blobs.delete(digest)
