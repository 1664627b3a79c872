"""The store's records, errors and constants (shared by :mod:`service.store` and its parts)."""

from __future__ import annotations

import errno
import hashlib
import json
from dataclasses import dataclass
from typing import Any, TypeVar

ACTIVE_STATES = ("queued", "running")
JOB_STATES = ("queued", "running", "succeeded", "failed", "cancelled")
MAX_LOG_CHARS = 20_000


class NotFoundError(LookupError):
    """No such tenant, speaker, job, model or key (for this tenant)."""


class ConflictError(ValueError):
    """The thing already exists, or the request conflicts with its state."""


class QuotaExceededError(Exception):
    """Keeping an upload would take its tenant past its storage quota (the message says by how much)."""


class TooManyUploadsError(Exception):
    """The tenant already has as many uploads in progress as it may."""


def hash_key(secret: str) -> str:
    """How API keys are stored: sha256 hex of the secret (keys are 256-bit random, so a plain
    hash is enough; the secret itself is never stored)."""
    return hashlib.sha256(secret.encode("utf-8")).hexdigest()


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
    #: A speaker key's speaker (it may only send as that speaker); ``None`` for a tenant key.
    speaker: str | None = None
    #: A tenant key's role: ``"member"``, or ``None`` for a manager.
    role: str | None = None


@dataclass(frozen=True, slots=True)
class KeyOwner:
    """Whose a valid API key is: the tenant, the key's id and, for a speaker key, its speaker."""

    tenant: str
    key_id: str
    speaker: str | None
    #: ``"member"`` (changes only the speakers it created) or ``None`` (a manager of the tenant).
    role: str | None = None


def erased_tag(tenant: str, speaker: str) -> str:
    """What the audit log calls a speaker once it is erased: an opaque tag, not its name (an
    erased speaker leaves no name on disk)."""
    return "erased-" + hashlib.sha256(f"{tenant}/{speaker}".encode()).hexdigest()[:12]


#: The roles of a tenant key: a manager changes any speaker of the tenant, a member only its own.
KEY_ROLES = ("manager", "member")


@dataclass(frozen=True, slots=True)
class AuditNote:
    """An audit entry to write in the transaction of the change it records: who (a key's id, or
    ``admin``) and what; the speaker and details are the change's."""

    actor: str
    action: str
    detail: str = ""


@dataclass(frozen=True, slots=True)
class AuditEntry:
    """One change to a tenant's speakers: when, by which key (its id, or ``admin``), what."""

    at: float
    actor: str
    action: str
    speaker: str | None
    detail: str


@dataclass(frozen=True, slots=True)
class SpeakerRecord:
    tenant: str
    name: str
    created_at: float
    current_version: str | None
    #: The id of the tenant key that created it (``None``: created before owners were kept).
    owner_key: str | None = None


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
    #: An administrator's reason to build despite the quality gate (``None``: the gate holds).
    override_reason: str | None = None
    #: The refused job this one overrides.
    overrides_job: str | None = None
    #: The size of its corpus archive (``None`` for jobs made before sizes were recorded).
    corpus_bytes: int | None = None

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
        override_reason=m["override_reason"],
        overrides_job=m["overrides_job"],
        corpus_bytes=None if m["corpus_bytes"] is None else int(m["corpus_bytes"]),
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


@dataclass(frozen=True, slots=True)
class InvitationRecord:
    """One invitation to a room: a speaker (its own keys may join to send) or a tenant key (by
    its id: it may join to receive), made by ``created_by`` (a key's id)."""

    id: str
    tenant: str
    room: str
    speaker: str | None
    key_id: str | None
    created_by: str
    created_at: float
