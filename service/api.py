"""The enrolment service's HTTP API (FastAPI), versioned under ``/v1``; see docs/service.md.

:func:`create_app` builds the app from :class:`~service.settings.ServiceSettings`; the store, the
build runner and the zenoh distributor start in the app's lifespan and stop with it.

Authentication: ``Authorization: Bearer <key>``. The admin key manages tenants and their keys
(``/v1/tenants``); a tenant key manages that tenant's speakers, enrolments, jobs and models and
can never see another tenant's (they answer 404, as if absent). No key or an unknown or revoked
key: 401; the wrong kind of key for an endpoint: 403.
"""

from __future__ import annotations

import asyncio
import errno
import hashlib
import hmac
import json
import logging
import os
import shutil
import time
import uuid
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Depends, FastAPI, HTTPException, Request, Response, status
from fastapi import Path as PathParam
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, StreamingResponse

from encoder.corpus import CorpusError, unpack_corpus_archive
from service import schemas
from service.distribution import MODEL_ENCODING, ModelDistributor
from service.jobs import BuildRunner, QueueFullError
from service.metrics import CONTENT_TYPE, Metrics
from service.settings import ServiceSettings
from service.storage.blobs import CorruptBlobError
from service.store import ConflictError, JobRecord, ModelRecord, NotFoundError, Store, hash_key

__all__ = ["create_app"]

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
    """Who is calling: the admin (``tenant is None``) or a tenant."""

    tenant: str | None

    @property
    def is_admin(self) -> bool:
        return self.tenant is None


@dataclass(slots=True)
class Services:
    store: Store
    runner: BuildRunner
    metrics: Metrics
    distributor: ModelDistributor | None


def _services(request: Request) -> Services:
    services: Services = request.app.state.services
    return services


def _unauthorized(detail: str) -> HTTPException:
    return HTTPException(status.HTTP_401_UNAUTHORIZED, detail, headers={"WWW-Authenticate": "Bearer"})


def _principal(request: Request) -> Principal:
    header = request.headers.get("authorization")
    if not header:
        raise _unauthorized("missing Authorization: Bearer <API key>")
    scheme, _, token = header.partition(" ")
    if scheme.lower() != "bearer" or not token.strip():
        raise _unauthorized("the Authorization header must be 'Bearer <API key>'")
    token = token.strip()
    if hmac.compare_digest(hash_key(token), request.app.state.admin_key_hash):
        return Principal(tenant=None)
    tenant = _services(request).store.tenant_for_key(token)
    if tenant is None:
        raise _unauthorized("unknown or revoked API key")
    return Principal(tenant=tenant)


def _admin(principal: Annotated[Principal, Depends(_principal)]) -> Principal:
    if not principal.is_admin:
        raise HTTPException(status.HTTP_403_FORBIDDEN, "this endpoint needs the admin key")
    return principal


def _tenant(principal: Annotated[Principal, Depends(_principal)]) -> str:
    if principal.tenant is None:
        raise HTTPException(
            status.HTTP_403_FORBIDDEN,
            "the admin key manages tenants; use a tenant's key for speakers and models",
        )
    return principal.tenant


Tenant = Annotated[str, Depends(_tenant)]
Admin = Annotated[Principal, Depends(_admin)]
ServicesDep = Annotated[Services, Depends(_services)]


def _not_found(exc: NotFoundError) -> HTTPException:
    return HTTPException(status.HTTP_404_NOT_FOUND, str(exc.args[0]) if exc.args else "not found")


def _job_out(job: JobRecord) -> schemas.Job:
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
    )


def _model_out(record: ModelRecord, current: str | None) -> schemas.Model:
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
}

# -- admin: tenants and keys -------------------------------------------------------------------
admin = APIRouter(prefix="/v1/tenants", tags=["tenants (admin)"], responses=COMMON_RESPONSES)


