"""What the routers share: authentication, the services of the app, path parameters, the answers
every route can give, record-to-schema conversions."""

from __future__ import annotations

import hmac
import logging
from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import Depends, HTTPException, Request, status
from fastapi import Path as PathParam

from service import schemas
from service.distribution import ModelDistributor
from service.enrolment import (
    CorpusGoneError,
    CorpusRejectedError,
    EnrolmentError,
    MalformedLengthError,
    QuotaExceededError,
    TooManyUploadsError,
    UploadEmptyError,
    UploadLimits,
    UploadTimeoutError,
    UploadTooLargeError,
)
from service.event_streams import EventStreamLimiter
from service.jobs import Builds, QueueFullError
from service.metrics import Metrics
from service.rooms import RoomKeyAuthority
from service.settings import ServiceSettings
from service.store import (
    ConflictError,
    JobRecord,
    KeyRecord,
    ModelRecord,
    NotFoundError,
    SpeakerRecord,
    Store,
    hash_key,
)

log = logging.getLogger("facecodec.service")

ARCHIVE_TYPES = {
    "application/zip",
    "application/x-zip-compressed",
    "application/x-tar",
    "application/gzip",
    "application/x-gzip",
    "application/x-bzip2",
    "application/x-xz",
}
UPLOAD_CHUNK = 1 << 20
SSE_POLL_S = 0.5
SSE_MAX_S = 3600.0
SSE_HEARTBEAT_S = 15.0

SpeakerName = Annotated[str, PathParam(pattern=schemas.NAME_PATTERN, description="speaker name")]
TenantName = Annotated[str, PathParam(pattern=schemas.NAME_PATTERN, description="tenant name")]
JobId = Annotated[str, PathParam(pattern=r"^[0-9a-f]{32}$", description="job id")]
KeyId = Annotated[str, PathParam(pattern=r"^[0-9a-f]{16}$", description="key id")]
Version = Annotated[str, PathParam(pattern=schemas.VERSION_PATTERN, description="version id or 'current'")]


@dataclass(frozen=True, slots=True)
class Principal:
    """Who is calling: the admin (``tenant is None``), a tenant's key, or a speaker's key
    (``speaker`` set: it may only join rooms as that speaker). ``key_id``: the key's id (``None``
    for the admin)."""

    tenant: str | None
    key_id: str | None = None
    speaker: str | None = None
    #: A tenant key's role: ``"member"`` (changes only the speakers it created) or ``None``.
    role: str | None = None

    @property
    def is_admin(self) -> bool:
        return self.tenant is None

    @property
    def actor(self) -> str:
        """Who this is in the audit log: the key's id, or ``admin``."""
        return self.key_id or "admin"

    def may_change(self, speaker: SpeakerRecord) -> None:
        """Refuse (403) a member's change to a speaker another key created."""
        if self.role == "member" and speaker.owner_key != self.key_id:
            raise HTTPException(
                status.HTTP_403_FORBIDDEN,
                f"speaker {speaker.name} was created by another key of the tenant: only it or a "
                "manager's key may change it",
            )


@dataclass(slots=True)
class Services:
    store: Store
    runner: Builds
    metrics: Metrics
    distributor: ModelDistributor | None
    rooms: RoomKeyAuthority
    event_streams: EventStreamLimiter


def services_of(request: Request) -> Services:
    services: Services = request.app.state.services
    return services


def unauthorized(detail: str) -> HTTPException:
    return HTTPException(status.HTTP_401_UNAUTHORIZED, detail, headers={"WWW-Authenticate": "Bearer"})


def bearer_token(request: Request) -> str | None:
    """The token of an ``Authorization: Bearer <token>`` header; ``None`` when the header is
    absent, of another scheme or empty."""
    scheme, _, token = request.headers.get("authorization", "").partition(" ")
    token = token.strip()
    return token if scheme.lower() == "bearer" and token else None


def key_matches(token: str | None, expected_hash: str) -> bool:
    """``token`` is the key whose hash is ``expected_hash`` (compared in constant time)."""
    return token is not None and hmac.compare_digest(hash_key(token), expected_hash)


def principal_of(request: Request) -> Principal:
    if not request.headers.get("authorization"):
        raise unauthorized("missing Authorization: Bearer <API key>")
    token = bearer_token(request)
    if token is None:
        raise unauthorized("the Authorization header must be 'Bearer <API key>'")
    if key_matches(token, request.app.state.admin_key_hash):
        return Principal(tenant=None)
    owner = services_of(request).store.tenants.owner_of(token)
    if owner is None:
        raise unauthorized("unknown or revoked API key")
    request.state.tenant = owner.tenant  # for the request's log line (service/request_log.py)
    return Principal(tenant=owner.tenant, key_id=owner.key_id, speaker=owner.speaker, role=owner.role)


def require_admin(principal: Annotated[Principal, Depends(principal_of)]) -> Principal:
    if not principal.is_admin:
        raise HTTPException(status.HTTP_403_FORBIDDEN, "this endpoint needs the admin key")
    return principal


def require_member(principal: Annotated[Principal, Depends(principal_of)]) -> Principal:
    """A tenant's key or a speaker's key (what joins rooms)."""
    if principal.tenant is None:
        raise HTTPException(
            status.HTTP_403_FORBIDDEN,
            "the admin key manages tenants; use a tenant's key for speakers and models",
        )
    return principal


def require_tenant_key(principal: Annotated[Principal, Depends(require_member)]) -> Principal:
    if principal.speaker is not None:
        raise HTTPException(
            status.HTTP_403_FORBIDDEN,
            f"a speaker key only joins rooms as its speaker ({principal.speaker}); use a tenant's key",
        )
    return principal


