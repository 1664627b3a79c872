"""Service settings: one frozen value built by the command line (``service/cli.py``), the only
place that reads the environment. Everything else receives a :class:`ServiceSettings`."""

from __future__ import annotations

import secrets
from dataclasses import dataclass, field
from pathlib import Path

from transport.options import ZenohOptions

__all__ = [
    "ServiceSettings",
    "WeakAdminKeyError",
    "check_admin_key",
    "development_admin_key",
]

MIN_ADMIN_KEY_CHARS = 32
MIN_DISTINCT_CHARS = 12
_TRIVIAL = ("password", "changeme", "admin", "secret", "facecodec", "letmein", "123456", "qwerty")


class WeakAdminKeyError(ValueError):
    """The admin key is missing or trivially weak."""


def check_admin_key(key: str | None) -> str:
    """``key`` if it is acceptable as the admin key; :class:`WeakAdminKeyError` saying why not."""
    if not key:
        raise WeakAdminKeyError(
            "no admin key: set FACECODEC_ADMIN_KEY or FACECODEC_ADMIN_KEY_FILE, or pass --admin-key-file "
            "(generate one with: python -c 'import secrets; print(secrets.token_urlsafe(32))')"
        )
    if len(key) < MIN_ADMIN_KEY_CHARS:
        raise WeakAdminKeyError(
            f"the admin key is {len(key)} characters long; at least {MIN_ADMIN_KEY_CHARS} are needed"
        )
    if len(set(key)) < MIN_DISTINCT_CHARS:
        raise WeakAdminKeyError(
            f"the admin key uses only {len(set(key))} distinct characters; "
            f"at least {MIN_DISTINCT_CHARS} are needed"
        )
    lowered = key.lower()
    for word in _TRIVIAL:
        if word in lowered:
            raise WeakAdminKeyError(f"the admin key contains the guessable word {word!r}")
    return key


def development_admin_key() -> str:
    """A random admin key for ``--dev`` runs without one."""
    return secrets.token_urlsafe(32)


@dataclass(frozen=True, slots=True)
class ServiceSettings:
    """Everything the service needs to run.

    Attributes
    ----------
    data_dir
        SQLite database, blobs and job working directories.
    admin_key
        The admin bearer token (checked by :func:`check_admin_key` unless ``dev``).
    database_url
        SQLAlchemy URL; ``None`` for SQLite in ``data_dir``.
    dev
        Development mode: a weak or generated admin key is accepted.
    max_upload_bytes, max_unpacked_bytes, max_archive_members
        Corpus upload limits.
    workers, queue_size
        Concurrent builds and waiting jobs.
    retention_days
        Failed and cancelled jobs, with their corpora, are removed this long after they ended.
    tenant_quota_mb
        Storage a tenant's corpora and models may take, its uploads in progress counted; an
        upload beyond it is refused (413).
    max_uploads_per_tenant
        Uploads of one tenant in progress at once; one more is refused (429).
    upload_idle_timeout_s, upload_time_limit_s
        The longest pause in an upload's body and the longest an upload may take (beyond: 408).
    max_event_streams_per_tenant, max_event_streams
        Progress-event streams open at once, of one tenant and in all (beyond: 429).
    senders_need_speaker_keys
        A room admits a sender only with its speaker's own key (``POST /v1/speakers/{s}/keys``);
        tenant keys then join only to receive (the default: a tenant-key holder could otherwise
        get a sending key for any speaker). Off only while a deployment moves from one tenant
        key on every encoder to a key per speaker (docs/deploy.md).
    min_free_mb
        Below this much free space in the data directory ``/healthz`` answers 503 (degraded).
    metrics_key
        The bearer token of ``GET /metrics`` (checked like the admin key); ``None``: the admin
        key reads the metrics.
    build_memory_mb, build_time_limit_s
        Limits of each build process (memory in MB, 0 for none; wall-clock seconds): a build that
        reaches one fails with a message naming it (``service/jobs.py``).
    zenoh
        Model distribution over zenoh; ``None`` disables it.
    instance
        This service's name in its liveliness token.
    web_dir
        The built meeting page (``make web``: ``web/dist``), served at ``/meet/``; ``None``: not
        served.
    room_key_file
        The room-key secret sealing the rooms' keys in the database (64 hex digits in an
        owner-only file); ``None``: ``<data_dir>/room-keys.secret``, made at the first start.
        Every instance on one database is given the same file.
    builds
        Where jobs are built: ``"local"``, in this process's threads (``workers`` at once);
        ``"queue"``, on the task queue in PostgreSQL, by ``facecodec-service worker`` processes
        on any host (``service/build_queue.py``; ``queue_size`` then bounds the shared queue).
    object_store_file
        The S3-compatible bucket of the blobs, its owner-only JSON settings
        (``service/storage/objects.py``); ``None``: blobs are files under ``data_dir``.
    """

    data_dir: Path
    admin_key: str = field(repr=False)
    database_url: str | None = field(default=None, repr=False)
    dev: bool = False
    max_upload_bytes: int = 512 << 20
    max_unpacked_bytes: int = 2 << 30
    max_archive_members: int = 20_000
    workers: int = 2
    queue_size: int = 8
    build_memory_mb: int = 2048
    build_time_limit_s: float = 120.0
    metrics_key: str | None = field(default=None, repr=False)
    min_free_mb: int = 64
    retention_days: float = 7.0
    tenant_quota_mb: int = 4096
    max_uploads_per_tenant: int = 2
    upload_idle_timeout_s: float = 30.0
    upload_time_limit_s: float = 900.0
    max_event_streams_per_tenant: int = 8
    max_event_streams: int = 64
    senders_need_speaker_keys: bool = True
    zenoh: ZenohOptions | None = None
    instance: str = "main"
    web_dir: Path | None = None
    room_key_file: Path | None = None
    object_store_file: Path | None = None
    builds: str = "local"

    def __post_init__(self) -> None:
        if self.builds not in ("local", "queue"):
            raise ValueError(f"builds must be 'local' or 'queue', not {self.builds!r}")
        if self.builds == "queue" and not (self.database_url or "").startswith("postgresql"):
            raise ValueError(
                "builds on the task queue need PostgreSQL: give --database-url postgresql+psycopg://..."
            )
        if not self.dev:
            check_admin_key(self.admin_key)
        elif not self.admin_key:
            raise WeakAdminKeyError("an admin key is needed even with --dev (the CLI generates one)")
        if self.max_upload_bytes < 1 or self.workers < 1 or self.queue_size < 1:
            raise ValueError("max_upload_bytes, workers and queue_size must be positive")
        if self.metrics_key is not None and not self.dev:
            check_admin_key(self.metrics_key)
        if self.retention_days < 0 or self.tenant_quota_mb < 1:
            raise ValueError("retention_days must be >= 0 and tenant_quota_mb positive")
        if (
            self.max_uploads_per_tenant < 1
            or not self.upload_idle_timeout_s > 0
            or not self.upload_time_limit_s > 0
        ):
            raise ValueError(
                "max_uploads_per_tenant, upload_idle_timeout_s and upload_time_limit_s must be positive"
            )
        if self.build_memory_mb < 0 or not self.build_time_limit_s > 0:
            raise ValueError("build_memory_mb must be >= 0 and build_time_limit_s positive")
