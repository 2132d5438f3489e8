"""What the route handlers take from the app: the planning service and its metrics."""

from __future__ import annotations

from dataclasses import dataclass

from fastapi import Request

from comat_core.planning import PlanningService
from service.metrics import Metrics


@dataclass(frozen=True)
class AppOptions:
    """REST-side knobs (the planning knobs live in the service's ServiceConfig)."""

    default_model: str = "halfcheetah-medium"
    """The model /readyz waits for, and that a plan request without ``model`` uses."""
    max_body_bytes: int = 4 * 1024 * 1024
    """Bigger request bodies are refused with 413."""


def get_service(request: Request) -> PlanningService:
    service: PlanningService = request.app.state.service
    return service


def get_metrics(request: Request) -> Metrics:
    metrics: Metrics = request.app.state.metrics
    return metrics


def get_options(request: Request) -> AppOptions:
    options: AppOptions = request.app.state.options
    return options