def require_tenant(principal: Annotated[Principal, Depends(require_tenant_key)]) -> str:
    assert principal.tenant is not None
    return principal.tenant


Tenant = Annotated[str, Depends(require_tenant)]
Member = Annotated[Principal, Depends(require_member)]
TenantKey = Annotated[Principal, Depends(require_tenant_key)]
Admin = Annotated[Principal, Depends(require_admin)]
ServicesDep = Annotated[Services, Depends(services_of)]


def not_found(exc: NotFoundError) -> HTTPException:
    return HTTPException(status.HTTP_404_NOT_FOUND, str(exc.args[0]) if exc.args else "not found")


def http_error(exc: Exception) -> HTTPException:
    """The HTTP answer to a domain error of the service (:mod:`service.enrolment`, the store,
    the build runner); any other exception is not an answer and is re-raised by the caller."""
    headers = None
    if isinstance(exc, NotFoundError):
        return not_found(exc)
    if isinstance(exc, ConflictError):
        code = status.HTTP_409_CONFLICT
    elif isinstance(exc, UploadTooLargeError | QuotaExceededError):
        code = status.HTTP_413_CONTENT_TOO_LARGE
    elif isinstance(exc, TooManyUploadsError):
        code, headers = status.HTTP_429_TOO_MANY_REQUESTS, {"Retry-After": "10"}
    elif isinstance(exc, UploadTimeoutError):
        code = status.HTTP_408_REQUEST_TIMEOUT
    elif isinstance(exc, MalformedLengthError):
        code = status.HTTP_400_BAD_REQUEST
    elif isinstance(exc, UploadEmptyError | CorpusRejectedError):
        code = status.HTTP_422_UNPROCESSABLE_CONTENT
    elif isinstance(exc, CorpusGoneError):
        code = status.HTTP_410_GONE
    elif isinstance(exc, QueueFullError):
        code, headers = status.HTTP_503_SERVICE_UNAVAILABLE, {"Retry-After": "30"}
    else:
        raise TypeError(f"not a domain error: {type(exc).__name__}")
    return HTTPException(code, bounded_detail(str(exc)), headers=headers)


#: The longest ``detail`` an error answer carries (a name echoed from a hostile upload included).
MAX_DETAIL_CHARS = 2000


def bounded_detail(text: str) -> str:
    """``text`` cut to :data:`MAX_DETAIL_CHARS`, saying how much was left out."""
    if len(text) <= MAX_DETAIL_CHARS:
        return text
    return text[:MAX_DETAIL_CHARS] + f"... ({len(text) - MAX_DETAIL_CHARS} more characters)"


#: The domain errors :func:`http_error` answers.
DOMAIN_ERRORS = (
    NotFoundError,
    ConflictError,
    EnrolmentError,
    QueueFullError,
    QuotaExceededError,
    TooManyUploadsError,
)


def upload_limits(settings: ServiceSettings) -> UploadLimits:
    """The service's bounds of one enrolment upload."""
    return UploadLimits(
        max_upload_bytes=settings.max_upload_bytes,
        max_archive_members=settings.max_archive_members,
        max_unpacked_bytes=settings.max_unpacked_bytes,
        tenant_quota_bytes=settings.tenant_quota_mb << 20,
        max_uploads_in_progress=settings.max_uploads_per_tenant,
        idle_timeout_s=settings.upload_idle_timeout_s,
        time_limit_s=settings.upload_time_limit_s,
    )


def key_out(record: KeyRecord) -> schemas.Key:
    return schemas.Key(
        id=record.id,
        tenant=record.tenant,
        created_at=record.created_at,
        revoked_at=record.revoked_at,
        speaker=record.speaker,
        role=record.role,
    )


def job_out(job: JobRecord) -> schemas.Job:
    return schemas.Job(
        id=job.id,
        speaker=job.speaker,
        state=job.state,
        stage=job.stage,
        percent=job.percent,
        error=job.error,
        version_id=job.version_id,
        report=job.report,
        log=job.log,
        created_at=job.created_at,
        updated_at=job.updated_at,
        quality_override=None
        if job.override_reason is None
        else schemas.QualityOverride(reason=job.override_reason, overrides_job=job.overrides_job),
    )


def model_out(record: ModelRecord, current: str | None) -> schemas.Model:
    return schemas.Model(
        version_id=record.version_id,
        sha256=record.blob_sha256,
        size_bytes=record.size_bytes,
        created_at=record.created_at,
        current=record.version_id == current,
        job_id=record.job_id,
        report=record.report,
    )


#: The answers every authenticated route can give (declared in the OpenAPI document; the tests
#: validate every response they see against it).
COMMON_RESPONSES: dict[int | str, dict[str, Any]] = {
    400: {"model": schemas.Problem, "description": "the request body cannot be parsed"},
    401: {"model": schemas.Problem, "description": "no, or an unknown or revoked, API key"},
    403: {"model": schemas.Problem, "description": "the wrong kind of key for this route"},
    404: {"model": schemas.Problem, "description": "no such tenant, speaker, job or model"},
    409: {"model": schemas.Problem, "description": "conflicts with the current state"},
    422: {"model": schemas.ValidationProblem, "description": "invalid request or corpus"},
    503: {
        "model": schemas.Problem,
        "description": "the database is busy (locked longer than a request waits) or unavailable "
        "(Retry-After)",
    },
    507: {"model": schemas.Problem, "description": "the service's disk is full"},
}
