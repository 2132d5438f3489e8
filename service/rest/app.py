"""Builds the REST app (FastAPI) over one PlanningService; the servers (uvicorn) are started elsewhere."""

from __future__ import annotations

from fastapi import FastAPI

from comat_core.planning.service import PlanningService
from service.metrics import Metrics, metrics_for
from service.rest import errors, routes_health, routes_models, routes_plan
from service.rest.deps import AppOptions
from service.rest.middleware import RequestGuard, RequestTrace

DESCRIPTION = """Plans the next action of every agent of a multi-agent team with a COMAT model from the registry.

Errors are JSON bodies `{"error": {"code", "message", "field"}}`: unknown model 404, malformed request 422
(naming the field, e.g. `agents[0].observation`), body too large 413, queue full 429, deadline passed 504.
"""


def create_app(service: PlanningService, options: AppOptions | None = None, metrics: Metrics | None = None) -> FastAPI:
    """The FastAPI app: ``/v1/plan`` (and ``/plan``), the model endpoints, ``/healthz``, ``/readyz``, ``/metrics``."""
    from comat_core import __version__

    options = options or AppOptions()
    metrics = metrics or metrics_for(service)
    app = FastAPI(title="comat planning service", version=__version__, description=DESCRIPTION)
    app.state.service = service
    app.state.metrics = metrics
    app.state.options = options
    errors.install(app)
    app.include_router(routes_plan.router)
    app.include_router(routes_models.router)
    app.include_router(routes_health.router)
    app.add_middleware(RequestGuard, metrics=metrics, max_body_bytes=options.max_body_bytes)
    app.add_middleware(RequestTrace)  # outermost: the request id and span cover the whole request
    return app
