"""ASGI middleware: give every request an id (and, with tracing on, a span), refuse oversized bodies before the
app parses them, stamp arrival, time every request."""

from __future__ import annotations

import json
import time
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from comat_core import tracing
from service.metrics import Metrics
from service.request_ids import REQUEST_ID_HEADER, request_id_of


class RequestTrace:
    """Gives every HTTP request an id: the client's ``X-Request-ID`` when it is a sane token, else a new one. The
    id is echoed in the response's ``X-Request-ID`` and carried by every span of the request
    (``comat.request_id``). With tracing on (``comat-serve --otel``) the request is a SERVER span named
    ``METHOD /route`` (``POST /v1/plan``) whose parent is the caller's W3C ``traceparent``, if it sent one."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = {k.decode("latin-1"): v.decode("latin-1") for k, v in scope.get("headers", [])}
        rid = request_id_of(headers.get(REQUEST_ID_HEADER))
        token = tracing.request_id.set(rid)
        status = {"code": 500}
        echoed = (REQUEST_ID_HEADER.encode(), rid.encode())

        async def send_with_id(message: Message) -> None:
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
                message = {**message, "headers": [*message.get("headers", []), echoed]}
            await send(message)

        method, path = scope.get("method", ""), scope.get("path", "")
        try:
            with tracing.span(f"{method} {path}", kind="server", parent=tracing.extract(headers),
                              **{"http.request.method": method, "url.path": path}) as opened:
                try:
                    await self.app(scope, receive, send_with_id)
                finally:
                    route = getattr(scope.get("route"), "path", None)
                    if opened is not None:
                        if route:
                            opened.update_name(f"{method} {route}")
                        tracing.annotate(opened, **{"http.route": route, "http.response.status_code": status["code"]})
                        if status["code"] >= 500:
                            tracing.failed(opened, f"HTTP {status['code']}")
        finally:
            tracing.request_id.reset(token)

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
