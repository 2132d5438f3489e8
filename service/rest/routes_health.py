"""Liveness, readiness and Prometheus metrics."""

from __future__ import annotations

import asyncio
from typing import Annotated

from fastapi import APIRouter, Depends
from fastapi.responses import JSONResponse, PlainTextResponse, Response

from comat_core.planning.service import PlanningService
from service.metrics import Metrics
from service.readiness import readiness
from service.rest.deps import AppOptions, get_metrics, get_options, get_service
from service.rest.schemas import HealthOut

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=HealthOut, summary="The process is up")
async def healthz() -> dict[str, str]:
    return {"status": "ok"}


@router.get("/readyz", response_model=HealthOut, responses={503: {"model": HealthOut}}, summary="Ready to plan")
async def readyz(
    service: Annotated[PlanningService, Depends(get_service)],
    options: Annotated[AppOptions, Depends(get_options)],
) -> JSONResponse:
    """Ready once the default model resolves and loads (loaded once, then cached) and the registry answers:
    ``ready``; ``degraded`` (still 200) while the blob store is unreachable but the default model is in memory;
    503 ``unavailable`` while the index is unreachable or the default model cannot load (``service/readiness.py``).
    ``registry`` names each store, reachable or not."""
    found = await asyncio.to_thread(readiness, service, options.default_model)
    return JSONResponse(found.to_json(), status_code=200 if found.ready else 503)


@router.get("/metrics", summary="Prometheus metrics (comat_ prefix, seconds)", response_class=PlainTextResponse,
            responses={200: {"content": {"text/plain": {}}, "description": "the Prometheus text format"}})
async def metrics(m: Annotated[Metrics, Depends(get_metrics)]) -> Response:
    data, content_type = m.render()
    return Response(data, media_type=content_type)
