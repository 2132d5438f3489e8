"""How the gRPC servicer reports comat's errors: the status table of :mod:`comat_wire.errors`, via
:mod:`comat_wire.grpc.status` (which clients read back)."""

from __future__ import annotations

from typing import NoReturn

import grpc

from comat_core.errors import ComatError
from comat_wire.grpc.status import status_of


async def abort(context: grpc.aio.ServicerContext, exc: ComatError) -> NoReturn:
    """End the RPC with the status that reports ``exc`` (raises, like ``context.abort``)."""
    code, details, metadata = status_of(exc)
    await context.abort(code, details, trailing_metadata=metadata)
    raise AssertionError("unreachable: context.abort raises")  # pragma: no cover
