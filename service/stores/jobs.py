"""Build jobs: their rows, log, states, retention."""

from __future__ import annotations

import json
import time
import uuid
from typing import Any

import sqlalchemy as sa

from service.records import (
    ACTIVE_STATES,
    JOB_STATES,
    MAX_LOG_CHARS,
    AuditNote,
    JobRecord,
    NotFoundError,
    _job,
)
from service.stores.audit import insert_note
from service.stores.database import BACKGROUND_LOCK_WAIT_S, Database
from service.stores.speakers import SpeakerStore


class JobStore:
    """Build jobs: their rows, log, states, retention."""

    def __init__(self, db: Database, speakers: SpeakerStore) -> None:
        self.db, self.speakers = db, speakers

    def create(
        self,
        tenant: str,
        speaker: str,
        corpus_sha256: str,
        *,
        corpus_bytes: int | None = None,
        log_line: str | None = None,
        override_reason: str | None = None,
        overrides_job: str | None = None,
        upload_id: str | None = None,
        note: AuditNote | None = None,
    ) -> JobRecord:
        """A ``queued`` job; ``log_line`` is its first log line (written before anyone can
        start the job, so that it is always first). ``override_reason`` (with the refused
        ``overrides_job``): an administrator's override of the quality gate, kept with the job.
        ``upload_id``: the upload's quota reservation (:mod:`service.stores.uploads`), which
        the job's row replaces in the same transaction."""
        now = time.time()
        job_id = uuid.uuid4().hex
        log = "" if log_line is None else f"{time.strftime('%H:%M:%S')} {log_line}\n"
        with self.db.tx() as conn:
            self.speakers.row(conn, tenant, speaker)
            conn.execute(
                sa.text(
                    "INSERT INTO jobs (id, tenant, speaker, state, stage, percent, log, corpus_sha256, "
                    "corpus_bytes, created_at, updated_at, override_reason, overrides_job) VALUES "
                    "(:i, :t, :s, 'queued', 'queued', 0, :log, :c, :size, :now, :now, :why, :over)"
                ),
                {
                    "i": job_id,
                    "t": tenant,
                    "s": speaker,
                    "c": corpus_sha256,
                    "size": corpus_bytes,
                    "now": now,
                    "log": log,
                    "why": override_reason,
                    "over": overrides_job,
                },
            )
            if upload_id is not None:
                conn.execute(sa.text("DELETE FROM uploads WHERE id = :u"), {"u": upload_id})
            if note is not None:  # its audit entry, with the job
                detail = f"job {job_id}" + (f": {note.detail}" if note.detail else "")
                insert_note(conn, tenant, note, speaker=speaker, detail=detail)
        return self.get(tenant, job_id)

    def get(self, tenant: str, job_id: str) -> JobRecord:
        with self.db.tx() as conn:
            row = conn.execute(
                sa.text("SELECT * FROM jobs WHERE id = :i AND tenant = :t"), {"i": job_id, "t": tenant}
            ).first()
        if row is None:
            raise NotFoundError(f"no job {job_id!r}")
        return _job(row)

    def delete(self, job_id: str) -> None:
        """Remove a job row (an upload that could not be queued)."""
        with self.db.tx() as conn:
            conn.execute(sa.text("DELETE FROM jobs WHERE id = :i"), {"i": job_id})

    def expire_finished(self, max_age_s: float) -> int:
        """Retention: remove failed and cancelled jobs last updated more than ``max_age_s`` ago,
        with their corpora when nothing else references them (a corpus that built a model stays
        while the model's job does); returns how many jobs went."""
        cutoff = time.time() - max_age_s
        with self.db.blob_lock:
            with self.db.tx() as conn:
                rows = conn.execute(
                    sa.text(
                        "SELECT id, corpus_sha256 FROM jobs WHERE state IN ('failed', 'cancelled') "
                        "AND updated_at < :c"
                    ),
                    {"c": cutoff},
                ).all()
                conn.execute(
                    sa.text("DELETE FROM jobs WHERE state IN ('failed', 'cancelled') AND updated_at < :c"),
                    {"c": cutoff},
                )
            for digest in {r[1] for r in rows}:
                if not self.db.referenced(digest):
                    self.db.blobs.delete(digest)
        return len(rows)

    def by_id(self, job_id: str) -> JobRecord | None:
        with self.db.tx() as conn:
            row = conn.execute(sa.text("SELECT * FROM jobs WHERE id = :i"), {"i": job_id}).first()
        return None if row is None else _job(row)

    def all(self, tenant: str, speaker: str) -> list[JobRecord]:
        with self.db.tx() as conn:
            self.speakers.row(conn, tenant, speaker)
            rows = conn.execute(
                sa.text("SELECT * FROM jobs WHERE tenant = :t AND speaker = :s ORDER BY created_at"),
                {"t": tenant, "s": speaker},
            ).all()
        return [_job(r) for r in rows]

    def update(
        self,
        job_id: str,
        *,
        state: str | None = None,
        stage: str | None = None,
        percent: float | None = None,
        log_line: str | None = None,
        error: str | None = None,
        report: dict[str, Any] | None = None,
        version_id: str | None = None,
        only_if_active: bool = True,
    ) -> bool:
        """Update a job; returns False when it no longer exists (its speaker was deleted) or, with
        ``only_if_active``, has already finished (e.g. cancelled meanwhile)."""
        if state is not None and state not in JOB_STATES:
            raise ValueError(f"unknown job state {state!r}")
        lock_row = "" if self.db.is_sqlite else " FOR UPDATE"
        with self.db.job_lock, self.db.tx(wait_s=BACKGROUND_LOCK_WAIT_S) as conn:
            row = conn.execute(
                sa.text(f"SELECT state, log FROM jobs WHERE id = :i{lock_row}"), {"i": job_id}
            ).first()
            if row is None or (only_if_active and row[0] not in ACTIVE_STATES):
                return False
            log = row[1]
            if log_line is not None:
                log = (log + f"{time.strftime('%H:%M:%S')} {log_line}\n")[-MAX_LOG_CHARS:]
            conn.execute(
                sa.text(
                    "UPDATE jobs SET state = COALESCE(:state, state), stage = COALESCE(:stage, stage), "
                    "percent = COALESCE(:percent, percent), log = :log, error = COALESCE(:error, error), "
                    "report = COALESCE(:report, report), version_id = COALESCE(:version, version_id), "
                    "updated_at = :now WHERE id = :i"
                ),
                {
                    "state": state,
                    "stage": stage,
                    "percent": percent,
                    "log": log,
                    "error": error,
                    "report": None if report is None else json.dumps(report),
                    "version": version_id,
                    "now": time.time(),
                    "i": job_id,
                },
            )
        return True

    def fail_interrupted(self) -> list[str]:
        """At start-up: jobs left queued or running by a crash are marked failed (never left
        running for ever); returns their ids."""
        with self.db.tx() as conn:
            rows = conn.execute(sa.text("SELECT id FROM jobs WHERE state IN ('queued', 'running')")).all()
        ids = [r[0] for r in rows]
        for job_id in ids:
            self.update(
                job_id,
                state="failed",
                error="interrupted by a service restart; upload the corpus again",
                log_line="marked failed at start-up: the service stopped while this job was active",
            )
        return ids