@admin.post("", status_code=201, response_model=schemas.Tenant)
def create_tenant(body: schemas.TenantCreate, _: Admin, services: ServicesDep) -> schemas.Tenant:
    try:
        record = services.store.create_tenant(body.name)
    except ConflictError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from None
    except ValueError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc)) from None
    return schemas.Tenant(name=record.name, created_at=record.created_at)


@admin.get("", response_model=list[schemas.Tenant])
def list_tenants(_: Admin, services: ServicesDep) -> list[schemas.Tenant]:
    return [schemas.Tenant(name=t.name, created_at=t.created_at) for t in services.store.list_tenants()]


@admin.post("/{tenant}/keys", status_code=201, response_model=schemas.KeyIssued)
def issue_key(tenant: TenantName, _: Admin, services: ServicesDep) -> schemas.KeyIssued:
    try:
        record, secret = services.store.issue_key(tenant)
    except NotFoundError as exc:
        raise _not_found(exc) from None
    return schemas.KeyIssued(id=record.id, tenant=record.tenant, key=secret, created_at=record.created_at)


@admin.get("/{tenant}/keys", response_model=list[schemas.Key])
def list_keys(tenant: TenantName, _: Admin, services: ServicesDep) -> list[schemas.Key]:
    try:
        keys = services.store.list_keys(tenant)
    except NotFoundError as exc:
        raise _not_found(exc) from None
    return [
        schemas.Key(id=k.id, tenant=k.tenant, created_at=k.created_at, revoked_at=k.revoked_at) for k in keys
    ]


@admin.delete("/{tenant}/keys/{key_id}", response_model=schemas.Key)
def revoke_key(tenant: TenantName, key_id: KeyId, _: Admin, services: ServicesDep) -> schemas.Key:
    try:
        k = services.store.revoke_key(tenant, key_id)
    except NotFoundError as exc:
        raise _not_found(exc) from None
    return schemas.Key(id=k.id, tenant=k.tenant, created_at=k.created_at, revoked_at=k.revoked_at)


# -- tenants: speakers, enrolments, jobs, models ------------------------------------------------
v1 = APIRouter(prefix="/v1", tags=["speakers"], responses=COMMON_RESPONSES)


@v1.post("/speakers", status_code=201, response_model=schemas.Speaker)
def create_speaker(body: schemas.SpeakerCreate, tenant: Tenant, services: ServicesDep) -> schemas.Speaker:
    try:
        s = services.store.create_speaker(tenant, body.name)
    except ConflictError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from None
    return schemas.Speaker(name=s.name, created_at=s.created_at, current_version=s.current_version)


@v1.get("/speakers", response_model=list[schemas.Speaker])
def list_speakers(tenant: Tenant, services: ServicesDep) -> list[schemas.Speaker]:
    return [
        schemas.Speaker(name=s.name, created_at=s.created_at, current_version=s.current_version)
        for s in services.store.list_speakers(tenant)
    ]


@v1.get("/speakers/{speaker}", response_model=schemas.Speaker)
def get_speaker(speaker: SpeakerName, tenant: Tenant, services: ServicesDep) -> schemas.Speaker:
    try:
        s = services.store.get_speaker(tenant, speaker)
    except NotFoundError as exc:
        raise _not_found(exc) from None
    return schemas.Speaker(name=s.name, created_at=s.created_at, current_version=s.current_version)


@v1.delete("/speakers/{speaker}", status_code=204)
def delete_speaker(speaker: SpeakerName, tenant: Tenant, services: ServicesDep) -> Response:
    """Erase the speaker, its corpora, models and jobs; nothing of it remains on disk."""
    store = services.store
    try:
        for job in store.list_jobs(tenant, speaker):
            if not job.finished:
                services.runner.cancel(job.id)
        store.delete_speaker(tenant, speaker)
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


