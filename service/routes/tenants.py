"""Tenants and their API keys (the admin key)."""

from __future__ import annotations

import logging

from fastapi import APIRouter, HTTPException, status

from service import schemas
from service.enrolment import override_refusal
from service.routes.common import (
    COMMON_RESPONSES,
    DOMAIN_ERRORS,
    Admin,
    JobId,
    KeyId,
    ServicesDep,
    TenantName,
    http_error,
    job_out,
    key_out,
    not_found,
)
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
def issue_key(
    tenant: TenantName, _: Admin, services: ServicesDep, body: schemas.KeyCreate | None = None
) -> schemas.KeyIssued:
    """A tenant key: a manager's (the default: it changes any speaker of the tenant) or, with
    ``{"role": "member"}``, a member's (it changes only the speakers it creates)."""
    role = None if body is None or body.role == "manager" else body.role
    try:
        record, secret = services.store.tenants.issue_key(tenant, role=role)
    except NotFoundError as exc:
        raise not_found(exc) from None
    return schemas.KeyIssued(
        id=record.id, tenant=record.tenant, key=secret, created_at=record.created_at, role=role
    )


@router.get("/{tenant}/keys", response_model=list[schemas.Key])
def list_keys(tenant: TenantName, _: Admin, services: ServicesDep) -> list[schemas.Key]:
    try:
        keys = services.store.tenants.keys(tenant)
    except NotFoundError as exc:
        raise not_found(exc) from None
    return [key_out(k) for k in keys]


@router.delete("/{tenant}/keys/{key_id}", response_model=schemas.Key)
def revoke_key(tenant: TenantName, key_id: KeyId, _: Admin, services: ServicesDep) -> schemas.Key:
    try:
        k = services.store.tenants.revoke_key(tenant, key_id)
    except NotFoundError as exc:
        raise not_found(exc) from None
    services.rooms.expel(tenant, key_id)  # its room participants go now, not at their lease's end
    return key_out(k)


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
    services: ServicesDep,
) -> schemas.Job:
    """Build a corpus the quality gate refused, anyway: a new job on the same stored corpus whose
    build reports the gate's checks without enforcing them. The reason is kept with the job
    (``quality_override``) and in the model's metadata (``quality_override``: the reason and the
    refusals it overrode)."""
    try:
        job = override_refusal(
            services.store,
            services.runner,
            tenant=tenant,
            job_id=job_id,
            reason=body.reason,
        )
    except DOMAIN_ERRORS as exc:
        raise http_error(exc) from None
    log.warning(
        "tenant %s: job %s overrides the quality refusal of job %s: %s",
        *(tenant, job.id, job_id, job.override_reason),
    )

    return job_out(job)
