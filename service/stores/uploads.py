"""Uploads in progress and the tenant's storage quota.

An upload holds a *reservation*: a row of ``uploads`` made, with the quota check, in one
transaction that first locks the tenant (its row on PostgreSQL; the database's write lock on
SQLite), so that two uploads, in this process or in two service instances on one database,
never both take the last of a quota. The reservation grows with the upload
(:meth:`UploadStore.grow`, under the same check) and becomes the job's row when the corpus is
kept (:meth:`service.stores.jobs.JobStore.create` deletes it in the transaction that inserts the
job). A reservation left by a crash ends at its ``expires_at`` (the upload's time limit):
expired rows count for nothing and :meth:`UploadStore.expire` deletes them.

What a tenant *stores* (:meth:`UploadStore.stored_bytes`): each distinct corpus of its jobs and
each distinct artifact of its models, once.
"""

from __future__ import annotations

import time
import uuid

import sqlalchemy as sa
from sqlalchemy.engine import Connection

from service.records import NotFoundError, QuotaExceededError, TooManyUploadsError
from service.stores.database import Database

__all__ = ["UploadStore"]


class UploadStore:
    """Reservations of uploads in progress (``uploads``) and the quota check."""

    def __init__(self, db: Database) -> None:
        self.db = db

    def _lock_tenant(self, conn: Connection, tenant: str) -> None:
        # A write first: on SQLite it takes the database's write lock for the whole transaction
        # (pysqlite begins the transaction at the first write, so reads before it would not be
        # covered); on PostgreSQL it locks the tenant's row until the transaction ends.
        locked = conn.execute(
            sa.text("UPDATE tenants SET created_at = created_at WHERE name = :t"), {"t": tenant}
        ).rowcount
        if not locked:
            raise NotFoundError(f"no tenant {tenant!r}")

    def stored_bytes(self, conn: Connection, tenant: str) -> int:
        """Bytes the tenant's corpora and models take (each blob once); a corpus of a job made
        before sizes were recorded is measured on disk."""
        sizes: dict[str, int] = {}
        for digest, size in conn.execute(
            sa.text("SELECT DISTINCT corpus_sha256, corpus_bytes FROM jobs WHERE tenant = :t"), {"t": tenant}
        ).all():
            if size is None:
                size = self.db.blobs.size(digest) or 0
            sizes[digest] = int(size)
        for digest, size in conn.execute(
            sa.text("SELECT DISTINCT blob_sha256, size_bytes FROM models WHERE tenant = :t"), {"t": tenant}
        ).all():
            sizes[digest] = int(size)
        return sum(sizes.values())

    def _in_progress(
        self, conn: Connection, tenant: str, *, now: float, besides: str | None
    ) -> tuple[int, int]:
        row = conn.execute(
            sa.text(
                "SELECT COUNT(*), COALESCE(SUM(reserved_bytes), 0) FROM uploads "
                "WHERE tenant = :t AND expires_at > :now AND id != :me"
            ),
            {"t": tenant, "now": now, "me": besides or ""},
        ).one()
        return int(row[0]), int(row[1])

    def _check_quota(
        self, conn: Connection, tenant: str, nbytes: int, *, quota_bytes: int, now: float, besides: str | None
    ) -> int:
        count, reserved = self._in_progress(conn, tenant, now=now, besides=besides)
        stored = self.stored_bytes(conn, tenant)
        if stored + reserved + nbytes > quota_bytes:
            raise QuotaExceededError(
                f"the tenant's storage quota of {quota_bytes / 2**20:g} MB would be exceeded "
                f"({stored / 2**20:.1f} MB stored, {reserved / 2**20:.1f} MB in {count} other upload(s) "
                f"in progress, this corpus {nbytes / 2**20:.1f} MB so far): delete speakers or models first"
            )
        return count

    def reserve(
        self,
        tenant: str,
        speaker: str,
        nbytes: int,
        *,
        quota_bytes: int,
        max_in_progress: int,
        lifetime_s: float,
    ) -> str:
        """Reserve ``nbytes`` of the tenant's quota for a new upload; its id.

        Raises
        ------
        QuotaExceededError
            The tenant's stored bytes, its other uploads in progress and ``nbytes`` exceed
            ``quota_bytes``.
        TooManyUploadsError
            ``max_in_progress`` uploads of the tenant are in progress already.
        NotFoundError
            No such tenant.
        """
        now = time.time()
        upload_id = uuid.uuid4().hex
        with self.db.tx() as conn:
            self._lock_tenant(conn, tenant)
            count = self._check_quota(conn, tenant, nbytes, quota_bytes=quota_bytes, now=now, besides=None)
            if count >= max_in_progress:
                raise TooManyUploadsError(
                    f"the tenant has {count} uploads in progress, the most it may have at once: "
                    "retry when one has finished"
                )
            conn.execute(
                sa.text(
                    "INSERT INTO uploads (id, tenant, speaker, reserved_bytes, started_at, expires_at) "
                    "VALUES (:i, :t, :s, :n, :now, :end)"
                ),
                {"i": upload_id, "t": tenant, "s": speaker, "n": nbytes, "now": now, "end": now + lifetime_s},
            )
        return upload_id

    def grow(self, tenant: str, upload_id: str, nbytes: int, *, quota_bytes: int) -> None:
        """Reserve ``nbytes`` in all for the upload ``upload_id`` (more than it holds).

        Raises
        ------
        QuotaExceededError
            As :meth:`reserve`.
        NotFoundError
            The reservation has expired and was deleted.
        """
        now = time.time()
        with self.db.tx() as conn:
            self._lock_tenant(conn, tenant)
            self._check_quota(conn, tenant, nbytes, quota_bytes=quota_bytes, now=now, besides=upload_id)
            changed = conn.execute(
                sa.text(
                    "UPDATE uploads SET reserved_bytes = :n "
                    "WHERE id = :i AND tenant = :t AND expires_at > :now"
                ),
                {"n": nbytes, "i": upload_id, "t": tenant, "now": now},
            ).rowcount
        if not changed:
            raise NotFoundError(f"upload {upload_id} is no longer in progress (its time limit passed)")

    def release(self, upload_id: str) -> None:
        """End a reservation (the upload failed, or became a job); nothing if it has ended."""
        with self.db.tx() as conn:
            conn.execute(sa.text("DELETE FROM uploads WHERE id = :i"), {"i": upload_id})

    def in_progress(self, tenant: str) -> tuple[int, int]:
        """The tenant's uploads in progress and the bytes they hold."""
        with self.db.tx() as conn:
            return self._in_progress(conn, tenant, now=time.time(), besides=None)

    def expire(self) -> int:
        """Delete the reservations whose time limit has passed (a crashed instance's); how many."""
        with self.db.tx() as conn:
            return int(
                conn.execute(
                    sa.text("DELETE FROM uploads WHERE expires_at <= :now"), {"now": time.time()}
                ).rowcount
            )
