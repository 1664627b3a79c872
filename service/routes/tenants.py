"""Tenants and their API keys (the admin key)."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, status

from service import schemas
from service.routes.common import (
    COMMON_RESPONSES,
    Admin,
    KeyId,
    ServicesDep,
    TenantName,
    _not_found,
)
from service.store import ConflictError, NotFoundError

router = APIRouter(prefix="/v1/tenants", tags=["tenants (admin)"], responses=COMMON_RESPONSES)

# -- admin: tenants and keys -------------------------------------------------------------------


@router.post("", status_code=201, response_model=schemas.Tenant)
def create_tenant(body: schemas.TenantCreate, _: Admin, services: ServicesDep) -> schemas.Tenant:
    try:
        record = services.store.create_tenant(body.name)
    except ConflictError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from None
    except ValueError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc)) from None
    return schemas.Tenant(name=record.name, created_at=record.created_at)


@router.get("", response_model=list[schemas.Tenant])
def list_tenants(_: Admin, services: ServicesDep) -> list[schemas.Tenant]:
    return [schemas.Tenant(name=t.name, created_at=t.created_at) for t in services.store.list_tenants()]


@router.post("/{tenant}/keys", status_code=201, response_model=schemas.KeyIssued)
def issue_key(tenant: TenantName, _: Admin, services: ServicesDep) -> schemas.KeyIssued:
    try:
        record, secret = services.store.issue_key(tenant)
    except NotFoundError as exc:
        raise _not_found(exc) from None
    return schemas.KeyIssued(id=record.id, tenant=record.tenant, key=secret, created_at=record.created_at)


@router.get("/{tenant}/keys", response_model=list[schemas.Key])
def list_keys(tenant: TenantName, _: Admin, services: ServicesDep) -> list[schemas.Key]:
    try:
        keys = services.store.list_keys(tenant)
    except NotFoundError as exc:
        raise _not_found(exc) from None
    return [
        schemas.Key(id=k.id, tenant=k.tenant, created_at=k.created_at, revoked_at=k.revoked_at) for k in keys
    ]


@router.delete("/{tenant}/keys/{key_id}", response_model=schemas.Key)
def revoke_key(tenant: TenantName, key_id: KeyId, _: Admin, services: ServicesDep) -> schemas.Key:
    try:
        k = services.store.revoke_key(tenant, key_id)
    except NotFoundError as exc:
        raise _not_found(exc) from None
    return schemas.Key(id=k.id, tenant=k.tenant, created_at=k.created_at, revoked_at=k.revoked_at)
