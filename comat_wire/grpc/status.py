"""comat's errors as gRPC statuses on the server, and back to comat's errors in clients (:mod:`comat_wire.errors`).

The status code is the table's; the details carry the message (which starts with the field, for example
``agents[0].observation: expected shape [12], got [11]``); trailing metadata ``comat-error`` holds the name of the
table's class the error is (a server-only subclass such as a full session table travels as ``QueueFull``) and
``comat-field`` its field.
"""

from __future__ import annotations

import grpc

from comat_wire.errors import TABLE, ComatError, InvalidRequest, error_named, make_error, row_of

FIELD_KEY = "comat-field"
ERROR_KEY = "comat-error"
_TRANSPORT = ("UNAVAILABLE", "INTERNAL")
"""Codes gRPC sends by itself (no server, a broken connection): never read as the table's errors."""


def status_of(exc: ComatError) -> tuple[grpc.StatusCode, str, tuple[tuple[str, str], ...]]:
    """The status code, details and trailing metadata that report ``exc``."""
    row = row_of(exc)
    code = grpc.StatusCode[row.grpc]
    metadata: tuple[tuple[str, str], ...] = ((ERROR_KEY, row.error.__name__),)  # the class a client knows
    field = getattr(exc, "field", None)
    if field:
        metadata += ((FIELD_KEY, str(field)),)
    return code, str(exc), metadata


def _metadata(err: grpc.RpcError) -> dict[str, str]:
    trailing = err.trailing_metadata() if isinstance(err, grpc.Call) else None
    return {str(k): str(v) for k, v in (trailing or ())}


def error_from_rpc(err: grpc.RpcError) -> Exception:
    """Client side: the comat error a failed RPC reports.

    A status the server sent names its error class in the metadata. Without it the status comes from gRPC
    itself, and the code decides: RESOURCE_EXHAUSTED (a message over the size limit) is an
    :class:`InvalidRequest`, DEADLINE_EXCEEDED (the call's own timeout) a DeadlineExceeded, a code of the table
    its error, and any other (UNAVAILABLE when no server listens) a ComatError that says the code.
    """
    code = err.code() if isinstance(err, grpc.Call) else grpc.StatusCode.UNKNOWN
    details = (err.details() if isinstance(err, grpc.Call) else None) or str(code)
    meta = _metadata(err)
    cls = error_named(meta.get(ERROR_KEY))
    if cls is not None:
        return make_error(cls, details, meta.get(FIELD_KEY))
    if code == grpc.StatusCode.RESOURCE_EXHAUSTED:
        return InvalidRequest(f"request: {details}", "request")
    by_code = next((row.error for row in TABLE if row.grpc == code.name and row.grpc not in _TRANSPORT), None)
    if by_code is not None:
        return make_error(by_code, details, meta.get(FIELD_KEY))
    return ComatError(f"{code.name}: {details}")
