"""Speakers and their enrolment uploads."""

from __future__ import annotations

import shutil
import uuid
from functools import partial

from fastapi import APIRouter, HTTPException, Request, Response, status
from fastapi.concurrency import run_in_threadpool
from starlette.requests import ClientDisconnect

from service import schemas
from service.enrolment import (
    Reservation,
    accept_upload,
    check_declared_length,
    receive_upload,
    reserve_upload,
)
from service.records import AuditNote
from service.routes.common import (
    ARCHIVE_TYPES,
    COMMON_RESPONSES,
    DOMAIN_ERRORS,
    KeyId,
    ServicesDep,
    SpeakerName,
    Tenant,
    TenantKey,
    http_error,
    job_out,
    key_out,
    log,
    not_found,
    upload_limits,
)
from service.store import ConflictError, NotFoundError

router = APIRouter(prefix="/v1", tags=["speakers"], responses=COMMON_RESPONSES)

# -- tenants: speakers, enrolments, jobs, models ------------------------------------------------


def changeable(services: ServicesDep, caller: TenantKey, speaker: str) -> None:
    """Refuse a change to ``speaker`` that ``caller`` may not make (404 when absent, 403 for a
    member's key that did not create it)."""
    assert caller.tenant is not None
    try:
        caller.may_change(services.store.speakers.get(caller.tenant, speaker))
    except NotFoundError as exc:
        raise not_found(exc) from None


@router.post("/speakers", status_code=201, response_model=schemas.Speaker)
def create_speaker(body: schemas.SpeakerCreate, caller: TenantKey, services: ServicesDep) -> schemas.Speaker:
    assert caller.tenant is not None
    try:
        s = services.store.speakers.create(
            caller.tenant, body.name, owner_key=caller.key_id, note=AuditNote(caller.actor, "speaker created")
        )
    except ConflictError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from None
    return schemas.Speaker(name=s.name, created_at=s.created_at, current_version=s.current_version)


@router.get("/speakers", response_model=list[schemas.Speaker])
def list_speakers(tenant: Tenant, services: ServicesDep) -> list[schemas.Speaker]:
    return [
        schemas.Speaker(name=s.name, created_at=s.created_at, current_version=s.current_version)
        for s in services.store.speakers.all(tenant)
    ]


@router.get("/speakers/{speaker}", response_model=schemas.Speaker)
def get_speaker(speaker: SpeakerName, tenant: Tenant, services: ServicesDep) -> schemas.Speaker:
    try:
        s = services.store.speakers.get(tenant, speaker)
    except NotFoundError as exc:
        raise not_found(exc) from None
    return schemas.Speaker(name=s.name, created_at=s.created_at, current_version=s.current_version)


@router.delete("/speakers/{speaker}", status_code=204)
def delete_speaker(speaker: SpeakerName, caller: TenantKey, services: ServicesDep) -> Response:
    """Erase the speaker, its corpora, models and jobs; nothing of it remains on disk."""
    store = services.store
    changeable(services, caller, speaker)
    tenant = caller.tenant
    assert tenant is not None
    try:
        for job in store.jobs.all(tenant, speaker):
            if not job.finished:
                services.runner.cancel(job.id)
        store.speakers.delete(tenant, speaker, actor=caller.actor)  # with its audit entry
    except NotFoundError as exc:
        raise not_found(exc) from None
    return Response(status_code=204)


# -- a speaker's own keys: the credentials of its encoder devices --------------------------------


@router.post("/speakers/{speaker}/keys", status_code=201, response_model=schemas.KeyIssued)
def issue_speaker_key(speaker: SpeakerName, caller: TenantKey, services: ServicesDep) -> schemas.KeyIssued:
    """A key of this speaker's own, for its encoder devices: it joins rooms only to send as
    this speaker (and replaces at once its own previous run there), and does nothing else.
    Shown once."""
    changeable(services, caller, speaker)
    tenant = caller.tenant
    assert tenant is not None
    try:
        record, secret = services.store.tenants.issue_key(
            tenant, speaker=speaker, note=AuditNote(caller.actor, "speaker key issued")
        )
    except NotFoundError as exc:
        raise not_found(exc) from None
    log.info("tenant %s: speaker key %s issued for %s", tenant, record.id, speaker)
    return schemas.KeyIssued(
        id=record.id, tenant=record.tenant, key=secret, created_at=record.created_at, speaker=speaker
    )


@router.get("/speakers/{speaker}/keys", response_model=list[schemas.Key])
def list_speaker_keys(speaker: SpeakerName, tenant: Tenant, services: ServicesDep) -> list[schemas.Key]:
    try:
        services.store.speakers.get(tenant, speaker)
        return [key_out(k) for k in services.store.tenants.keys(tenant, speaker=speaker)]
    except NotFoundError as exc:
        raise not_found(exc) from None


