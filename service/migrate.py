"""Moving an embedded deployment (SQLite, blobs in the data directory) to the scaled one
(PostgreSQL, blobs in an object store): ``facecodec-service migrate``.

The embedded service must be stopped first. :func:`migrate_deployment`

1. brings the source to the newest schema and fails the builds a stop left active (as its next
   start would);
2. refuses a target that holds tenants already (it never merges two deployments);
3. copies every blob, each checked against its name on the way (idempotent: a blob the target
   has is not sent again), before any row refers to it;
4. copies every table's rows in foreign-key order in one transaction of the target, so a
   failure leaves no row (run it again); upload reservations are not copied (no upload is in
   progress in a stopped service), nor the schema's own version;
5. checks, before the rows are copied, that every blob a row refers to is in the target's
   store, and before they are committed, the target's row counts.

The rooms' sender keys are sealed with the source's room-key secret: every instance of the
scaled deployment is given that same file (``--room-key-file``), or refuses to start.
"""

from __future__ import annotations

import logging
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import sqlalchemy as sa

from service.store import Store

__all__ = ["MigrationError", "MigrationReport", "migrate_deployment"]

log = logging.getLogger("facecodec.service.migrate")

#: Tables not copied: the schema's version (the target has its own), the reservations of uploads
#: in progress (none, in a stopped service), and the build queue's (PostgreSQL's alone).
NOT_COPIED = frozenset({"alembic_version", "uploads"})
#: Rows read and written at a time.
BATCH_ROWS = 1000


class MigrationError(Exception):
    """The migration cannot be done as asked (the message says why); nothing was copied."""


@dataclass(frozen=True, slots=True)
class MigrationReport:
    """What was copied: rows per table, blobs sent and blobs the target had already."""

    rows: dict[str, int]
    blobs_sent: int
    blobs_present: int
    interrupted_jobs: tuple[str, ...]


def migrate_deployment(
    source: Store, target: Store, *, progress: Callable[[str], None] = log.info
) -> MigrationReport:
    """Copy the deployment of ``source`` into the empty ``target`` (see the module's steps).

    Raises
    ------
    MigrationError
        The target holds tenants already, or the copy does not check out.
    """
    interrupted = tuple(source.jobs.fail_interrupted())
    if interrupted:
        progress(
            f"{len(interrupted)} build(s) left active by the stop marked failed: {', '.join(interrupted)}"
        )
    if target.tenants.all():
        raise MigrationError(
            "the target database holds tenants already: migrate into an empty deployment (this "
            "command never merges two)"
        )
    sent, present = _copy_blobs(source, target, progress)
    _check_blobs(source, target)
    rows = _copy_rows(source.db.engine, target.db.engine, progress)
    progress(f"copied {sum(rows.values())} rows of {len(rows)} tables; {sent} blobs sent, {present} present")
    return MigrationReport(rows=rows, blobs_sent=sent, blobs_present=present, interrupted_jobs=interrupted)


def _copy_blobs(source: Store, target: Store, progress: Callable[[str], None]) -> tuple[int, int]:
    """Every blob of ``source`` into ``target``, verified on the way; (sent, already there)."""
    sent = present = 0
    with tempfile.TemporaryDirectory(prefix=".migrate-", dir=target.data_dir) as tmp:
        for digest in list(source.blobs.digests()):
            if target.blobs.exists(digest):
                present += 1
                continue
            local = Path(tmp) / digest
            source.blobs.fetch_to(digest, local)  # checked against its name (CorruptBlobError)
            size = local.stat().st_size
            with open(local, "rb") as handle:
                stored = target.blobs.put_stream(handle, max_bytes=size)
            local.unlink()
            if stored != digest:  # cannot happen unless the file changed under us
                raise MigrationError(f"blob {digest} arrived as {stored}")
            sent += 1
            if sent % 50 == 0:
                progress(f"{sent} blobs sent")
    return sent, present


def _copy_rows(source: sa.Engine, target: sa.Engine, progress: Callable[[str], None]) -> dict[str, int]:
    """Every table's rows, in foreign-key order, in one transaction of ``target``."""
    tables = sa.MetaData()
    tables.reflect(source)
    into = sa.MetaData()
    into.reflect(target)
    rows: dict[str, int] = {}
    with source.connect() as reading, target.begin() as writing:
        for table in tables.sorted_tables:
            if table.name in NOT_COPIED or table.name.startswith("procrastinate_"):
                continue
            if table.name not in into.tables:
                raise MigrationError(f"the target has no table {table.name}: is it at the newest schema?")
            out = into.tables[table.name]
            count = 0
            result = reading.execution_options(yield_per=BATCH_ROWS).execute(sa.select(table))
            for batch in result.partitions(BATCH_ROWS):
                writing.execute(sa.insert(out), [dict(row._mapping) for row in batch])
                count += len(batch)
            copied = writing.execute(sa.select(sa.func.count()).select_from(out)).scalar_one()
            if copied != count:
                raise MigrationError(f"table {table.name}: {copied} rows in the target, {count} copied")
            rows[table.name] = count
            progress(f"table {table.name}: {count} rows")
        if target.dialect.name == "postgresql":
            _advance_sequences(writing, into)
    return rows


def _advance_sequences(conn: sa.Connection, tables: sa.MetaData) -> None:
    """Integer keys copied as they were: their sequences (if any) start after them."""
    for table in tables.sorted_tables:
        keys = list(table.primary_key.columns)
        if (
            len(keys) == 1
            and isinstance(keys[0].type, sa.Integer)
            and not table.name.startswith("procrastinate_")
        ):
            column = keys[0].name
            conn.execute(
                sa.text(
                    f"SELECT setval(pg_get_serial_sequence(:t, :c), COALESCE(MAX({column}), 1)) "
                    f"FROM {table.name}"
                ),
                {"t": table.name, "c": column},
            )


def _check_blobs(source: Store, target: Store) -> None:
    """Every blob a row of ``source`` refers to (and ``source`` has) is in ``target``'s store."""
    with source.db.engine.connect() as conn:
        referenced = {r[0] for r in conn.execute(sa.text("SELECT blob_sha256 FROM models")).all()}
        referenced |= {r[0] for r in conn.execute(sa.text("SELECT corpus_sha256 FROM jobs")).all()}
    missing = sorted(d for d in referenced if source.blobs.exists(d) and not target.blobs.exists(d))
    if missing:
        raise MigrationError(
            f"{len(missing)} blob(s) referenced but not in the target's store: {missing[:3]}"
        )
