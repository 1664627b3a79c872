"""The service's persistent state: SQL metadata plus a content-addressed blob directory.

One data directory holds everything by default::

    <data>/facecodec.sqlite3     tenants, API key hashes, speakers, jobs, model versions
    <data>/blobs/aa/bb/<sha256>  corpora (uploaded archives) and model artifacts
    <data>/work/<job>/           a job's unpacked corpus while it builds (removed afterwards)

``database_url`` may point at PostgreSQL instead (``postgresql+psycopg://...``, with the
``postgres`` extra installed); the SQL below is written for both. SQLite runs with
``secure_delete`` (deleted rows are overwritten with zeros, so a deleted speaker's data does not
linger in the database file), ``foreign_keys`` and ``synchronous=FULL``.

Consistency rules: a model row is inserted only after its artifact blob is durably stored; a
blob is deleted only after the rows that referenced it are gone and no other row references it;
a crash between the two leaves at worst an unreferenced blob, which :meth:`Store.collect_garbage`
removes at start-up. A speaker never points at a missing file.
"""

from __future__ import annotations

import errno
import hashlib
import json
import logging
import os
import secrets
import shutil
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import sqlalchemy as sa
from sqlalchemy.engine import Connection, Engine

from proto.keys import check_name
from service.migrations import migrate_to_head
from service.storage.blobs import BlobStore

__all__ = [
    "ConflictError",
    "JobRecord",
    "KeyRecord",
    "ModelRecord",
    "NotFoundError",
    "SpeakerRecord",
    "Store",
    "TenantRecord",
    "hash_key",
]

ACTIVE_STATES = ("queued", "running")
JOB_STATES = ("queued", "running", "succeeded", "failed", "cancelled")
MAX_LOG_CHARS = 20_000


class NotFoundError(LookupError):
    """No such tenant, speaker, job, model or key (for this tenant)."""


class ConflictError(ValueError):
    """The thing already exists, or the request conflicts with its state."""


def hash_key(secret: str) -> str:
    """How API keys are stored: sha256 hex of the secret (keys are 256-bit random, so a plain
    hash is enough; the secret itself is never stored)."""
    return hashlib.sha256(secret.encode("utf-8")).hexdigest()


log = logging.getLogger("facecodec.service.store")

#: Disk space kept in reserve for deletions on a full disk (see :meth:`Store.make_space_reserve`).
RESERVE_BYTES = 4 << 20
RESERVE_NAME = ".space-reserve"
T = TypeVar("T")


def _disk_full(exc: BaseException) -> bool:
    if isinstance(exc, OSError):
        return exc.errno in (errno.ENOSPC, errno.EDQUOT)
    return "disk is full" in str(exc) or "No space left" in str(exc)


@dataclass(frozen=True, slots=True)
class TenantRecord:
    name: str
    created_at: float


@dataclass(frozen=True, slots=True)
class KeyRecord:
    id: str
    tenant: str
    created_at: float
    revoked_at: float | None


@dataclass(frozen=True, slots=True)
class SpeakerRecord:
    tenant: str
    name: str
    created_at: float
    current_version: str | None


@dataclass(frozen=True, slots=True)
class JobRecord:
    id: str
    tenant: str
    speaker: str
    state: str
    stage: str
    percent: float
    log: str
    error: str | None
    report: dict[str, Any] | None
    corpus_sha256: str
    version_id: str | None
    created_at: float
    updated_at: float

    @property
    def finished(self) -> bool:
        return self.state not in ACTIVE_STATES


@dataclass(frozen=True, slots=True)
class ModelRecord:
    tenant: str
    speaker: str
    version_id: str
    blob_sha256: str
    size_bytes: int
    report: dict[str, Any]
    job_id: str | None
    created_at: float