@router.delete("/speakers/{speaker}/keys/{key_id}", response_model=schemas.Key)
def revoke_speaker_key(
    speaker: SpeakerName, key_id: KeyId, caller: TenantKey, services: ServicesDep
) -> schemas.Key:
    """Revoke the key: refused from its next request on, and every room participant that
    joined with it is removed now (those rooms rotate)."""
    changeable(services, caller, speaker)
    tenant = caller.tenant
    assert tenant is not None
    try:
        record = services.store.tenants.revoke_key(
            tenant, key_id, speaker=speaker, note=AuditNote(caller.actor, "speaker key revoked")
        )
    except NotFoundError as exc:
        raise not_found(exc) from None
    expelled = services.rooms.expel(tenant, key_id)
    log.info(
        "tenant %s: speaker key %s of %s revoked (%d participants removed)", tenant, key_id, speaker, expelled
    )
    return key_out(record)


@router.post(
    "/speakers/{speaker}/enrolments",
    status_code=202,
    response_model=schemas.Job,
    responses={
        408: {"model": schemas.Problem, "description": "the body stalled or took too long"},
        413: {"model": schemas.Problem, "description": "too large, or beyond the tenant's quota"},
        429: {
            "model": schemas.Problem,
            "description": "the tenant has as many uploads in progress as it may (Retry-After)",
        },
        415: {"model": schemas.Problem, "description": "not a zip or tar content type"},
        503: {
            "model": schemas.Problem,
            "description": "the build queue is full, or the database is busy (Retry-After)",
        },
        507: {"model": schemas.Problem, "description": "the service's disk is full"},
    },
    openapi_extra={
        "requestBody": {
            "required": True,
            "description": "The enrolment corpus (docs/enrolment-corpus.md) as a zip or tar archive",
            "content": {t: {"schema": {"type": "string", "format": "binary"}} for t in sorted(ARCHIVE_TYPES)},
        }
    },
)
async def enrol(
    speaker: SpeakerName, request: Request, caller: TenantKey, services: ServicesDep
) -> schemas.Job:
    """Upload a corpus (streamed to disk, size-limited, validated before anything is kept) and
    start its model build; poll ``/v1/jobs/{id}`` or stream ``/v1/jobs/{id}/events``. A
    member's key enrols only the speakers it created."""
    await run_in_threadpool(changeable, services, caller, speaker)
    tenant = caller.tenant
    assert tenant is not None
    limits = upload_limits(request.app.state.settings)
    store = services.store
    media_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if media_type not in ARCHIVE_TYPES:
        raise HTTPException(
            status.HTTP_415_UNSUPPORTED_MEDIA_TYPE,
            f"Content-Type {media_type or 'missing'}: upload the corpus as one of {sorted(ARCHIVE_TYPES)}",
        )
    upload_dir = store.work_dir / f"upload-{uuid.uuid4().hex}"
    reservation: Reservation | None = None
    try:
        declared = request.headers.get("content-length")
        check_declared_length(declared, limit=limits.max_upload_bytes)
        reservation = await run_in_threadpool(
            partial(
                reserve_upload,
                store,
                tenant=tenant,
                speaker=speaker,
                declared_bytes=None if declared is None else int(declared),
                limits=limits,
            )
        )
        upload_id = reservation.id

        async def grow(nbytes: int) -> None:
            await run_in_threadpool(
                partial(store.uploads.grow, tenant, upload_id, nbytes, quota_bytes=limits.tenant_quota_bytes)
            )

        upload_dir.mkdir()
        archive = upload_dir / "corpus.archive"
        await receive_upload(
            request.stream(),
            archive,
            limits=limits,
            reserved_bytes=reservation.nbytes,
            grow=grow,
        )
        job = await run_in_threadpool(
            partial(
                accept_upload,
                store,
                services.runner,
                tenant=tenant,
                speaker=speaker,
                archive=archive,
                upload_dir=upload_dir,
                limits=limits,
                upload_id=upload_id,
                note=AuditNote(caller.actor, "enrolment accepted"),
            )
        )
    except DOMAIN_ERRORS as exc:
        raise http_error(exc) from None
    except ClientDisconnect:
        # The client went away mid-upload: nothing to answer, nothing kept, one line in the log.
        log.info("upload for %s/%s: the client disconnected before the body ended", tenant, speaker)
        raise HTTPException(
            status.HTTP_400_BAD_REQUEST, "the client disconnected during the upload"
        ) from None
    finally:
        shutil.rmtree(upload_dir, ignore_errors=True)
        if reservation is not None:
            await run_in_threadpool(store.uploads.release, reservation.id)
    return job_out(job)


@router.get("/audit", response_model=list[schemas.AuditEntry])
def audit_log(tenant: Tenant, services: ServicesDep, limit: int = 100) -> list[schemas.AuditEntry]:
    """The tenant's latest changes to its speakers, newest first: who (the key's id, or
    ``admin``) created, enrolled, made current or erased a speaker, issued or revoked its keys."""
    entries = services.store.audit.entries(tenant, limit=max(1, min(limit, 1000)))
    return [
        schemas.AuditEntry(at=e.at, actor=e.actor, action=e.action, speaker=e.speaker, detail=e.detail)
        for e in entries
    ]
