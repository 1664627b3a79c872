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

import shutil
from pathlib import Path

import sqlalchemy as sa

from service.migrations import migrate_to_head
from service.records import (
    ConflictError,
    JobRecord,
    KeyRecord,
    ModelRecord,
    NotFoundError,
    SpeakerRecord,
    TenantRecord,
    hash_key,
)
from service.storage.objects import ObjectBlobStore, ObjectStoreSettings
from service.stores.audit import AuditStore
from service.stores.database import Blobs, Database
from service.stores.invitations import InvitationStore
from service.stores.jobs import JobStore
from service.stores.models import ModelStore
from service.stores.speakers import SpeakerStore
from service.stores.tenants import TenantStore
from service.stores.uploads import UploadStore

#: How old an unreferenced blob in an object store must be for the start-up clean-up to remove it.
ORPHAN_MIN_AGE_S = 3600.0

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


class Store:
    """Metadata and blobs of the service under ``data_dir``: one part per resource over one
    :class:`~service.stores.database.Database`.

    Attributes
    ----------
    tenants, speakers, jobs, models, uploads, audit, invitations
        The parts (:mod:`service.stores`): ``store.speakers.create(tenant, name)``, ...
    db
        What they share: the engine, the blob store, the working directories, the locks.

    Parameters
    ----------
    data_dir
        Created if missing.
    database_url
        SQLAlchemy URL; default SQLite at ``<data_dir>/facecodec.sqlite3``.
    object_store
        The S3-compatible bucket of the blobs (``service/storage/objects.py``); default files
        under ``<data_dir>/blobs``.
    """

    def __init__(
        self,
        data_dir: str | Path,
        *,
        database_url: str | None = None,
        object_store: ObjectStoreSettings | None = None,
    ) -> None:
        self.db = Database(data_dir, database_url=database_url, object_store=object_store)
        self.tenants = TenantStore(self.db)
        self.speakers = SpeakerStore(self.db, self.tenants)
        self.jobs = JobStore(self.db, self.speakers)
        self.models = ModelStore(self.db, self.speakers)
        self.uploads = UploadStore(self.db)
        self.audit = AuditStore(self.db)
        self.invitations = InvitationStore(self.db, self.tenants)
        # The schema: Alembic migrations applied at start (service/migrations/).
        self.schema_version = migrate_to_head(self.db.engine)
        self.db.make_space_reserve()

    @property
    def data_dir(self) -> Path:
        return self.db.data_dir

    @property
    def blobs(self) -> Blobs:
        return self.db.blobs

    @property
    def work_dir(self) -> Path:
        return self.db.work_dir

    def close(self) -> None:
        self.db.engine.dispose()

    def discard_blob(self, digest: str) -> bool:
        """Delete a blob unless a row references it (an upload that did not become a job)."""
        with self.db.blob_lock:
            if self.db.referenced(digest):
                return False
            return self.db.blobs.delete(digest)

    def tenant_bytes(self, tenant: str) -> int:
        """Bytes a tenant's corpora and models take in the blob store (each blob once)."""
        with self.db.tx() as conn:
            return self.uploads.stored_bytes(conn, tenant)

    def collect_garbage(self) -> dict[str, int]:
        """Remove what a crash can leave: temporary blob files, unreferenced blobs, job working
        directories of jobs that are not active, upload reservations past their time limit. Run at
        start-up, before any job starts."""
        blobs = self.db.blobs
        expired = self.uploads.expire()
        with self.db.blob_lock:
            incomplete = blobs.remove_incomplete()
            orphans = 0
            # In a shared bucket a blob whose row another instance has still to write is young.
            min_age_s = ORPHAN_MIN_AGE_S if isinstance(blobs, ObjectBlobStore) else 0.0
            for digest in list(blobs.digests(min_age_s=min_age_s)):
                if not self.db.referenced(digest):
                    blobs.delete(digest)
                    orphans += 1
            work = 0
            for path in self.db.work_dir.iterdir():
                job = self.jobs.by_id(path.name)
                if job is None or job.finished:
                    shutil.rmtree(path, ignore_errors=True) if path.is_dir() else path.unlink(missing_ok=True)
                    work += 1
        return {
            "incomplete_blobs": incomplete,
            "orphan_blobs": orphans,
            "work_dirs": work,
            "expired_uploads": expired,
        }

    def counts(self) -> dict[str, int]:
        """Rows per table and jobs per state (for /metrics)."""
        out: dict[str, int] = {}
        with self.db.tx() as conn:
            for table in ("tenants", "speakers", "models"):
                out[table] = int(conn.execute(sa.text(f"SELECT COUNT(*) FROM {table}")).scalar_one())
            for state, n in conn.execute(sa.text("SELECT state, COUNT(*) FROM jobs GROUP BY state")).all():
                out[f"jobs_{state}"] = int(n)
        return out
