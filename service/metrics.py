"""Prometheus metrics of the planning service (``comat_`` prefix, durations in seconds).

One :class:`Metrics` per :class:`~comat_core.planning.service.PlanningService` (``metrics_for(service)``), on its own
collector registry so several servers in one process (tests) never clash. Both transports record into it:

- ``comat_request_duration_seconds{transport, route, code}``: request latency, histogram.
- ``comat_plan_duration_seconds``: one planner call (a whole batch), histogram.
- ``comat_batch_size``: requests per planner call, histogram.
- ``comat_queue_depth``: requests queued and not yet planned, over every model version, gauge.
- ``comat_errors_total{transport, code}``: refused or failed requests by error code, counter.
- ``comat_non_finite_plans_total{model}``: answers withheld because the model (``name:version``) answered a
  non-finite action, predicted return or message, counter (the requests failed with ``non_finite_plan``).
- ``comat_batches_total{cost_class}``: planner calls by cost class (0: the cheapest), counter.
"""

from __future__ import annotations

import threading
import weakref

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, Histogram, generate_latest

from comat_core.planning.service import BatchReport, PlanningService

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256)


class Metrics:
    """The service's collectors; ``render()`` gives the text exposition for ``GET /metrics``."""

    def __init__(self, service: PlanningService | None = None) -> None:
        self.registry = CollectorRegistry()
        self.requests = Histogram(
            "comat_request_duration_seconds",
            "Request latency from arrival to response, seconds",
            ("transport", "route", "code"),
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.planning = Histogram(
            "comat_plan_duration_seconds",
            "Duration of one planner call (one batch), seconds",
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.batch_size = Histogram(
            "comat_batch_size", "Requests per planner call", buckets=BATCH_BUCKETS, registry=self.registry
        )
        self.queue_depth = Gauge(
            "comat_queue_depth", "Requests queued and not yet planned, all model versions", registry=self.registry
        )
        self.errors = Counter(
            "comat_errors", "Refused or failed requests by error code", ("transport", "code"), registry=self.registry
        )
        self.non_finite = Counter(
            "comat_non_finite_plans", "Answers withheld because the model answered NaN or infinity",
            ("model",), registry=self.registry,
        )
        self.batches = Counter(
            "comat_batches", "Planner calls by cost class (0: the cheapest)", ("cost_class",), registry=self.registry
        )
        if service is not None:
            self.attach(service)

    def attach(self, service: PlanningService) -> None:
        """Observe ``service``'s batches and read its queue depth at scrape time."""
        service.observers.append(self.observe_batch)
        ref = weakref.ref(service)

        def depth() -> float:
            svc = ref()
            return float(svc.stats()["queue_depth"]) if svc is not None else 0.0

        self.queue_depth.set_function(depth)

    def observe_batch(self, report: BatchReport) -> None:
        """One planner call: its duration, size and cost class, and the answers it withheld as non-finite."""
        self.planning.observe(report.plan_s)
        self.batch_size.observe(report.size)
        self.batches.labels(str(report.cost_class)).inc()
        if report.non_finite:
            self.non_finite.labels(f"{report.model}:{report.version}").inc(report.non_finite)

    def observe_request(self, transport: str, route: str, code: str | int, seconds: float) -> None:
        """One finished request on ``transport`` ("rest" or "grpc")."""
        self.requests.labels(transport, route, str(code)).observe(seconds)

    def error(self, transport: str, code: str) -> None:
        """One refused or failed request."""
        self.errors.labels(transport, code).inc()

    def render(self) -> tuple[bytes, str]:
        """The text exposition and its content type."""
        return generate_latest(self.registry), CONTENT_TYPE_LATEST


_by_service: weakref.WeakKeyDictionary[PlanningService, Metrics] = weakref.WeakKeyDictionary()
_lock = threading.Lock()


def metrics_for(service: PlanningService) -> Metrics:
    """The one :class:`Metrics` of ``service`` (created and attached on first use), shared by both transports."""
    with _lock:
        found = _by_service.get(service)
        if found is None:
            found = _by_service[service] = Metrics(service)
        return found
