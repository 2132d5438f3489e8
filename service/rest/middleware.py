"""ASGI middleware: refuse oversized bodies before the app parses them, stamp arrival, time every request."""

from __future__ import annotations

import json
import time
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.metrics import Metrics

DRAIN_FACTOR = 16


class RequestGuard:
    """Buffers a request body up to ``max_body_bytes`` (413 past it), records latency by route and status.

    The arrival time (``time.monotonic()``) is left in ``request.state.arrival`` so deadlines count from it.
    """

    def __init__(self, app: ASGIApp, metrics: Metrics, max_body_bytes: int) -> None:
        self.app, self.metrics, self.max_body_bytes = app, metrics, max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        arrival = time.monotonic()
        scope.setdefault("state", {})["arrival"] = arrival
        status = {"code": 500}

        async def send_timed(message: Message) -> None:
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
            await send(message)

        try:
            body = await self._read_body(scope, receive)
            if body is None:
                await self._too_large(send_timed)
                return
            await self.app(scope, self._replay(body, receive), send_timed)
        finally:
            route = scope.get("route")
            path = getattr(route, "path", None) or "unmatched"
            self.metrics.observe_request("rest", path, status["code"], time.monotonic() - arrival)

    async def _read_body(self, scope: Scope, receive: Receive) -> bytes | None:
        """The whole body, or None when it is over the limit.

        An oversized body is read on and dropped (up to ``DRAIN_FACTOR`` times the limit) so the client, still
        sending, gets to read the 413 instead of a reset connection.
        """
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] != "http.request":
                break
            chunk = message.get("body", b"")
            size += len(chunk)
            if size <= self.max_body_bytes:
                chunks.append(chunk)
            elif size > DRAIN_FACTOR * self.max_body_bytes:
                return None
            if not message.get("more_body", False):
                break
        return b"".join(chunks) if size <= self.max_body_bytes else None

    @staticmethod
    def _replay(body: bytes, receive: Receive) -> Receive:
        sent = False

        async def replay() -> Message:
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()  # after the body: wait for the disconnect as usual

        return replay

    async def _too_large(self, send: Send) -> None:
        self.metrics.error("rest", "payload_too_large")
        payload: dict[str, Any] = {
            "error": {
                "code": "payload_too_large",
                "message": f"request body over {self.max_body_bytes} bytes; send fewer agents or shorter histories",
                "field": None,
            }
        }
        data = json.dumps(payload).encode()
        headers = [
            (b"content-type", b"application/json"),
            (b"content-length", str(len(data)).encode()),
            (b"connection", b"close"),
        ]
        await send({"type": "http.response.start", "status": 413, "headers": headers})
        await send({"type": "http.response.body", "body": data})
