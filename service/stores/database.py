"""What every part of the store shares: the SQL engine and its transactions, the blob store, the
job working directories, the locks, and the disk-space reserve."""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import sqlalchemy as sa
from sqlalchemy.engine import Connection, Engine

from service.records import RESERVE_BYTES, RESERVE_NAME, T, _disk_full
from service.storage.blobs import BlobStore
from service.storage.objects import ObjectBlobStore, ObjectStoreSettings

#: Either blob store: local files or an S3-compatible bucket (one contract).
Blobs = BlobStore | ObjectBlobStore

__all__ = ["BACKGROUND_LOCK_WAIT_S", "REQUEST_LOCK_WAIT_S", "BlobLock", "Blobs", "Database"]

#: How long a transaction waits for SQLite's lock by default (a request's): a database locked by
#: another process or a long transaction answers 503 within a second instead of hanging
#: (:func:`service.api` maps the error).
REQUEST_LOCK_WAIT_S = 0.75
#: How long the build runner's writes wait: a build's progress is not dropped for a busy moment.
BACKGROUND_LOCK_WAIT_S = 30.0

log = logging.getLogger("facecodec.service.store")


#: The PostgreSQL advisory lock (one key, session level) that :class:`BlobLock` takes.
BLOB_LOCK_KEY = 0x66636F64_65630001


class BlobLock:
    """A lock around adding and deleting blob references: a thread lock, and with ``shared``
    also PostgreSQL's session advisory lock :data:`BLOB_LOCK_KEY` on a connection of its own,
    held until the block ends (every instance of one database then takes turns)."""

    def __init__(self, engine: Engine, *, shared: bool) -> None:
        self._engine, self._shared = engine, shared
        self._thread_lock = threading.Lock()
        self._conn: Connection | None = None

    def __enter__(self) -> BlobLock:
        self._thread_lock.acquire()
        if self._shared:
            try:
                conn = self._engine.connect()
                conn.execute(sa.text("SELECT pg_advisory_lock(:k)"), {"k": BLOB_LOCK_KEY})
                conn.commit()
            except BaseException:
                self._thread_lock.release()
                raise
            self._conn = conn
        return self

    def __exit__(self, *exc: object) -> None:
        conn, self._conn = self._conn, None
        try:
            if conn is not None:
                try:
                    conn.execute(sa.text("SELECT pg_advisory_unlock(:k)"), {"k": BLOB_LOCK_KEY})
                    conn.commit()
                except BaseException:
                    conn.invalidate()  # not back to the pool holding the lock: its session ends
                    raise
                finally:
                    conn.close()
        finally:
            self._thread_lock.release()


class Database:
    """The engine (SQLite at ``<data_dir>/facecodec.sqlite3`` unless ``database_url`` is given),
    the blob store (under ``<data_dir>/blobs``, or in ``object_store``'s bucket) and the working
    directories under ``<data_dir>/work``. The schema is the migrations' (:class:`service.store.Store`
    applies them).
    """

    def __init__(
        self,
        data_dir: str | Path,
        *,
        database_url: str | None = None,
        object_store: ObjectStoreSettings | None = None,
    ) -> None:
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
            connect_args={"check_same_thread": False, "timeout": REQUEST_LOCK_WAIT_S}
            if self.is_sqlite
            else {},
            # A server that restarted left the pool's connections dead: each is tested before
            # use, so the first request after it returns succeeds.
            pool_pre_ping=not self.is_sqlite,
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

        self.blobs: Blobs
        if object_store is None:
            self.blobs = BlobStore(self.data_dir / "blobs")
        else:
            self.blobs = ObjectBlobStore(object_store, spool_dir=self.data_dir / "spool")
            self.blobs.ensure_bucket()
        self.work_dir = self.data_dir / "work"
        self.work_dir.mkdir(exist_ok=True)
        #: Serialises the reference-counting of blobs (add/delete): within this process, and on
        #: PostgreSQL across every instance of the database (whose blobs one object store holds).
        self.blob_lock = BlobLock(self.engine, shared=not self.is_sqlite)
        #: Serialises a job's read-modify-write of its log within this process (two threads
        #: appending at once lost a line); across processes PostgreSQL locks the row.
        self.job_lock = threading.Lock()

    @contextmanager
    def tx(self, *, wait_s: float = REQUEST_LOCK_WAIT_S) -> Iterator[Connection]:
        """One transaction (committed when the block ends, rolled back on an exception); on
        SQLite it waits at most ``wait_s`` seconds for a lock another connection holds, then
        raises ``OperationalError`` ("database is locked")."""
        with self.engine.begin() as conn:
            if self.is_sqlite:
                conn.exec_driver_sql(f"PRAGMA busy_timeout = {int(wait_s * 1000)}")
            yield conn

    def referenced(self, digest: str) -> bool:
        """Whether a job or a model row references the blob ``digest``."""
        with self.tx() as conn:
            return bool(
                conn.execute(
                    sa.text("SELECT 1 FROM jobs WHERE corpus_sha256 = :d LIMIT 1"), {"d": digest}
                ).first()
                or conn.execute(
                    sa.text("SELECT 1 FROM models WHERE blob_sha256 = :d LIMIT 1"), {"d": digest}
                ).first()
            )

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

    def with_space(self, operation: Callable[[], T]) -> T:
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
