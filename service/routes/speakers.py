"""Speakers and their enrolment uploads."""

from __future__ import annotations

import hashlib
import os
import shutil
import uuid
from functools import partial
from pathlib import Path

from fastapi import APIRouter, HTTPException, Request, Response, status
from fastapi.concurrency import run_in_threadpool

from encoder.corpus import CorpusError, unpack_corpus_archive
from service import schemas
from service.jobs import QueueFullError
from service.routes.common import (
    ARCHIVE_TYPES,
    COMMON_RESPONSES,
    Services,
    ServicesDep,
    SpeakerName,
    Tenant,
    _job_out,
    _not_found,
    _services,
)
from service.settings import ServiceSettings
from service.store import ConflictError, JobRecord, NotFoundError

router = APIRouter(prefix="/v1", tags=["speakers"], responses=COMMON_RESPONSES)

# -- tenants: speakers, enrolments, jobs, models ------------------------------------------------


@router.post("/speakers", status_code=201, response_model=schemas.Speaker)
def create_speaker(body: schemas.SpeakerCreate, tenant: Tenant, services: ServicesDep) -> schemas.Speaker:
    try:
        s = services.store.speakers.create(tenant, body.name)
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
        raise _not_found(exc) from None
    return schemas.Speaker(name=s.name, created_at=s.created_at, current_version=s.current_version)


@router.delete("/speakers/{speaker}", status_code=204)
def delete_speaker(speaker: SpeakerName, tenant: Tenant, services: ServicesDep) -> Response:
    """Erase the speaker, its corpora, models and jobs; nothing of it remains on disk."""
    store = services.store
    try:
        for job in store.jobs.all(tenant, speaker):
            if not job.finished:
                services.runner.cancel(job.id)
        store.speakers.delete(tenant, speaker)
    except NotFoundError as exc:
        raise _not_found(exc) from None
    return Response(status_code=204)


def _content_length(request: Request, limit: int) -> None:
    value = request.headers.get("content-length")
    if value is None:
        return
    if not value.isdigit():
        raise HTTPException(status.HTTP_400_BAD_REQUEST, f"Content-Length {value!r} is not a number")
    if int(value) > limit:
        raise HTTPException(
            status.HTTP_413_CONTENT_TOO_LARGE, f"the upload is {int(value)} bytes; the limit is {limit} bytes"
        )


@router.post(
    "/speakers/{speaker}/enrolments",
    status_code=202,
    response_model=schemas.Job,
    responses={
        413: {"model": schemas.Problem, "description": "too large, or beyond the tenant's quota"},
        415: {"model": schemas.Problem, "description": "not a zip or tar content type"},
        503: {"model": schemas.Problem, "description": "the build queue is full (Retry-After)"},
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
async def enrol(speaker: SpeakerName, request: Request, tenant: Tenant) -> schemas.Job:
    """Upload a corpus (streamed to disk, size-limited, validated before anything is kept) and
    start its model build; poll ``/v1/jobs/{id}`` or stream ``/v1/jobs/{id}/events``."""
    services = _services(request)
    settings: ServiceSettings = request.app.state.settings
    store = services.store
    media_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if media_type not in ARCHIVE_TYPES:
        raise HTTPException(
            status.HTTP_415_UNSUPPORTED_MEDIA_TYPE,
            f"Content-Type {media_type or 'missing'}: upload the corpus as one of {sorted(ARCHIVE_TYPES)}",
        )
    _content_length(request, settings.max_upload_bytes)
    try:
        await run_in_threadpool(store.speakers.get, tenant, speaker)
    except NotFoundError as exc:
        raise _not_found(exc) from None
    upload_dir = store.work_dir / f"upload-{uuid.uuid4().hex}"
    upload_dir.mkdir()
    try:
        archive = upload_dir / "corpus.archive"
        digest = hashlib.sha256()
        size = 0
        with open(archive, "wb") as out:
            async for chunk in request.stream():
                size += len(chunk)
                if size > settings.max_upload_bytes:
                    raise HTTPException(
                        status.HTTP_413_CONTENT_TOO_LARGE,
                        f"the upload exceeds the limit of {settings.max_upload_bytes} bytes",
                    )
                digest.update(chunk)
                out.write(chunk)
        if size == 0:
            raise HTTPException(
                status.HTTP_422_UNPROCESSABLE_CONTENT, "the upload is empty: send the corpus archive"
            )
        try:
            await run_in_threadpool(
                unpack_corpus_archive,
                archive,
                upload_dir / "corpus",
                max_members=settings.max_archive_members,
                max_bytes=settings.max_unpacked_bytes,
                label="corpus upload",
            )
        except CorpusError as exc:
            raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc)) from None
        job = await run_in_threadpool(
            partial(_accept_upload, quota=settings.tenant_quota_mb << 20),
            services,
            tenant,
            speaker,
            archive,
            upload_dir,
        )
    finally:
        shutil.rmtree(upload_dir, ignore_errors=True)
    return _job_out(job)


def _accept_upload(
    services: Services, tenant: str, speaker: str, archive: Path, upload_dir: Path, *, quota: int
) -> JobRecord:
    """Keep a validated upload: blob, job row, working directory, queue; undo all on failure."""
    store = services.store
    stored = store.tenant_bytes(tenant)
    if stored + archive.stat().st_size > quota:
        raise HTTPException(
            status.HTTP_413_CONTENT_TOO_LARGE,
            f"the tenant's storage quota of {quota >> 20} MB would be exceeded ({stored / 2**20:.1f} MB "
            f"stored, this corpus {archive.stat().st_size / 2**20:.1f} MB): delete speakers or models first",
        )
    with open(archive, "rb") as handle:
        corpus_sha = store.blobs.put_stream(handle, max_bytes=archive.stat().st_size)
    job: JobRecord | None = None
    try:
        accepted = f"corpus {corpus_sha} accepted ({archive.stat().st_size} bytes); queued"
        job = store.jobs.create(tenant, speaker, corpus_sha, log_line=accepted)
        job_dir = store.work_dir / job.id
        job_dir.mkdir()
        os.replace(upload_dir / "corpus", job_dir / "corpus")
        services.runner.submit(job.id)  # the job's first log line is written already
        return store.jobs.get(tenant, job.id)
    except BaseException as exc:
        if job is not None:
            store.jobs.delete(job.id)
            shutil.rmtree(store.work_dir / job.id, ignore_errors=True)
        store.discard_blob(corpus_sha)
        if isinstance(exc, NotFoundError):
            raise _not_found(exc) from None
        if isinstance(exc, QueueFullError):
            raise HTTPException(
                status.HTTP_503_SERVICE_UNAVAILABLE, str(exc), headers={"Retry-After": "30"}
            ) from None
        raise
