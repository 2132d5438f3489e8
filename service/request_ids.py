"""Request ids: every REST request and gRPC call gets one, the caller's own when it sends a sane one.

Over REST the id travels in the ``X-Request-ID`` header (echoed in the response), over gRPC in the
``x-request-id`` metadata (sent back as initial metadata); spans carry it as ``comat.request_id``.
"""

from __future__ import annotations

import re
import uuid

REQUEST_ID_HEADER = "x-request-id"
"""The header (REST) and metadata key (gRPC), lowercase as HTTP/2 and gRPC write it."""

_SANE = re.compile(r"[A-Za-z0-9._:-]{1,128}")


def request_id_of(given: str | None) -> str:
    """``given`` when it is 1 to 128 letters, digits or ``._:-`` (what a proxy or a client usually sends), else a
    new random id (32 hex digits): nothing else from a caller ends up in spans."""
    return given if given is not None and _SANE.fullmatch(given) else uuid.uuid4().hex
