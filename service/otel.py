"""``comat-serve --otel``: OpenTelemetry's SDK behind :mod:`comat_core.tracing`, configured by the standard variables.

``OTEL_TRACES_EXPORTER`` names the exporters, comma-separated: ``otlp`` (the default: OTLP over HTTP/protobuf, to
``OTEL_EXPORTER_OTLP_TRACES_ENDPOINT`` or ``OTEL_EXPORTER_OTLP_ENDPOINT``, default ``http://localhost:4318``, with
``OTEL_EXPORTER_OTLP_HEADERS`` and the other ``OTEL_EXPORTER_OTLP_*`` variables, which the exporter reads itself),
``console`` (one JSON object per span on stdout) or ``none``. ``OTEL_SERVICE_NAME`` and ``OTEL_RESOURCE_ATTRIBUTES``
name the service (default ``comat-serve``); ``OTEL_BSP_*`` tune the batching of spans. The SDK and the exporter come
with the ``otel`` extra; nothing here is imported without ``--otel``.
"""

from __future__ import annotations

import os
from typing import Any

from comat_core import tracing

EXPORTERS = ("otlp", "console", "none")


def exporters_from_env() -> list[Any]:
    """The span exporters ``OTEL_TRACES_EXPORTER`` names (default ``otlp``)."""
    names = [n.strip().lower() for n in os.environ.get("OTEL_TRACES_EXPORTER", "otlp").split(",") if n.strip()]
    unknown = sorted(set(names) - set(EXPORTERS))
    if unknown:
        raise SystemExit(f"comat-serve: OTEL_TRACES_EXPORTER: unknown exporter(s) {', '.join(unknown)} "
                         f"(known: {', '.join(EXPORTERS)})")
    out: list[Any] = []
    for name in names:
        if name == "console":
            from opentelemetry.sdk.trace.export import ConsoleSpanExporter

            out.append(ConsoleSpanExporter())
        elif name == "otlp":
            protocol = (os.environ.get("OTEL_EXPORTER_OTLP_TRACES_PROTOCOL")
                        or os.environ.get("OTEL_EXPORTER_OTLP_PROTOCOL") or "http/protobuf")
            if protocol != "http/protobuf":
                raise SystemExit(f"comat-serve: OTLP protocol {protocol!r}: only http/protobuf is supported "
                                 "(an OpenTelemetry Collector takes it on port 4318)")
            try:
                from opentelemetry.exporter.otlp.proto.http.trace_exporter import OTLPSpanExporter
            except ImportError as exc:
                raise SystemExit(f"comat-serve: the OTLP exporter is not installed ({exc}): pip install "
                                 "'comat[otel]', or set OTEL_TRACES_EXPORTER=console") from exc
            out.append(OTLPSpanExporter())
    return out


def setup_tracing(enabled: bool) -> Any:
    """With ``enabled``, a tracer provider exporting as the environment says, handed to
    :func:`comat_core.tracing.enable` (call its ``shutdown()`` at exit to flush); None otherwise."""
    if not enabled:
        return None
    try:
        from opentelemetry.sdk.resources import Resource
        from opentelemetry.sdk.trace import TracerProvider
        from opentelemetry.sdk.trace.export import BatchSpanProcessor
    except ImportError as exc:
        raise SystemExit(f"comat-serve: --otel needs OpenTelemetry's SDK ({exc}): pip install 'comat[otel]'") from exc
    named = os.environ.get("OTEL_SERVICE_NAME") or "service.name=" in os.environ.get("OTEL_RESOURCE_ATTRIBUTES", "")
    provider = TracerProvider(resource=Resource.create({} if named else {"service.name": "comat-serve"}))
    for exporter in exporters_from_env():
        provider.add_span_processor(BatchSpanProcessor(exporter))
    tracing.enable(provider)
    return provider
