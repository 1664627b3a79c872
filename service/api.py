"""The enrolment service's HTTP API (FastAPI), versioned under ``/v1``; see docs/service.md.

:func:`create_app` builds the app from :class:`~service.settings.ServiceSettings`; the store, the
build runner and the zenoh distributor start in the app's lifespan and stop with it.

Authentication: ``Authorization: Bearer <key>``. The admin key manages tenants and their keys
(``/v1/tenants``); a tenant key manages that tenant's speakers, enrolments, jobs and models and
can never see another tenant's (they answer 404, as if absent). No key or an unknown or revoked
key: 401; the wrong kind of key for an endpoint: 403.
"""

from __future__ import annotations

import errno
import re
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from functools import partial

import sqlalchemy as sa
from fastapi import FastAPI, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from service.builds import BuildLimits
from service.distribution import ModelDistributor
from service.docs_pages import add_docs
from service.event_streams import EventStreamLimiter
from service.http_protocol import HeaderLimits
from service.jobs import BuildRunner, Builds
from service.metrics import Metrics
from service.records import _disk_full
from service.request_log import RequestLog
from service.rooms import RoomKeyAuthority, room_secret
from service.routes import browser, jobs, models, ops, speakers, tenants
from service.routes import rooms as rooms_routes
from service.routes.common import Services, log
from service.settings import ServiceSettings
from service.storage.blobs import BlobStoreUnavailableError
from service.storage.objects import object_store_settings
from service.store import NotFoundError, Store, hash_key
from service.stores.rooms import RoomRows

__all__ = ["create_app"]


def create_app(settings: ServiceSettings) -> FastAPI:
    """The service as an ASGI app (run it with uvicorn, or ``facecodec-service``)."""
    metrics_registry = Metrics()
    app = FastAPI(
        title="facecodec enrolment service",
        version="1",
        summary="Enrol speakers: upload a capture corpus, build the speaker model, distribute it.",
        lifespan=partial(_lifespan, settings=settings, metrics_registry=metrics_registry),
        docs_url=None,  # served from local files below: FastAPI's defaults need a CDN
        redoc_url=None,
    )
    add_docs(app)
    app.state.settings = settings
    app.state.admin_key_hash = hash_key(settings.admin_key)
    app.state.metrics_key_hash = hash_key(settings.metrics_key or settings.admin_key)
    _add_handlers(app, metrics_registry)
    app.add_middleware(HeaderLimits)
    app.add_middleware(RequestLog)  # the outermost: every request's line, refused ones included
    for module in (tenants, speakers, jobs, models, rooms_routes, ops, browser):
        app.include_router(module.router)
    browser.add_page(app, settings.web_dir)
    return app


def build_limits(settings: ServiceSettings) -> BuildLimits:
    """The bounds of each build the service's settings give."""
    return BuildLimits(
        memory_mb=settings.build_memory_mb,
        time_limit_s=settings.build_time_limit_s,
        max_archive_members=settings.max_archive_members,
        max_unpacked_bytes=settings.max_unpacked_bytes,
    )


def _runner(settings: ServiceSettings, store: Store, finished: Callable[[str, str, float], None]) -> Builds:
    """The builds of ``settings.builds``: this process's threads, or the task queue."""
    if settings.builds == "queue":
        from service.build_queue import QueuedBuilds

        assert settings.database_url is not None  # ServiceSettings checks
        return QueuedBuilds(store, database_url=settings.database_url, queue_size=settings.queue_size)
    return BuildRunner(
        store,
        workers=settings.workers,
        queue_size=settings.queue_size,
        on_finished=finished,
        limits=build_limits(settings),
    )


@asynccontextmanager
async def _lifespan(
    app: FastAPI, *, settings: ServiceSettings, metrics_registry: Metrics
) -> AsyncIterator[None]:
    """The service's life: the store opened and cleaned after a crash, the build runner, the
    model distributor over zenoh, the room-key authority; all closed at the end."""
    where = settings.object_store_file
    objects = None if where is None else object_store_settings(where)
    store = Store(settings.data_dir, database_url=settings.database_url, object_store=objects)
    if settings.builds == "local":  # on the task queue, active jobs belong to the workers
        interrupted = store.jobs.fail_interrupted()
        if interrupted:
            log.warning("marked %d interrupted build(s) failed: %s", len(interrupted), ", ".join(interrupted))
    cleaned = store.collect_garbage()
    cleaned["expired_jobs"] = store.jobs.expire_finished(settings.retention_days * 86400.0)
    if any(cleaned.values()):
        log.info("start-up clean-up: %s", cleaned)

    def finished(job_id: str, state: str, seconds: float) -> None:
        metrics_registry.build(state, seconds)
        expired = store.jobs.expire_finished(settings.retention_days * 86400.0)
        if expired:
            log.info("retention: removed %d failed or cancelled job(s) and their corpora", expired)

    runner = _runner(settings, store, finished)
    distributor = None
    try:
        if settings.zenoh is not None:
            distributor = ModelDistributor(
                store, settings.zenoh, instance=settings.instance, metrics=metrics_registry
            )
            await run_in_threadpool(distributor.start)

        def vouched(tenant: str, speaker: str) -> str | None:
            try:
                return store.speakers.get(tenant, speaker).current_version
            except NotFoundError:
                return None

        rooms = RoomKeyAuthority(
            model_version_of=vouched,
            rows=RoomRows(store.db.engine),
            secret=room_secret(settings.room_key_file or settings.data_dir / "room-keys.secret"),
        )
        streams = EventStreamLimiter(
            per_tenant=settings.max_event_streams_per_tenant, total=settings.max_event_streams
        )
        app.state.services = Services(store, runner, metrics_registry, distributor, rooms, streams)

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


