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

import logging
import os
import shutil
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import sqlalchemy as sa
from sqlalchemy.engine import Connection, Engine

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

from service.records import (
    RESERVE_BYTES,
    RESERVE_NAME,
    ConflictError,
    JobRecord,
    KeyRecord,
    ModelRecord,
    NotFoundError,
    SpeakerRecord,
    T,
    TenantRecord,
    _disk_full,
    hash_key,
)
from service.stores.jobs import JobsMixin
from service.stores.models import ModelsMixin
from service.stores.speakers import SpeakersMixin
from service.stores.tenants import TenantsMixin

log = logging.getLogger("facecodec.service.store")


class Store(TenantsMixin, SpeakersMixin, JobsMixin, ModelsMixin):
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