def _job(row: Any) -> JobRecord:
    m = row._mapping
    return JobRecord(
        id=m["id"],
        tenant=m["tenant"],
        speaker=m["speaker"],
        state=m["state"],
        stage=m["stage"],
        percent=float(m["percent"]),
        log=m["log"],
        error=m["error"],
        report=json.loads(m["report"]) if m["report"] else None,
        corpus_sha256=m["corpus_sha256"],
        version_id=m["version_id"],
        created_at=float(m["created_at"]),
        updated_at=float(m["updated_at"]),
    )


def _model(row: Any) -> ModelRecord:
    m = row._mapping
    return ModelRecord(
        tenant=m["tenant"],
        speaker=m["speaker"],
        version_id=m["version_id"],
        blob_sha256=m["blob_sha256"],
        size_bytes=int(m["size_bytes"]),
        report=json.loads(m["report"]),
        job_id=m["job_id"],
        created_at=float(m["created_at"]),
    )


class Store:
    """Metadata and blobs of the service under ``data_dir``.

    Parameters
    ----------
    data_dir
        Created if missing.
    database_url
        SQLAlchemy URL; default SQLite at ``<data_dir>/facecodec.sqlite3``.
    """

    def __init__(self, data_dir: str | Path, *, database_url: str | None = None) -> None:
        self.data_dir = Path(data_dir)
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.database_path = self.data_dir / "facecodec.sqlite3"
        url = database_url or f"sqlite:///{self.database_path}"
        self.is_sqlite = url.startswith("sqlite")
        if database_url is None:
            # Owner-only from the start (SQLite gives its journal the database file's mode).
            os.close(os.open(self.database_path, os.O_CREAT | os.O_RDWR, 0o600))
            os.chmod(self.database_path, 0o600)
        self.engine: Engine = sa.create_engine(
            url,
            connect_args={"check_same_thread": False, "timeout": 30} if self.is_sqlite else {},
        )
        if self.is_sqlite:

            @sa.event.listens_for(self.engine, "connect")
            def _pragmas(dbapi_connection: Any, _record: Any) -> None:
                cursor = dbapi_connection.cursor()
                cursor.execute("PRAGMA secure_delete=ON")
                cursor.execute("PRAGMA foreign_keys=ON")
                cursor.execute("PRAGMA synchronous=FULL")
                cursor.execute("PRAGMA journal_mode=DELETE")
                cursor.close()

        self.blobs = BlobStore(self.data_dir / "blobs")
        self.work_dir = self.data_dir / "work"
        self.work_dir.mkdir(exist_ok=True)
        # Serialises the reference-counting of blobs (add/delete) within this process.
        self._blob_lock = threading.Lock()
        # Serialises a job's read-modify-write of its log within this process (two threads
        # appending at once lost a line); across processes PostgreSQL locks the row.
        self._job_lock = threading.Lock()
        # The schema: Alembic migrations applied at start (service/migrations/).
        self.schema_version = migrate_to_head(self.engine)
        self.make_space_reserve()

    def close(self) -> None:
        self.engine.dispose()

    @contextmanager
    def _tx(self) -> Iterator[Connection]:
        with self.engine.begin() as conn:
            yield conn

    # -- tenants and keys --------------------------------------------------------------------
    def create_tenant(self, name: str) -> TenantRecord:
        check_name(name, what="tenant")
        if name.startswith("_"):
            raise ValueError(f"tenant {name!r}: names starting with '_' are reserved")
        now = time.time()
        with self._tx() as conn:
            if conn.execute(sa.text("SELECT 1 FROM tenants WHERE name = :n"), {"n": name}).first():
                raise ConflictError(f"tenant {name!r} already exists")
            conn.execute(
                sa.text("INSERT INTO tenants (name, created_at) VALUES (:n, :t)"), {"n": name, "t": now}
            )
        return TenantRecord(name, now)

    def list_tenants(self) -> list[TenantRecord]:
        with self._tx() as conn:
            rows = conn.execute(sa.text("SELECT name, created_at FROM tenants ORDER BY name")).all()
        return [TenantRecord(r[0], float(r[1])) for r in rows]

    def _require_tenant(self, conn: Connection, tenant: str) -> None:
        if not conn.execute(sa.text("SELECT 1 FROM tenants WHERE name = :n"), {"n": tenant}).first():
            raise NotFoundError(f"no tenant {tenant!r}")

    def issue_key(self, tenant: str) -> tuple[KeyRecord, str]:
        """A new API key for ``tenant``: its record and the secret (shown once, never stored)."""
        secret = "fck_" + secrets.token_urlsafe(32)
        record = KeyRecord(id=uuid.uuid4().hex[:16], tenant=tenant, created_at=time.time(), revoked_at=None)
        with self._tx() as conn:
            self._require_tenant(conn, tenant)
            conn.execute(
                sa.text("INSERT INTO api_keys (id, tenant, key_hash, created_at) VALUES (:i, :t, :h, :c)"),
                {"i": record.id, "t": tenant, "h": hash_key(secret), "c": record.created_at},
            )
        return record, secret

    def list_keys(self, tenant: str) -> list[KeyRecord]:
        with self._tx() as conn:
            self._require_tenant(conn, tenant)
            rows = conn.execute(
                sa.text(
                    "SELECT id, tenant, created_at, revoked_at FROM api_keys "
                    "WHERE tenant = :t ORDER BY created_at"
                ),
                {"t": tenant},
            ).all()
        return [KeyRecord(r[0], r[1], float(r[2]), None if r[3] is None else float(r[3])) for r in rows]

    def revoke_key(self, tenant: str, key_id: str) -> KeyRecord:
        with self._tx() as conn:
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

    def tenant_for_key(self, secret: str) -> str | None:
        """The tenant of a valid, unrevoked key; ``None`` otherwise."""
        digest = hash_key(secret)
        with self._tx() as conn:
            row = conn.execute(
                sa.text("SELECT tenant, key_hash FROM api_keys WHERE key_hash = :h AND revoked_at IS NULL"),
                {"h": digest},
            ).first()
        if row is None:
            return None
        return str(row[0])

    # -- speakers ----------------------------------------------------------------------------
    def create_speaker(self, tenant: str, name: str) -> SpeakerRecord:
        check_name(name, what="speaker")
        now = time.time()
        with self._tx() as conn:
            self._require_tenant(conn, tenant)
            exists = conn.execute(
                sa.text("SELECT 1 FROM speakers WHERE tenant = :t AND name = :n"), {"t": tenant, "n": name}
            ).first()
            if exists:
                raise ConflictError(f"speaker {name!r} already exists")
            conn.execute(
                sa.text("INSERT INTO speakers (tenant, name, created_at) VALUES (:t, :n, :c)"),
                {"t": tenant, "n": name, "c": now},
            )
        return SpeakerRecord(tenant, name, now, None)

    def list_speakers(self, tenant: str) -> list[SpeakerRecord]:
        with self._tx() as conn:
            rows = conn.execute(
                sa.text(
                    "SELECT tenant, name, created_at, current_version FROM speakers "
                    "WHERE tenant = :t ORDER BY name"
                ),
                {"t": tenant},
            ).all()
        return [SpeakerRecord(r[0], r[1], float(r[2]), r[3]) for r in rows]

    def get_speaker(self, tenant: str, name: str) -> SpeakerRecord:
        with self._tx() as conn:
            return self._speaker(conn, tenant, name)

    def _speaker(self, conn: Connection, tenant: str, name: str) -> SpeakerRecord:
        row = conn.execute(
            sa.text(
                "SELECT tenant, name, created_at, current_version FROM speakers "
                "WHERE tenant = :t AND name = :n"
            ),
            {"t": tenant, "n": name},
        ).first()
        if row is None:
            raise NotFoundError(f"no speaker {name!r}")
        return SpeakerRecord(row[0], row[1], float(row[2]), row[3])

    # -- a full disk ------------------------------------------------------------------------
    def make_space_reserve(self) -> bool:
        """Keep :data:`RESERVE_BYTES` of the disk in a file (best effort): on a full disk,
        deleting still needs a little room (SQLite's journal), which releasing it gives."""
        path = self.data_dir / RESERVE_NAME
        if path.exists():
            return True
        try:
            fd = os.open(path, os.O_CREAT | os.O_WRONLY | os.O_EXCL, 0o600)
            with os.fdopen(fd, "wb") as handle:
                handle.write(b"\0" * RESERVE_BYTES)
                handle.flush()
                os.fsync(handle.fileno())
            return True
        except OSError:
            path.unlink(missing_ok=True)
            return False

    def _with_space(self, operation: Callable[[], T]) -> T:
        """Run ``operation``; if the disk is full, release the space reserve and run it again."""
        try:
            return operation()
        except (sa.exc.OperationalError, OSError) as exc:
            if not _disk_full(exc):
                raise
            reserve = self.data_dir / RESERVE_NAME
            if not reserve.exists():
                raise
            reserve.unlink()
            log.warning("disk full: released the %d-byte space reserve to go on", RESERVE_BYTES)
            return operation()

    def delete_speaker(self, tenant: str, name: str) -> None:
        """Erase a speaker: rows (overwritten on disk by ``secure_delete``), corpora and artifacts
        no other speaker references, and any job working directory. Active jobs must have been
        cancelled first (the caller's job runner does that). Works on a full disk (the space
        reserve is released for it and made again when there is room)."""
        self._with_space(lambda: self._delete_speaker(tenant, name))
        if self.is_sqlite:
            try:
                with self.engine.connect() as conn:
                    # Give freed pages back to the file system (secure_delete zeroed them already).
                    conn.execute(sa.text("VACUUM"))
            except sa.exc.OperationalError as exc:  # VACUUM needs room for a copy: later, then
                log.warning("VACUUM after deleting %s/%s: %s", tenant, name, exc)
        self.make_space_reserve()

    def _delete_speaker(self, tenant: str, name: str) -> None:
        with self._blob_lock:
            with self._tx() as conn:
                self._speaker(conn, tenant, name)
                params = {"t": tenant, "n": name}
                jobs = conn.execute(
                    sa.text("SELECT id, corpus_sha256 FROM jobs WHERE tenant = :t AND speaker = :n"), params
                ).all()
                models = conn.execute(
                    sa.text("SELECT blob_sha256 FROM models WHERE tenant = :t AND speaker = :n"), params
                ).all()
                conn.execute(sa.text("DELETE FROM models WHERE tenant = :t AND speaker = :n"), params)
                conn.execute(sa.text("DELETE FROM jobs WHERE tenant = :t AND speaker = :n"), params)
                conn.execute(sa.text("DELETE FROM speakers WHERE tenant = :t AND name = :n"), params)
            for job_id, _ in jobs:
                shutil.rmtree(self.work_dir / job_id, ignore_errors=True)
            for digest in {j[1] for j in jobs} | {m[0] for m in models}:
                if not self._referenced(digest):
                    self.blobs.delete(digest)

    def discard_blob(self, digest: str) -> bool:
        """Delete a blob unless a row references it (an upload that did not become a job)."""
        with self._blob_lock:
            if self._referenced(digest):
                return False
            return self.blobs.delete(digest)

    def _referenced(self, digest: str) -> bool:
        with self._tx() as conn:
            return bool(
                conn.execute(
                    sa.text("SELECT 1 FROM jobs WHERE corpus_sha256 = :d LIMIT 1"), {"d": digest}
                ).first()
                or conn.execute(
                    sa.text("SELECT 1 FROM models WHERE blob_sha256 = :d LIMIT 1"), {"d": digest}
                ).first()
            )

    # -- jobs --------------------------------------------------------------------------------
    def create_job(
        self, tenant: str, speaker: str, corpus_sha256: str, *, log_line: str | None = None
    ) -> JobRecord:
        """A ``queued`` job; ``log_line`` is its first log line (written before anyone can
        start the job, so that it is always first)."""
        now = time.time()
        job_id = uuid.uuid4().hex
        log = "" if log_line is None else f"{time.strftime('%H:%M:%S')} {log_line}\n"
        with self._tx() as conn:
            self._speaker(conn, tenant, speaker)
            conn.execute(
                sa.text(
                    "INSERT INTO jobs (id, tenant, speaker, state, stage, percent, log, corpus_sha256, "
                    "created_at, updated_at) VALUES (:i, :t, :s, 'queued', 'queued', 0, :log, :c, :now, :now)"
                ),
                {"i": job_id, "t": tenant, "s": speaker, "c": corpus_sha256, "now": now, "log": log},
            )
        return self.get_job(tenant, job_id)

    def get_job(self, tenant: str, job_id: str) -> JobRecord:
        with self._tx() as conn:
            row = conn.execute(
                sa.text("SELECT * FROM jobs WHERE id = :i AND tenant = :t"), {"i": job_id, "t": tenant}
            ).first()
        if row is None:
            raise NotFoundError(f"no job {job_id!r}")
        return _job(row)

    def delete_job(self, job_id: str) -> None:
        """Remove a job row (an upload that could not be queued)."""
        with self._tx() as conn:
            conn.execute(sa.text("DELETE FROM jobs WHERE id = :i"), {"i": job_id})

    def expire_finished_jobs(self, max_age_s: float) -> int:
        """Retention: remove failed and cancelled jobs last updated more than ``max_age_s`` ago,
        with their corpora when nothing else references them (a corpus that built a model stays
        while the model's job does); returns how many jobs went."""
        cutoff = time.time() - max_age_s
        with self._blob_lock:
            with self._tx() as conn:
                rows = conn.execute(
                    sa.text(
                        "SELECT id, corpus_sha256 FROM jobs WHERE state IN ('failed', 'cancelled') "
                        "AND updated_at < :c"
                    ),
                    {"c": cutoff},
                ).all()
                for job_id, _ in rows:
                    conn.execute(sa.text("DELETE FROM jobs WHERE id = :i"), {"i": job_id})
            for digest in {r[1] for r in rows}:
                if not self._referenced(digest):
                    self.blobs.delete(digest)
        return len(rows)

    def tenant_bytes(self, tenant: str) -> int:
        """Bytes a tenant's corpora and models take in the blob store (each blob once)."""
        with self._tx() as conn:
            corpora = conn.execute(
                sa.text("SELECT DISTINCT corpus_sha256 FROM jobs WHERE tenant = :t"), {"t": tenant}
            ).all()
            models = conn.execute(
                sa.text("SELECT DISTINCT blob_sha256, size_bytes FROM models WHERE tenant = :t"),
                {"t": tenant},
            ).all()
        sizes = {digest: int(size) for digest, size in models}
        for (digest,) in corpora:
            if digest not in sizes:
                path = self.blobs.path(digest)
                sizes[digest] = path.stat().st_size if path.is_file() else 0
        return sum(sizes.values())

    def job_by_id(self, job_id: str) -> JobRecord | None:
        with self._tx() as conn:
            row = conn.execute(sa.text("SELECT * FROM jobs WHERE id = :i"), {"i": job_id}).first()
        return None if row is None else _job(row)

    def list_jobs(self, tenant: str, speaker: str) -> list[JobRecord]:
        with self._tx() as conn:
            self._speaker(conn, tenant, speaker)
            rows = conn.execute(
                sa.text("SELECT * FROM jobs WHERE tenant = :t AND speaker = :s ORDER BY created_at"),
                {"t": tenant, "s": speaker},
            ).all()
        return [_job(r) for r in rows]

    def update_job(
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
        lock_row = "" if self.is_sqlite else " FOR UPDATE"
        with self._job_lock, self._tx() as conn:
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

    def fail_interrupted_jobs(self) -> list[str]:
        """At start-up: jobs left queued or running by a crash are marked failed (never left
        running for ever); returns their ids."""
        with self._tx() as conn:
            rows = conn.execute(sa.text("SELECT id FROM jobs WHERE state IN ('queued', 'running')")).all()
        ids = [r[0] for r in rows]
        for job_id in ids:
            self.update_job(
                job_id,
                state="failed",
                error="interrupted by a service restart; upload the corpus again",
                log_line="marked failed at start-up: the service stopped while this job was active",
            )
        return ids

    # -- models ------------------------------------------------------------------------------
    def add_model(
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
        with self._blob_lock:
            digest = self.blobs.put_bytes(artifact)
            now = time.time()
            try:
                with self._tx() as conn:
                    speaker_row = self._speaker(conn, tenant, speaker)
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
                if not self._referenced(digest):
                    self.blobs.delete(digest)
                raise
        return self.get_model(tenant, speaker, version_id)

    def list_models(self, tenant: str, speaker: str) -> list[ModelRecord]:
        with self._tx() as conn:
            self._speaker(conn, tenant, speaker)
            rows = conn.execute(
                sa.text("SELECT * FROM models WHERE tenant = :t AND speaker = :s ORDER BY created_at"),
                {"t": tenant, "s": speaker},
            ).all()
        return [_model(r) for r in rows]

    def get_model(self, tenant: str, speaker: str, version: str) -> ModelRecord:
        """A version, or the current one with ``version="current"``."""
        with self._tx() as conn:
            record = self._speaker(conn, tenant, speaker)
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

    def read_model(self, tenant: str, speaker: str, version: str) -> tuple[ModelRecord, bytes]:
        record = self.get_model(tenant, speaker, version)
        return record, self.blobs.read(record.blob_sha256)

    def set_current(self, tenant: str, speaker: str, version: str) -> SpeakerRecord:
        record = self.get_model(tenant, speaker, version)
        with self._tx() as conn:
            conn.execute(
                sa.text("UPDATE speakers SET current_version = :v WHERE tenant = :t AND name = :s"),
                {"v": record.version_id, "t": tenant, "s": speaker},
            )
        return self.get_speaker(tenant, speaker)

    # -- housekeeping ------------------------------------------------------------------------
    def collect_garbage(self) -> dict[str, int]:
        """Remove what a crash can leave: temporary blob files, unreferenced blobs, job working
        directories of jobs that are not active. Run at start-up, before any job starts."""
        with self._blob_lock:
            incomplete = self.blobs.remove_incomplete()
            orphans = 0
            for digest in list(self.blobs.digests()):
                if not self._referenced(digest):
                    self.blobs.delete(digest)
                    orphans += 1
            work = 0
            for path in self.work_dir.iterdir():
                job = self.job_by_id(path.name)
                if job is None or job.finished:
                    shutil.rmtree(path, ignore_errors=True) if path.is_dir() else path.unlink(missing_ok=True)
                    work += 1
        return {"incomplete_blobs": incomplete, "orphan_blobs": orphans, "work_dirs": work}

    def counts(self) -> dict[str, int]:
        """Rows per table and jobs per state (for /metrics)."""
        out: dict[str, int] = {}
        with self._tx() as conn:
            for table in ("tenants", "speakers", "models"):
                out[table] = int(conn.execute(sa.text(f"SELECT COUNT(*) FROM {table}")).scalar_one())
            for state, n in conn.execute(sa.text("SELECT state, COUNT(*) FROM jobs GROUP BY state")).all():
                out[f"jobs_{state}"] = int(n)
        return out
