"""Spans of a plan's way through the service: off, and free, unless asked for.

The planning service and both servers wrap their steps in :func:`span` (``with tracing.span("comat.plan",
model=ref):``). Until :func:`enable` hands this module an OpenTelemetry tracer provider (``comat-serve --otel``
does, :mod:`service.otel`), :func:`span` yields None and does nothing else: opentelemetry is never imported, so
the core runs exactly as it does without the ``otel`` extra installed.

Every span carries the request id the transport assigned (:data:`request_id`, a context variable, which
``asyncio.to_thread`` carries into the thread a request is submitted from) as ``comat.request_id``. Work timed
on another thread (a request's wait in its batch queue and the planner call that served it) is recorded after
the fact with its own start and end by :func:`record`, under the parent :func:`current` captured.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from contextvars import ContextVar
from typing import Any

REQUEST_ID = "comat.request_id"
"""The attribute every span carries the request id in."""

request_id: ContextVar[str | None] = ContextVar("comat_request_id", default=None)
"""The id of the request being served (set by the REST middleware and the gRPC interceptor)."""

_tracer: Any = None


def enabled() -> bool:
    """Whether spans are recorded."""
    return _tracer is not None


def enable(provider: Any) -> None:
    """Record spans through ``provider`` (an ``opentelemetry.sdk.trace.TracerProvider``, or any provider)."""
    global _tracer
    from comat_core import __version__

    _tracer = provider.get_tracer("comat", __version__)


def disable() -> None:
    """Stop recording spans (the provider is left as it is)."""
    global _tracer
    _tracer = None


def _named(attributes: dict[str, Any]) -> dict[str, Any]:
    return {f"comat.{k}" if "." not in k else k: v for k, v in attributes.items() if v is not None}


def _attributes(attributes: dict[str, Any], rid: str | None = None) -> dict[str, Any]:
    out = _named(attributes)
    rid = rid if rid is not None else request_id.get()
    if rid is not None:
        out[REQUEST_ID] = rid
    return out


def _kind(kind: str) -> Any:
    from opentelemetry.trace import SpanKind

    return {"server": SpanKind.SERVER, "client": SpanKind.CLIENT, "internal": SpanKind.INTERNAL}[kind]


@contextlib.contextmanager
def span(name: str, *, kind: str = "internal", parent: Any = None, **attributes: Any) -> Iterator[Any]:
    """A span around the block, current inside it (None, and nothing done, while tracing is off).

    Attribute names without a dot get the prefix ``comat.`` (``model=`` becomes ``comat.model``); None values are
    left out. ``parent`` is a context from :func:`current` or :func:`extract` (default: the current one); an
    exception leaving the block is recorded on the span, which is then marked as an error.
    """
    tracer = _tracer
    if tracer is None:
        yield None
        return
    with tracer.start_as_current_span(name, context=parent, kind=_kind(kind),
                                      attributes=_attributes(attributes)) as opened:
        yield opened


def annotate(opened: Any, **attributes: Any) -> None:
    """Set more attributes on a span :func:`span` yielded (nothing for None)."""
    if opened is not None:
        opened.set_attributes(_named(attributes))


def failed(opened: Any, description: str) -> None:
    """Mark a span :func:`span` yielded as an error (a 5xx answer, a failed call); nothing for None."""
    if opened is not None:
        from opentelemetry.trace import Status, StatusCode

        opened.set_status(Status(StatusCode.ERROR, description))


def current() -> Any:
    """The current context, to parent spans recorded later or on another thread (None while tracing is off)."""
    if _tracer is None:
        return None
    from opentelemetry import context

    return context.get_current()


def extract(carrier: Any) -> Any:
    """The parent context a request's headers or metadata carry (W3C ``traceparent``; the globally configured
    propagators), or None while tracing is off."""
    if _tracer is None:
        return None
    from opentelemetry import propagate

    return propagate.extract(carrier)


def _epoch_ns(monotonic: float) -> int:
    """A ``time.monotonic()`` instant as nanoseconds since the epoch (what spans are timed in)."""
    return time.time_ns() - int((time.monotonic() - monotonic) * 1e9)


def record(name: str, start: float, end: float, *, parent: Any = None, rid: str | None = None,
           **attributes: Any) -> None:
    """A finished span from ``start`` to ``end`` (``time.monotonic()`` instants), child of ``parent``, with the
    request id ``rid`` (default: the current one). Nothing while tracing is off."""
    tracer = _tracer
    if tracer is None:
        return
    opened = tracer.start_span(name, context=parent, start_time=_epoch_ns(start),
                               attributes=_attributes(attributes, rid))
    opened.end(end_time=_epoch_ns(end))
