"""Speaker models: listing, download, the current version."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Request, Response, status

from service import schemas
from service.distribution import MODEL_ENCODING
from service.records import AuditNote
from service.routes.common import (
    COMMON_RESPONSES,
    ServicesDep,
    SpeakerName,
    Tenant,
    TenantKey,
    Version,
    log,
    model_out,
    not_found,
    services_of,
)
from service.routes.speakers import changeable
from service.storage.blobs import CorruptBlobError
from service.store import NotFoundError

router = APIRouter(prefix="/v1", tags=["models"], responses=COMMON_RESPONSES)


@router.get("/speakers/{speaker}/models", response_model=list[schemas.Model])
def list_models(speaker: SpeakerName, tenant: Tenant, services: ServicesDep) -> list[schemas.Model]:
    store = services.store
    try:
        current = store.speakers.get(tenant, speaker).current_version
        return [model_out(m, current) for m in store.models.all(tenant, speaker)]
    except NotFoundError as exc:
        raise not_found(exc) from None


@router.get(
    "/speakers/{speaker}/models/{version}",
    response_class=Response,
    responses={
        200: {"content": {MODEL_ENCODING: {}}, "description": "the artifact"},
        304: {"description": "unchanged"},
        503: {"model": schemas.Problem, "description": "the model file is missing or corrupt (quarantined)"},
    },
)
def download_model(speaker: SpeakerName, version: Version, request: Request, tenant: Tenant) -> Response:
    """The artifact bytes; ``ETag`` is the version id, ``X-Content-SHA256`` the bytes' hash.
    ``If-None-Match`` with the current ETag answers 304."""
    store = services_of(request).store
    try:
        record = store.models.get(tenant, speaker, version)
    except NotFoundError as exc:
        raise not_found(exc) from None
    etag = f'"{record.version_id}"'
    headers = {
        "ETag": etag,
        "X-Content-SHA256": record.blob_sha256,
        "X-Model-Version": record.version_id,
        "Cache-Control": "private, no-cache"
        if version == "current"
        else "private, max-age=31536000, immutable",
    }
    wanted = [t.strip() for t in request.headers.get("if-none-match", "").split(",")]
    if etag in wanted or "*" in wanted:
        return Response(status_code=304, headers=headers)
    try:
        data = store.blobs.read(record.blob_sha256)
    except CorruptBlobError as exc:
        log.error("model %s of %s/%s: %s", record.version_id, tenant, speaker, exc)
        raise HTTPException(
            status.HTTP_503_SERVICE_UNAVAILABLE,
            "the stored model file is corrupt and was quarantined; rebuild the model or make another "
            "version current",
        ) from None
    except FileNotFoundError:
        log.error(
            "model %s of %s/%s: blob %s is missing", record.version_id, tenant, speaker, record.blob_sha256
        )
        raise HTTPException(
            status.HTTP_503_SERVICE_UNAVAILABLE, "the model file is missing from the store"
        ) from None
    headers["Content-Disposition"] = f'attachment; filename="{speaker}-{record.version_id[:12]}.fcmodel"'
    return Response(content=data, media_type=MODEL_ENCODING, headers=headers)


@router.put("/speakers/{speaker}/models/current", response_model=schemas.Speaker)
def set_current_model(
    speaker: SpeakerName, body: schemas.CurrentVersion, caller: TenantKey, services: ServicesDep
) -> schemas.Speaker:
    """Make a version current (a member's key: only for the speakers it created)."""
    changeable(services, caller, speaker)
    assert caller.tenant is not None
    try:
        s = services.store.models.set_current(
            caller.tenant, speaker, body.version_id, note=AuditNote(caller.actor, "current version set")
        )
    except NotFoundError as exc:
        raise not_found(exc) from None
    return schemas.Speaker(name=s.name, created_at=s.created_at, current_version=s.current_version)


# -- operations ----------------------------------------------------------------------------------
