"""Model versions: their rows and artifact blobs, the current version."""

from __future__ import annotations

import json
import time
from typing import Any

import sqlalchemy as sa

from service.records import (
    AuditNote,
    ModelRecord,
    NotFoundError,
    SpeakerRecord,
    _model,
)
from service.stores.audit import insert_note
from service.stores.database import BACKGROUND_LOCK_WAIT_S, Database
from service.stores.speakers import SpeakerStore


class ModelStore:
    """Model versions: their rows and artifact blobs, the current version."""

    def __init__(self, db: Database, speakers: SpeakerStore) -> None:
        self.db, self.speakers = db, speakers

    def add(
        self,
        tenant: str,
        speaker: str,
        *,
        artifact: bytes,
        version_id: str,
        report: dict[str, Any],
        job_id: str | None,
    ) -> ModelRecord:
        """Store an artifact (blob first, durably) and its row; the speaker's first model becomes
        current. ``NotFoundError`` (and nothing left behind) if the speaker is gone meanwhile."""
        with self.db.blob_lock:
            digest = self.db.blobs.put_bytes(artifact)
            now = time.time()
            try:
                with self.db.tx(wait_s=BACKGROUND_LOCK_WAIT_S) as conn:
                    speaker_row = self.speakers.row(conn, tenant, speaker)
                    exists = conn.execute(
                        sa.text(
                            "SELECT 1 FROM models WHERE tenant = :t AND speaker = :s AND version_id = :v"
                        ),
                        {"t": tenant, "s": speaker, "v": version_id},
                    ).first()
                    if not exists:
                        conn.execute(
                            sa.text(
                                "INSERT INTO models (tenant, speaker, version_id, blob_sha256, size_bytes, "
                                "report, job_id, created_at) VALUES (:t, :s, :v, :b, :z, :r, :j, :c)"
                            ),
                            {
                                "t": tenant,
                                "s": speaker,
                                "v": version_id,
                                "b": digest,
                                "z": len(artifact),
                                "r": json.dumps(report),
                                "j": job_id,
                                "c": now,
                            },
                        )
                    if speaker_row.current_version is None:
                        conn.execute(
                            sa.text(
                                "UPDATE speakers SET current_version = :v WHERE tenant = :t AND name = :s"
                            ),
                            {"v": version_id, "t": tenant, "s": speaker},
                        )
            except BaseException:
                if not self.db.referenced(digest):
                    self.db.blobs.delete(digest)
                raise
        return self.get(tenant, speaker, version_id)

    def all(self, tenant: str, speaker: str) -> list[ModelRecord]:
        with self.db.tx() as conn:
            self.speakers.row(conn, tenant, speaker)
            rows = conn.execute(
                sa.text("SELECT * FROM models WHERE tenant = :t AND speaker = :s ORDER BY created_at"),
                {"t": tenant, "s": speaker},
            ).all()
        return [_model(r) for r in rows]

    def get(self, tenant: str, speaker: str, version: str) -> ModelRecord:
        """A version, or the current one with ``version="current"``."""
        with self.db.tx() as conn:
            record = self.speakers.row(conn, tenant, speaker)
            if version == "current":
                if record.current_version is None:
                    raise NotFoundError(f"speaker {speaker!r} has no model yet")
                version = record.current_version
            row = conn.execute(
                sa.text("SELECT * FROM models WHERE tenant = :t AND speaker = :s AND version_id = :v"),
                {"t": tenant, "s": speaker, "v": version},
            ).first()
        if row is None:
            raise NotFoundError(f"speaker {speaker!r} has no model version {version!r}")
        return _model(row)

    def read(self, tenant: str, speaker: str, version: str) -> tuple[ModelRecord, bytes]:
        record = self.get(tenant, speaker, version)
        return record, self.db.blobs.read(record.blob_sha256)

    def set_current(
        self, tenant: str, speaker: str, version: str, *, note: AuditNote | None = None
    ) -> SpeakerRecord:
        """Make ``version`` current; ``note``'s audit entry (detail: the version id) with it."""
        record = self.get(tenant, speaker, version)
        with self.db.tx() as conn:
            conn.execute(
                sa.text("UPDATE speakers SET current_version = :v WHERE tenant = :t AND name = :s"),
                {"v": record.version_id, "t": tenant, "s": speaker},
            )
            insert_note(conn, tenant, note, speaker=speaker, detail=record.version_id)
        return self.speakers.get(tenant, speaker)
