"""The gRPC error table: comat's errors to status codes on the server, and back to comat's errors in clients.

ModelNotFound -> NOT_FOUND, InvalidRequest -> INVALID_ARGUMENT, QueueFull (and a full session table) ->
RESOURCE_EXHAUSTED, DeadlineExceeded -> DEADLINE_EXCEEDED, SessionAborted -> ABORTED; any other ComatError is
INTERNAL. The status details carry the message (which starts with the field, for example
``agents[0].observation: expected shape [12], got [11]``); trailing metadata ``comat-field`` holds the field and
``comat-error`` the error's class name.
"""

from __future__ import annotations

from typing import NoReturn

import grpc

from comat_core.errors import ComatError, DeadlineExceeded, InvalidRequest, ModelNotFound, QueueFull
from service.grpc.sessions import SessionAborted

FIELD_KEY = "comat-field"
ERROR_KEY = "comat-error"

CODES: tuple[tuple[type[ComatError], grpc.StatusCode], ...] = (
    (ModelNotFound, grpc.StatusCode.NOT_FOUND),
    (InvalidRequest, grpc.StatusCode.INVALID_ARGUMENT),
    (QueueFull, grpc.StatusCode.RESOURCE_EXHAUSTED),
    (DeadlineExceeded, grpc.StatusCode.DEADLINE_EXCEEDED),
    (SessionAborted, grpc.StatusCode.ABORTED),
)
"""Server side: the first matching class decides the code."""


def status_of(exc: ComatError) -> tuple[grpc.StatusCode, str, tuple[tuple[str, str], ...]]:
    """The status code, details and trailing metadata that report ``exc``."""
    code = next((c for cls, c in CODES if isinstance(exc, cls)), grpc.StatusCode.INTERNAL)
    metadata: tuple[tuple[str, str], ...] = ((ERROR_KEY, type(exc).__name__),)
    field = getattr(exc, "field", None)
    if field:
        metadata += ((FIELD_KEY, str(field)),)
    return code, str(exc), metadata


async def abort(context: grpc.aio.ServicerContext, exc: ComatError) -> NoReturn:
    """End the RPC with the status that reports ``exc`` (raises, like ``context.abort``)."""
    code, details, metadata = status_of(exc)
    await context.abort(code, details, trailing_metadata=metadata)
    raise AssertionError("unreachable: context.abort raises")  # pragma: no cover


def _metadata(err: grpc.RpcError) -> dict[str, str]:
    trailing = err.trailing_metadata() if isinstance(err, grpc.Call) else None
    return {str(k): str(v) for k, v in (trailing or ())}


def error_from_rpc(err: grpc.RpcError) -> Exception:
    """Client side: the comat error a failed RPC reports (a ComatError for any code outside the table).

    RESOURCE_EXHAUSTED from the server's queue or session table is :class:`QueueFull`; the same code without
    comat's metadata comes from gRPC itself (a message over the size limit) and is :class:`InvalidRequest`.
    """
    code = err.code() if isinstance(err, grpc.Call) else grpc.StatusCode.UNKNOWN
    details = (err.details() if isinstance(err, grpc.Call) else None) or str(code)
    meta = _metadata(err)
    field = meta.get(FIELD_KEY)
    if code == grpc.StatusCode.NOT_FOUND:
        return ModelNotFound(details)
    if code == grpc.StatusCode.INVALID_ARGUMENT:
        return InvalidRequest(details, field)
    if code == grpc.StatusCode.RESOURCE_EXHAUSTED:
        if ERROR_KEY in meta:
            return QueueFull(details)
        return InvalidRequest(f"request: {details}", "request")
    if code == grpc.StatusCode.DEADLINE_EXCEEDED:
        return DeadlineExceeded(details)
    if code == grpc.StatusCode.ABORTED:
        return SessionAborted(details)
    return ComatError(f"{code.name}: {details}")
