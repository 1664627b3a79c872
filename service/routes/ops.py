"""Operations: health and metrics."""

from __future__ import annotations

import shutil

from fastapi import APIRouter, Request, Response, status

from service import schemas
from service.metrics import CONTENT_TYPE
from service.routes.common import (
    ServicesDep,
    bearer_token,
    key_matches,
    log,
    unauthorized,
)
from service.settings import ServiceSettings

router = APIRouter(tags=["operations"])


@router.get(
    "/healthz",
    response_model=schemas.Health,
    response_model_exclude_none=True,
    responses={503: {"model": schemas.Health, "description": "degraded: problems says what"}},
)
def healthz(request: Request, response: Response, services: ServicesDep) -> schemas.Health:
    """Health: the database answers, the blob store is writable, there is free space (at least
    ``min_free_mb``), the build workers are alive; 503 when any is not. Anyone gets the status;
    the details (free space, queue, workers, ``problems``) only with the admin key."""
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
    blob_store = store.blobs.writable()
    if not blob_store:
        problems.append("the blob store is missing or not writable")
    workers = services.runner.alive_workers
    builds_problem = services.runner.health_problem()
    if builds_problem is not None:
        problems.append(builds_problem)
    if problems:
        response.status_code = status.HTTP_503_SERVICE_UNAVAILABLE
        log.warning("health: %s", "; ".join(problems))
    if not key_matches(bearer_token(request), request.app.state.admin_key_hash):
        return schemas.Health(status="degraded" if problems else "ok")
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


@router.get(
    "/metrics",
    response_class=Response,
    responses={
        200: {"content": {CONTENT_TYPE: {}}, "description": "Prometheus text exposition"},
        401: {"description": "no or a wrong bearer token"},
    },
)
def metrics(request: Request, services: ServicesDep) -> Response:
    """The Prometheus metrics; needs the metrics key (``--metrics-key-file``), else the admin key."""
    if not key_matches(bearer_token(request), request.app.state.metrics_key_hash):
        raise unauthorized("GET /metrics needs 'Authorization: Bearer <metrics key>'")
    return Response(services.metrics.render(), media_type=CONTENT_TYPE)
