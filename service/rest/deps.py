"""What the route handlers take from the app: the planning service, its metrics, the options, the token checks.

Every dependency is ``async`` (each only reads the app's state): FastAPI runs a plain ``def`` dependency in a
worker thread, so sync ones made every request cost a thread hop and grew the thread pool in bursts.
"""

from __future__ import annotations

from dataclasses import dataclass

from fastapi import HTTPException, Request

from comat_core.planning.service import PlanningService
from service.auth import bearer, is_token
from service.metrics import Metrics


@dataclass(frozen=True)
class AppOptions:
    """REST-side knobs (the planning knobs live in the service's ServiceConfig)."""

    default_model: str = "halfcheetah-medium"
    """The model /readyz waits for, and that a plan request without ``model`` uses."""
    max_body_bytes: int = 4 * 1024 * 1024
    """Bigger request bodies are refused with 413."""
    admin_token: str | None = None
    """Bearer token of the write routes (alias moves); None: those routes are disabled (403)."""
    api_token: str | None = None
    """Bearer token of the plan and model routes; None: they are open. Health and metrics stay open."""


def _check(request: Request, expected: str, what: str) -> None:  # cheap: runs on the event loop
    given = bearer(request.headers.get("authorization", ""))
    if not is_token(given, expected):
        raise HTTPException(401, f"{what}: send 'Authorization: Bearer <token>'"
                            + (" (this token is not it)" if given is not None else ""),
                            headers={"WWW-Authenticate": "Bearer"})


async def require_api(request: Request) -> None:
    """Plans and model reads: open unless the server has an API token."""
    token = _options(request).api_token
    if token:
        _check(request, token, "this server needs its API token")


async def require_admin(request: Request) -> None:
    """Writes: refused (403) unless the server has an admin token, and then only with it (401 otherwise)."""
    token = _options(request).admin_token
    if not token:
        raise HTTPException(403, "writes are disabled on this server: start comat-serve with --admin-token "
                            "(or COMAT_ADMIN_TOKEN) to allow them")
    _check(request, token, "writes need the admin token")


async def get_service(request: Request) -> PlanningService:
    service: PlanningService = request.app.state.service
    return service


async def get_metrics(request: Request) -> Metrics:
    metrics: Metrics = request.app.state.metrics
    return metrics


def _options(request: Request) -> AppOptions:
    options: AppOptions = request.app.state.options
    return options


async def get_options(request: Request) -> AppOptions:
    return _options(request)
