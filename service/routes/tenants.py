"""Tenants and their API keys (the admin key)."""

from __future__ import annotations

import logging
import shutil

from fastapi import APIRouter, HTTPException, Request, status

from encoder.corpus import unpack_corpus_archive
from service import schemas
from service.jobs import QueueFullError
from service.routes.common import (
    COMMON_RESPONSES,
    Admin,
    JobId,
    KeyId,
    ServicesDep,
    TenantName,
    _job_out,
    _not_found,
)
from service.settings import ServiceSettings
from service.store import ConflictError, NotFoundError

log = logging.getLogger("facecodec.service.tenants")

router = APIRouter(prefix="/v1/tenants", tags=["tenants (admin)"], responses=COMMON_RESPONSES)

# -- admin: tenants and keys -------------------------------------------------------------------


@router.post("", status_code=201, response_model=schemas.Tenant)
def create_tenant(body: schemas.TenantCreate, _: Admin, services: ServicesDep) -> schemas.Tenant:
    try:
        record = services.store.tenants.create(body.name)
    except ConflictError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from None
    except ValueError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc)) from None
    return schemas.Tenant(name=record.name, created_at=record.created_at)


@router.get("", response_model=list[schemas.Tenant])
def list_tenants(_: Admin, services: ServicesDep) -> list[schemas.Tenant]:
    return [schemas.Tenant(name=t.name, created_at=t.created_at) for t in services.store.tenants.all()]


@router.post("/{tenant}/keys", status_code=201, response_model=schemas.KeyIssued)
def issue_key(tenant: TenantName, _: Admin, services: ServicesDep) -> schemas.KeyIssued:
    try:
        record, secret = services.store.tenants.issue_key(tenant)
    except NotFoundError as exc:
        raise _not_found(exc) from None
    return schemas.KeyIssued(id=record.id, tenant=record.tenant, key=secret, created_at=record.created_at)


@router.get("/{tenant}/keys", response_model=list[schemas.Key])
def list_keys(tenant: TenantName, _: Admin, services: ServicesDep) -> list[schemas.Key]:
    try:
        keys = services.store.tenants.keys(tenant)
    except NotFoundError as exc:
        raise _not_found(exc) from None
    return [
        schemas.Key(id=k.id, tenant=k.tenant, created_at=k.created_at, revoked_at=k.revoked_at) for k in keys
    ]


@router.delete("/{tenant}/keys/{key_id}", response_model=schemas.Key)
def revoke_key(tenant: TenantName, key_id: KeyId, _: Admin, services: ServicesDep) -> schemas.Key:
    try:
        k = services.store.tenants.revoke_key(tenant, key_id)
    except NotFoundError as exc:
        raise _not_found(exc) from None
    return schemas.Key(id=k.id, tenant=k.tenant, created_at=k.created_at, revoked_at=k.revoked_at)


# -- admin: overriding the quality gate ----------------------------------------------------------


@router.post(
    "/{tenant}/jobs/{job_id}/override",
    status_code=202,
    response_model=schemas.Job,
    responses={
        409: {"model": schemas.Problem, "description": "the job was not refused by the quality gate"},
        410: {"model": schemas.Problem, "description": "the refused job's corpus is no longer stored"},
        503: {"model": schemas.Problem, "description": "the build queue is full (Retry-After)"},
    },
)
def override_quality_refusal(
    tenant: TenantName,
    job_id: JobId,
    body: schemas.OverrideCreate,
    _: Admin,
    request: Request,
    services: ServicesDep,
) -> schemas.Job:
    """Build a corpus the quality gate refused, anyway: a new job on the same stored corpus whose
    build reports the gate's checks without enforcing them. The reason is kept with the job
    (``quality_override``) and in the model's metadata (``quality_override``: the reason and the
    refusals it overrode)."""
    store = services.store
    settings: ServiceSettings = request.app.state.settings
    try:
        refused = store.jobs.get(tenant, job_id)
    except NotFoundError as exc:
        raise _not_found(exc) from None
    if refused.state != "failed" or refused.stage != "quality check":
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"job {job_id} was not refused by the quality gate (it is {refused.state} at {refused.stage!r}); "
            "only a quality-gate refusal can be overridden",
        )
    archive = store.blobs.path(refused.corpus_sha256)
    if not archive.is_file():
        raise HTTPException(
            status.HTTP_410_GONE, f"the corpus of job {job_id} is no longer stored: upload it again"
        )
    reason = " ".join(body.reason.split())
    job = store.jobs.create(
        tenant,
        refused.speaker,
        refused.corpus_sha256,
        log_line=f"quality gate overridden by the administrator (job {job_id} was refused): {reason}",
        override_reason=reason,
        overrides_job=job_id,
    )
    job_dir = store.work_dir / job.id
    try:
        job_dir.mkdir()
        unpack_corpus_archive(
            archive,
            job_dir / "corpus",
            max_members=settings.max_archive_members,
            max_bytes=settings.max_unpacked_bytes,
            label="stored corpus",
        )
        services.runner.submit(job.id)
    except BaseException as exc:
        store.jobs.delete(job.id)
        shutil.rmtree(job_dir, ignore_errors=True)
        if isinstance(exc, QueueFullError):
            raise HTTPException(
                status.HTTP_503_SERVICE_UNAVAILABLE, str(exc), headers={"Retry-After": "30"}
            ) from None
        raise
    log.warning(
        "tenant %s: job %s overrides the quality refusal of job %s: %s", tenant, job.id, job_id, reason
    )
    return _job_out(store.jobs.get(tenant, job.id))