@v1.post(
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
        await run_in_threadpool(store.get_speaker, tenant, speaker)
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
        job = store.create_job(tenant, speaker, corpus_sha, log_line=accepted)
        job_dir = store.work_dir / job.id
        job_dir.mkdir()
        os.replace(upload_dir / "corpus", job_dir / "corpus")
        services.runner.submit(job.id)  # the job's first log line is written already
        return store.get_job(tenant, job.id)
    except BaseException as exc:
        if job is not None:
            store.delete_job(job.id)
            shutil.rmtree(store.work_dir / job.id, ignore_errors=True)
        store.discard_blob(corpus_sha)
        if isinstance(exc, NotFoundError):
            raise _not_found(exc) from None
        if isinstance(exc, QueueFullError):
            raise HTTPException(
                status.HTTP_503_SERVICE_UNAVAILABLE, str(exc), headers={"Retry-After": "30"}
            ) from None
        raise


@v1.get("/speakers/{speaker}/jobs", response_model=list[schemas.Job])
def list_jobs(speaker: SpeakerName, tenant: Tenant, services: ServicesDep) -> list[schemas.Job]:
    try:
        return [_job_out(j) for j in services.store.list_jobs(tenant, speaker)]
    except NotFoundError as exc:
        raise _not_found(exc) from None


@v1.get("/jobs/{job_id}", response_model=schemas.Job)
def get_job(job_id: JobId, tenant: Tenant, services: ServicesDep) -> schemas.Job:
    try:
        return _job_out(services.store.get_job(tenant, job_id))
    except NotFoundError as exc:
        raise _not_found(exc) from None


@v1.post("/jobs/{job_id}/cancel", response_model=schemas.Job)
def cancel_job(job_id: JobId, tenant: Tenant, services: ServicesDep) -> schemas.Job:
    store = services.store
    try:
        job = store.get_job(tenant, job_id)
    except NotFoundError as exc:
        raise _not_found(exc) from None
    if job.finished:
        raise HTTPException(status.HTTP_409_CONFLICT, f"job {job_id} has already {job.state}")
    services.runner.cancel(job_id)
    return _job_out(store.get_job(tenant, job_id))


@v1.get(
    "/jobs/{job_id}/events",
    response_class=StreamingResponse,
    responses={200: {"content": {"text/event-stream": {}}, "description": "progress events"}},
)
async def job_events(job_id: JobId, request: Request, tenant: Tenant) -> StreamingResponse:
    """Server-sent events: ``progress`` whenever the job changes, then ``end`` when it finishes
    (or ``gone`` if it is deleted). Bounded: the stream closes after an hour in any case."""
    store = _services(request).store
    try:
        first = await run_in_threadpool(store.get_job, tenant, job_id)
    except NotFoundError as exc:
        raise _not_found(exc) from None

    async def events() -> AsyncIterator[str]:
        last: dict[str, Any] | None = None
        job: JobRecord | None = first
        started = beat = time.monotonic()
        while time.monotonic() - started < SSE_MAX_S:
            if job is None:
                yield "event: gone\ndata: {}\n\n"
                return
            payload = {
                "id": job.id,
                "state": job.state,
                "stage": job.stage,
                "percent": job.percent,
                "error": job.error,
            }
            if payload != last:
                yield f"event: progress\ndata: {json.dumps(payload)}\n\n"
                last = payload
            if job.finished:
                yield f"event: end\ndata: {json.dumps(payload)}\n\n"
                return
            if time.monotonic() - beat > SSE_HEARTBEAT_S:
                yield ": keep-alive\n\n"
                beat = time.monotonic()
            if await request.is_disconnected():
                return
            await asyncio.sleep(SSE_POLL_S)
            job = await run_in_threadpool(store.job_by_id, job_id)

    return StreamingResponse(events(), media_type="text/event-stream", headers={"Cache-Control": "no-cache"})


@v1.get("/speakers/{speaker}/models", response_model=list[schemas.Model])
def list_models(speaker: SpeakerName, tenant: Tenant, services: ServicesDep) -> list[schemas.Model]:
    store = services.store
    try:
        current = store.get_speaker(tenant, speaker).current_version
        return [_model_out(m, current) for m in store.list_models(tenant, speaker)]
    except NotFoundError as exc:
        raise _not_found(exc) from None


@v1.get(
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
    store = _services(request).store
    try:
        record = store.get_model(tenant, speaker, version)
    except NotFoundError as exc:
        raise _not_found(exc) from None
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


@v1.put("/speakers/{speaker}/models/current", response_model=schemas.Speaker)
def set_current_model(
    speaker: SpeakerName, body: schemas.CurrentVersion, tenant: Tenant, services: ServicesDep
) -> schemas.Speaker:
    try:
        s = services.store.set_current(tenant, speaker, body.version_id)
    except NotFoundError as exc:
        raise _not_found(exc) from None
    return schemas.Speaker(name=s.name, created_at=s.created_at, current_version=s.current_version)


# -- operations ----------------------------------------------------------------------------------
ops = APIRouter(tags=["operations"])


@ops.get(
    "/healthz",
    response_model=schemas.Health,
    responses={503: {"model": schemas.Health, "description": "degraded: problems says what"}},
)
def healthz(request: Request, response: Response, services: ServicesDep) -> schemas.Health:
    """Health: the database answers, the blob store is writable, there is free space (at least
    ``min_free_mb``), the build workers are alive. 503 when any is not, with ``problems``."""
    settings: ServiceSettings = request.app.state.settings
    store = services.store
    problems = []
    try:
        store.counts()
        database = True
    except Exception:  # the health check reports the database as down rather than failing
        log.exception("health check: database")
        database = False
        problems.append("the database does not answer")
    free_mb = shutil.disk_usage(store.data_dir).free / (1 << 20)
    if free_mb < settings.min_free_mb:
        problems.append(f"free space {free_mb:.1f} MB is below {settings.min_free_mb} MB")
    blob_store = store.blobs.root.is_dir() and os.access(store.blobs.root, os.W_OK)
    if not blob_store:
        problems.append("the blob store is missing or not writable")
    workers = services.runner.alive_workers
    if workers < settings.workers:
        problems.append(f"{settings.workers - workers} of {settings.workers} build workers are dead")
    if problems:
        response.status_code = status.HTTP_503_SERVICE_UNAVAILABLE
    return schemas.Health(
        status="degraded" if problems else "ok",
        database=database,
        zenoh=services.distributor is not None,
        queued_builds=services.runner.queued,
        free_mb=round(free_mb, 1),
        blob_store=blob_store,
        build_workers=workers,
        problems=problems,
    )


@ops.get(
    "/metrics",
    response_class=Response,
    responses={
        200: {"content": {CONTENT_TYPE: {}}, "description": "Prometheus text exposition"},
        401: {"description": "no or a wrong bearer token"},
    },
)
def metrics(request: Request, services: ServicesDep) -> Response:
    """The Prometheus metrics; needs the metrics key (``--metrics-key-file``), else the admin key."""
    header = request.headers.get("authorization", "")
    scheme, _, token = header.partition(" ")
    expected = request.app.state.metrics_key_hash
    if scheme.lower() != "bearer" or not hmac.compare_digest(hash_key(token.strip()), expected):
        raise _unauthorized("GET /metrics needs 'Authorization: Bearer <metrics key>'")
    return Response(services.metrics.render(), media_type=CONTENT_TYPE)


def create_app(settings: ServiceSettings) -> FastAPI:
    """The service as an ASGI app (run it with uvicorn, or ``facecodec-service``)."""
    metrics_registry = Metrics()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        store = Store(settings.data_dir, database_url=settings.database_url)
        interrupted = store.fail_interrupted_jobs()
        if interrupted:
            log.warning("marked %d interrupted build(s) failed: %s", len(interrupted), ", ".join(interrupted))
        cleaned = store.collect_garbage()
        cleaned["expired_jobs"] = store.expire_finished_jobs(settings.retention_days * 86400.0)
        if any(cleaned.values()):
            log.info("start-up clean-up: %s", cleaned)

        def finished(job_id: str, state: str, seconds: float) -> None:
            metrics_registry.build(state, seconds)
            expired = store.expire_finished_jobs(settings.retention_days * 86400.0)
            if expired:
                log.info("retention: removed %d failed or cancelled job(s) and their corpora", expired)

        runner = BuildRunner(
            store,
            workers=settings.workers,
            queue_size=settings.queue_size,
            on_finished=finished,
            memory_mb=settings.build_memory_mb,
            time_limit_s=settings.build_time_limit_s,
        )
        distributor = None
        try:
            if settings.zenoh is not None:
                distributor = ModelDistributor(
                    store, settings.zenoh, instance=settings.instance, metrics=metrics_registry
                )
                await run_in_threadpool(distributor.start)
            app.state.services = Services(store, runner, metrics_registry, distributor)

            def gauges() -> dict[str, float]:
                values = {f"{k}": float(v) for k, v in store.counts().items()}
                values["build_queue_length"] = float(runner.queued)
                return values

            metrics_registry.set_gauges(gauges)
            yield
        finally:
            if distributor is not None:
                await run_in_threadpool(distributor.close)
            await run_in_threadpool(runner.close)
            store.close()

    app = FastAPI(
        title="facecodec enrolment service",
        version="1",
        summary="Enrol speakers: upload a capture corpus, build the speaker model, distribute it.",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.admin_key_hash = hash_key(settings.admin_key)
    app.state.metrics_key_hash = hash_key(settings.metrics_key or settings.admin_key)

    @app.middleware("http")
    async def count_requests(
        request: Request, call_next: Callable[[Request], Awaitable[Response]]
    ) -> Response:
        started = time.perf_counter()
        try:
            response = await call_next(request)
        except Exception:
            template = getattr(request.scope.get("route"), "path", "unmatched")
            metrics_registry.request(request.method, template, 500, time.perf_counter() - started)
            raise
        template = getattr(request.scope.get("route"), "path", "unmatched")
        metrics_registry.request(
            request.method, template, response.status_code, time.perf_counter() - started
        )
        return response

    @app.exception_handler(OSError)
    async def storage_fault(request: Request, exc: OSError) -> JSONResponse:
        # A full disk is the operator's problem, not the client's: 507, saying so; the request's
        # own files are removed by its handler (nothing half-written is kept).
        if exc.errno in (errno.ENOSPC, errno.EDQUOT):
            log.error("storage full: %s %s: %s", request.method, request.url.path, exc)
            return JSONResponse(
                status_code=507,
                content={
                    "detail": f"insufficient storage ({exc.strerror or exc}): the service's disk is full, "
                    "so nothing new can be stored (deleting speakers still works); retry once space is freed"
                },
            )
        raise exc

    @app.exception_handler(RequestValidationError)
    async def invalid_request(request: Request, exc: RequestValidationError) -> JSONResponse:
        # FastAPI's own handler echoes the offending input, and fails (500) when that input is
        # bytes that are not UTF-8 (found by tests/service/test_fuzz.py). Say where and what
        # is wrong, without echoing the input.
        errors = [
            {
                "loc": [str(part) for part in e.get("loc", ())],
                "msg": str(e.get("msg", "")),
                "type": str(e.get("type", "")),
            }
            for e in exc.errors()
        ]
        detail = "; ".join(f"{'.'.join(e['loc'])}: {e['msg']}" for e in errors) or "invalid request"
        return JSONResponse(status_code=422, content={"detail": detail, "errors": errors})

    app.include_router(admin)
    app.include_router(v1)
    app.include_router(ops)
    return app