def _insufficient_storage(request: Request, exc: BaseException, reason: str) -> JSONResponse:
    # A full disk is the operator's problem, not the client's: 507, saying so; the request's own
    # files are removed by its handler (nothing half-written is kept).
    log.error("storage full: %s %s: %s", request.method, request.url.path, exc)
    return JSONResponse(
        status_code=507,
        content={
            "detail": f"insufficient storage ({reason}): the service's disk is full, so nothing new "
            "can be stored (deleting speakers still works); retry once space is freed"
        },
    )


async def storage_fault(request: Request, exc: OSError) -> JSONResponse:
    """``OSError`` out of a route: 507 for a full disk (or quota); 503 with ``Retry-After``
    when the object store does not answer; else re-raised (a 500)."""
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return _insufficient_storage(request, exc, exc.strerror or str(exc))
    if isinstance(exc, BlobStoreUnavailableError):
        log.error("object store unavailable: %s %s: %s", request.method, request.url.path, exc)
        return JSONResponse(
            status_code=503,
            headers={"Retry-After": "5"},
            content={"detail": "the blob store does not answer: retry in a moment"},
        )
    raise exc


async def database_fault(request: Request, exc: sa.exc.OperationalError) -> JSONResponse:
    """The database out of a route: 507 when its disk is full; 503 with ``Retry-After`` when it
    is locked (another process holds it longer than a request waits) or unreachable."""
    if _disk_full(exc):
        return _insufficient_storage(request, exc, "the database's disk is full")
    locked = "locked" in str(exc.orig)
    services = getattr(request.app.state, "services", None)
    if services is not None and not locked:
        services.rooms.database_unreachable()  # nobody could renew meanwhile
    log.error(
        "database %s: %s %s: %s",
        "locked" if locked else "unavailable",
        request.method,
        request.url.path,
        exc.orig,
    )
    return JSONResponse(
        status_code=503,
        headers={"Retry-After": "1" if locked else "5"},
        content={
            "detail": "the database is busy (locked by another process): retry in a moment"
            if locked
            else "the database is unavailable: retry in a moment"
        },
    )


_HTTP_METHODS = {"get", "put", "post", "delete", "options", "head", "patch", "trace"}


def allowed_methods(request: Request) -> list[str]:
    """The methods of every route whose path matches ``request``'s (Starlette's own 405 names
    only the first such route's), from the app's OpenAPI document (built once)."""
    table = getattr(request.app.state, "path_methods", None)
    if table is None:
        table = [
            (
                re.compile("^" + re.sub(r"\{[^/]+\}", "[^/]+", path) + "$"),
                {method.upper() for method in operations if method in _HTTP_METHODS},
            )
            for path, operations in request.app.openapi()["paths"].items()
        ]
        request.app.state.path_methods = table
    methods: set[str] = set()
    for pattern, allowed in table:
        if pattern.match(request.url.path):
            methods |= allowed
    if "GET" in methods:
        methods.add("HEAD")  # Starlette answers HEAD wherever it answers GET
    return sorted(methods)


async def http_answer(request: Request, exc: StarletteHTTPException) -> Response:
    """FastAPI's answer to an ``HTTPException``, a 405's ``Allow`` naming every method of the path."""
    if exc.status_code == 405:
        headers = {**(exc.headers or {}), "Allow": ", ".join(allowed_methods(request))}
        exc = StarletteHTTPException(405, exc.detail, headers=headers)
    return await http_exception_handler(request, exc)


def _add_handlers(app: FastAPI, metrics_registry: Metrics) -> None:
    """The request-counting middleware and the error handlers (storage full: 507; invalid
    requests: 422 without echoing the input)."""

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

    app.add_exception_handler(OSError, storage_fault)  # type: ignore[arg-type]
    app.add_exception_handler(sa.exc.OperationalError, database_fault)  # type: ignore[arg-type]
    app.add_exception_handler(StarletteHTTPException, http_answer)  # type: ignore[arg-type]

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
