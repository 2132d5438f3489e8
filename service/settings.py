"""Deployment settings of ``comat-serve``: where to listen, which registry, how to batch. Nothing about models.

Every field can be set from the environment as ``COMAT_<FIELD>`` (``COMAT_HTTP_PORT=9000``,
``COMAT_BATCHING=false``) and from the command line (``--http-port 9000``, ``--no-batching``); the command
line wins. The model's own hyperparameters travel with its weights and are never set here.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from pydantic import Field, field_serializer, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

if TYPE_CHECKING:  # imported when used: comat_core.planning loads torch, and --help should not wait for it
    from comat_core.planning.service import ServiceConfig

LogLevel = Literal["debug", "info", "warning", "error"]


class Settings(BaseSettings):
    """What ``comat-serve`` needs to run; see ``comat-serve --help``."""

    model_config = SettingsConfigDict(env_prefix="COMAT_", extra="ignore", frozen=True)

    host: str = Field("127.0.0.1", description="interface both servers listen on (0.0.0.0: every interface)")
    http_port: int = Field(8000, ge=0, le=65535, description="REST port (0: pick a free one)")
    grpc_port: int = Field(50051, ge=-1, le=65535, description="gRPC port (0: pick a free one; -1: no gRPC)")
    home: Path | None = Field(None, description="registry home (default: $COMAT_HOME, else ~/.comat)")
    index: str | None = Field(
        None, repr=False, description="registry index shared by replicas: postgresql://USER:PASSWORD@HOST:PORT/DB "
        "(or sqlite:///PATH); unset: the SQLite file under the home")
    blobs: str | None = Field(
        None, repr=False, description="registry blob store shared by replicas: s3://BUCKET/PREFIX, endpoint and "
        "credentials from AWS_ENDPOINT_URL, AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY (or file:///PATH); unset: the "
        "directory under the home; blobs are cached in HOME/blob-cache")
    registry_timeout_s: float = Field(
        5.0, gt=0, le=300, description="longest a request waits to connect to a PostgreSQL registry index (or for a "
        "free connection) before it is answered 503 registry_unavailable / UNAVAILABLE; an alias moved on any "
        "replica is followed from the next request on, with no cache to expire")
    device: str = Field("cpu", description="torch device the planners run on (cpu, cuda, cuda:N)")
    threads: int = Field(
        1, ge=0,
        description="torch CPU threads (0: torch's default); planning runs many small products, which one "
        "thread does faster than several",
    )
    search_threads: int = Field(
        2, ge=1,
        description="threads that search the agents of one planner call in parallel, each with --threads torch "
        "threads (plans do not depend on it; 2 puts one 2-agent plan on both cores of a 2-core machine)",
    )
    io_threads: int = Field(
        8, ge=1, le=256,
        description="threads that run the blocking part of requests off the event loop (registry reads, validation, "
        "queueing) for both transports; the process's threads stay bounded by it after bursts",
    )
    max_batch: int = Field(16, ge=1, description="most requests planned in one planner call")
    max_wait_ms: float = Field(2.0, ge=0, description="how long a batch waits to fill, milliseconds")
    max_queue: int = Field(256, ge=1, description="queued requests per model version before 429 / RESOURCE_EXHAUSTED")
    batching: bool = Field(True, description="gather concurrent requests into one planner call")
    max_agents: int = Field(64, ge=1, description="largest number of agents in one request")
    max_beam_width: int = Field(256, ge=1, le=1024, description="largest planner.beam_width a request may ask for")
    max_n_expand: int = Field(16, ge=1, le=64, description="largest planner.n_expand a request may ask for")
    max_search_rows: int = Field(
        16384, ge=1,
        description="largest beam_width x n_expand x planned agents of one request (bounds its memory and time)",
    )
    max_plan_mib: float = Field(
        2048, gt=0,
        description="largest estimated working memory of one planner call, MiB: a request above it is refused "
        "(422 / INVALID_ARGUMENT naming planner.beam_width), a batch takes requests only while their sum fits",
    )
    schedule_by_cost: bool = Field(
        True, description="sort plans into cost classes (--cost-classes-gflop), each with its own queue and worker; "
        "a costlier class's plan pauses between tokens while a cheaper one plans, so a greedy plan never waits "
        "behind wide searches (off: one queue per model version, oldest first)")
    cost_classes_gflop: tuple[float, ...] = Field(
        (1.0, 16.0), description="ascending boundaries of the cost classes, estimated GFLOP per request (bundled "
        "model: greedy 0.06, beam 16 about 0.3-0.5, the default beam 64 about 2, beam 256 x 16 about 40)")
    preempt_share: float = Field(
        0.5, ge=0, lt=1, description="most of the time a cost class's plan is held back for cheaper classes, "
        "over a long stretch (bursts of up to 2 s preempt fully)")
    release_memory: bool = Field(
        True, description="after a plan estimated above --retain-mib, let its search buffers go and hand the C "
        "heap's free pages back to the OS (glibc malloc_trim), so RSS falls back after bursts of large plans")
    retain_mib: float = Field(64, ge=0, description="search buffers each planner keeps between plans, MiB")
    allow_naive: bool = Field(False, description="accept planner.mode 'naive' (the full-recomputation reference, "
                              "hundreds of times slower): off on a server unless asked for")
    session_idle_s: float = Field(60.0, gt=0, description="gRPC streaming sessions idle this long are dropped")
    max_body_bytes: int = Field(4 * 1024 * 1024, ge=1024, description="largest request body / gRPC message, bytes")
    admin_token: str | None = Field(
        None, description="bearer token of the write routes (PUT /v1/models/NAME/aliases/ALIAS); unset: writes "
        "over the network are disabled (403)")
    api_token: str | None = Field(
        None, description="bearer token of the REST plan and model routes and of every gRPC Planner call (unset: open)"
    )
    default_model: str = Field("halfcheetah-medium", description="model /readyz waits for and plans default to")
    port_file: Path | None = Field(None, description="once ready, write {event, http_port, grpc_port} JSON here")
    log_level: LogLevel = Field("info", description="log level of the JSON-line logs")
    access_log: bool = Field(False, description="log every HTTP request")
    otel: bool = Field(
        False, description="trace every plan as OpenTelemetry spans (REST or gRPC, the registry, the batch queue, "
        "the search) with its request id, exported as the standard OTEL_TRACES_EXPORTER (otlp, console, none) "
        "and OTEL_EXPORTER_OTLP_* variables say; needs the otel extra (pip install 'comat[otel]')")

    @field_serializer("index", "blobs")
    def _redacted(self, url: str | None) -> str | None:
        """Dumped (the startup log) with any password masked; the field itself keeps the URL."""
        from comat_core.registry.registry import redact_url

        return None if url is None else redact_url(url)

    @field_validator("cost_classes_gflop")
    @classmethod
    def _ascending(cls, bounds: tuple[float, ...]) -> tuple[float, ...]:
        if any(not 0 < b < math.inf for b in bounds) or list(bounds) != sorted(set(bounds)):
            raise ValueError(f"finite, positive and ascending, got {list(bounds)}")
        return bounds

    def service_config(self) -> ServiceConfig:
        """The planning service's knobs: every field of ``ServiceConfig`` set here under its own name, or in other
        units under the name of :data:`IN_OTHER_UNITS` (the rest keep ServiceConfig's defaults)."""
        from comat_core.planning.service import ServiceConfig

        values: dict[str, Any] = {}
        for f in dataclasses.fields(ServiceConfig):
            if f.name in IN_OTHER_UNITS:
                name, convert = IN_OTHER_UNITS[f.name]
                values[f.name] = convert(getattr(self, name))
            elif f.name in type(self).model_fields:
                values[f.name] = getattr(self, f.name)
        return ServiceConfig(**values)


IN_OTHER_UNITS: dict[str, tuple[str, Callable[[Any], Any]]] = {
    "max_plan_bytes": ("max_plan_mib", lambda mib: int(mib * 2**20)),
    "retain_bytes": ("retain_mib", lambda mib: int(mib * 2**20)),
    "cost_classes": ("cost_classes_gflop", lambda bounds: tuple(b * 1e9 for b in bounds)),
}
"""ServiceConfig fields that the settings give in other units: the setting and its conversion."""
