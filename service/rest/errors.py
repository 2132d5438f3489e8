"""REST errors: every refusal is a JSON body ``{"error": {"code", "message", "field"}}``.

comat's own errors take the status and code of the one table in :mod:`comat_wire.errors` (the gRPC servicer and
both clients read the same table). Refusals by the HTTP layer itself: pydantic validation 422
``invalid_request``, an unparseable body 400 ``bad_request``, a body over the limit 413 ``payload_too_large``,
an unknown route 404 ``not_found``, a wrong method 405 ``method_not_allowed``; anything unexpected 500
``internal``.

Field paths are written the way the planning service and the gRPC transport write them:
``agents[0].observation``, ``agents[1].history.actions``, ``planner.beam_width``.
"""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from comat_core.errors import ComatError
from comat_wire.errors import row_of

log = logging.getLogger(__name__)

HTTP_CODES = {400: "bad_request", 401: "unauthorized", 403: "forbidden", 404: "not_found",
              405: "method_not_allowed", 413: "payload_too_large", 422: "invalid_request"}


def status_of(exc: BaseException) -> tuple[int, str]:
    """The HTTP status and error code of ``exc`` (the table's row)."""
    row = row_of(exc)
    return row.http, row.code


def error_response(status: int, code: str, message: str, field: str | None = None) -> JSONResponse:
    """A JSON error body."""
    return JSONResponse({"error": {"code": code, "message": message, "field": field}}, status_code=status)


def _location(loc: tuple[Any, ...]) -> str:
    parts = list(loc[1:]) if loc and loc[0] in ("body", "path", "query") else list(loc)
    # pydantic names union branches in the path (e.g. 'list[list[float]]'); they are not fields
    out = ""
    for part in parts:
        if isinstance(part, int):
            out += f"[{part}]"
        elif not ("[" in part or part in ("int", "float")):
            out += f".{part}" if out else str(part)
    return out


def validation_message(exc: RequestValidationError) -> tuple[str, str | None]:
    """One message for a pydantic error list, and the field of its first error."""
    errors = exc.errors()
    if not errors:
        return "invalid request", None
    first = errors[0]
    field = _location(tuple(first.get("loc", ()))) or None
    message = f"{field or 'body'}: {first.get('msg', 'invalid value')}"
    if len(errors) > 1:
        message += f" (and {len(errors) - 1} more)"
    return message, field


def _count(request: Request, code: str) -> None:
    metrics = getattr(request.app.state, "metrics", None)
    if metrics is not None:
        metrics.error("rest", code)


def install(app: FastAPI) -> None:
    """Register the handlers that turn exceptions into the error table's JSON bodies (counted in metrics)."""

    async def on_comat_error(request: Request, exc: Exception) -> JSONResponse:
        status, code = status_of(exc)
        _count(request, code)
        if status >= 500 and code != "unavailable":
            log.error("request failed: %s", exc)
        return error_response(status, code, str(exc), getattr(exc, "field", None))

    async def on_validation_error(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, RequestValidationError)
        message, field = validation_message(exc)
        _count(request, "invalid_request")
        return error_response(422, "invalid_request", message, field)

    async def on_http_error(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, StarletteHTTPException)
        code = HTTP_CODES.get(exc.status_code, "http_error")
        _count(request, code)
        response = error_response(exc.status_code, code, str(exc.detail))
        response.headers.update(exc.headers or {})  # WWW-Authenticate of a 401, Allow of a 405
        return response

    async def on_unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unexpected error on %s", request.url.path)
        _count(request, "internal")
        return error_response(500, "internal", f"internal error: {type(exc).__name__}")

    app.add_exception_handler(ComatError, on_comat_error)
    app.add_exception_handler(RequestValidationError, on_validation_error)
    app.add_exception_handler(StarletteHTTPException, on_http_error)
    app.add_exception_handler(Exception, on_unexpected)
