"""Build jobs: state, cancellation, progress events."""

from __future__ import annotations

import asyncio
import json
import time
import weakref
from collections.abc import AsyncIterator
from typing import Any

from fastapi import APIRouter, HTTPException, Request, status
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import StreamingResponse

from service import schemas
from service.event_streams import TooManyStreamsError
from service.routes.common import (
    COMMON_RESPONSES,
    SSE_HEARTBEAT_S,
    SSE_MAX_S,
    SSE_POLL_S,
    JobId,
    ServicesDep,
    SpeakerName,
    Tenant,
    job_out,
    not_found,
    services_of,
)
from service.store import JobRecord, NotFoundError

router = APIRouter(prefix="/v1", tags=["jobs"], responses=COMMON_RESPONSES)


@router.get("/speakers/{speaker}/jobs", response_model=list[schemas.Job])
def list_jobs(speaker: SpeakerName, tenant: Tenant, services: ServicesDep) -> list[schemas.Job]:
    try:
        return [job_out(j) for j in services.store.jobs.all(tenant, speaker)]
    except NotFoundError as exc:
        raise not_found(exc) from None


@router.get("/jobs/{job_id}", response_model=schemas.Job)
def get_job(job_id: JobId, tenant: Tenant, services: ServicesDep) -> schemas.Job:
    try:
        return job_out(services.store.jobs.get(tenant, job_id))
    except NotFoundError as exc:
        raise not_found(exc) from None


@router.post("/jobs/{job_id}/cancel", response_model=schemas.Job)
def cancel_job(job_id: JobId, tenant: Tenant, services: ServicesDep) -> schemas.Job:
    store = services.store
    try:
        job = store.jobs.get(tenant, job_id)
    except NotFoundError as exc:
        raise not_found(exc) from None
    if job.finished:
        raise HTTPException(status.HTTP_409_CONFLICT, f"job {job_id} has already {job.state}")
    services.runner.cancel(job_id)
    return job_out(store.jobs.get(tenant, job_id))


@router.get(
    "/jobs/{job_id}/events",
    response_class=StreamingResponse,
    responses={
        200: {"content": {"text/event-stream": {}}, "description": "progress events"},
        429: {"model": schemas.Problem, "description": "the tenant has as many streams open as it may"},
    },
)
async def job_events(job_id: JobId, request: Request, tenant: Tenant) -> StreamingResponse:
    """Server-sent events: ``progress`` whenever the job changes, then ``end`` when it finishes
    (or ``gone`` if it is deleted). Bounded: the stream closes after an hour in any case, and a
    tenant has at most ``--max-event-streams`` open at once (beyond: 429)."""
    services = services_of(request)
    store = services.store
    try:
        first = await run_in_threadpool(store.jobs.get, tenant, job_id)
    except NotFoundError as exc:
        raise not_found(exc) from None
    try:
        slot = services.event_streams.acquire(tenant)
    except TooManyStreamsError as exc:
        raise HTTPException(
            status.HTTP_429_TOO_MANY_REQUESTS, str(exc), headers={"Retry-After": "30"}
        ) from None

    async def events() -> AsyncIterator[str]:
        try:
            async for event in job_progress():
                yield event
        finally:
            slot.release()

    async def job_progress() -> AsyncIterator[str]:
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
            job = await run_in_threadpool(store.jobs.by_id, job_id)

    stream = events()
    weakref.finalize(stream, slot.release)  # a stream never iterated (the client left first)
    return StreamingResponse(stream, media_type="text/event-stream", headers={"Cache-Control": "no-cache"})
