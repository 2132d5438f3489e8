"""Bearer tokens, read the same way from an HTTP ``Authorization`` header and from gRPC's ``authorization``
metadata."""

from __future__ import annotations

import hmac


def bearer(header: str) -> str | None:
    """The token of ``Bearer <token>`` (None for any other scheme or an empty token)."""
    scheme, _, token = header.partition(" ")
    return token.strip() if scheme.lower() == "bearer" and token.strip() else None


def is_token(given: str | None, expected: str) -> bool:
    """Whether ``given`` is ``expected``, compared in constant time."""
    return given is not None and hmac.compare_digest(given.encode(), expected.encode())
