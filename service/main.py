"""``comat-serve``: the REST (uvicorn) and gRPC (grpc.aio) servers over one planning service, on one event loop.

On first start with an empty registry it publishes the bundled 2-halfcheetah model as ``halfcheetah-medium``
(alias ``default``), so a fresh machine answers plans at once. Once both servers listen it logs
``{"event": "ready", "http_port": .., "grpc_port": ..}`` (and writes that JSON to ``--port-file``). SIGTERM or
SIGINT stops it gracefully: both servers stop taking requests, in-flight ones finish, then it exits 0.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import gc
import json
import logging
import os
import signal
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, get_args, get_origin

import uvicorn
from pydantic import ValidationError

from service.settings import LogLevel, Settings

if TYPE_CHECKING:
    from comat_core.planning.service import PlanningService
    from comat_core.registry import Registry

log = logging.getLogger("comat.serve")
SHUTDOWN_GRACE_S = 10.0

DESCRIPTION = """\
Serve COMAT plans over REST (uvicorn) and gRPC (grpc.aio) from one planning service on one event loop.

A fresh, empty registry gets the bundled 2-halfcheetah model as halfcheetah-medium@default. Once both servers
listen, a JSON log line {"event": "ready", "http_port": .., "grpc_port": ..} is written (and to --port-file).
SIGTERM or SIGINT stops both gracefully (in-flight requests finish; plans still running a second before the
10 s grace period ends are stopped and answered 503 / UNAVAILABLE) and exits 0.
"""
EPILOG = """\
every flag can also come from the environment: COMAT_<FLAG> with dashes as underscores
(COMAT_HTTP_PORT=9000, COMAT_BATCHING=false, COMAT_HOME=/srv/comat); flags win over the environment.
replicas share one registry with COMAT_INDEX=postgresql://USER:PASSWORD@HOST:PORT/DB and
COMAT_BLOBS=s3://BUCKET/PREFIX (with the AWS_* variables); logs show such URLs with the password masked.

examples:
  comat-serve                                   # REST on 127.0.0.1:8000, gRPC on :50051, registry ~/.comat
  comat-serve --host 0.0.0.0 --threads 4        # serve every interface with 4 torch threads
  comat-serve --http-port 0 --grpc-port 0 --port-file ports.json   # free ports, written once ready
  comat-serve --grpc-port -1 --no-batching      # REST only, one request per planner call

endpoints: POST /v1/plan, GET /v1/models, GET /healthz, GET /readyz, GET /metrics, GET /docs (OpenAPI);
gRPC comat.v1.Planner (Plan, PlanStream, ListModels) with health and reflection.
"""


# -- command line --


def build_parser() -> argparse.ArgumentParser:
    """The ``comat-serve`` flags, one per :class:`Settings` field, documented from the field descriptions."""
    p = argparse.ArgumentParser(
        prog="comat-serve", description=DESCRIPTION, epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    groups = {
        "network": p.add_argument_group("network"),
        "planning": p.add_argument_group("planning and batching"),
        "process": p.add_argument_group("process"),
    }
    where = {
        "host": "network", "http_port": "network", "grpc_port": "network", "max_body_bytes": "network",
        "session_idle_s": "network", "port_file": "process", "log_level": "process", "access_log": "process",
        "home": "process", "index": "process", "blobs": "process", "threads": "process",
        "registry_timeout_s": "process", "otel": "process",
    }  # fmt: skip
    for name, info in Settings.model_fields.items():
        group = groups[where.get(name, "planning")]
        flag = "--" + name.replace("_", "-")
        env = f"COMAT_{name.upper()}"
        default = info.default
        text = f"{info.description} [default: {default}; env {env}]"
        if info.annotation is bool:
            group.add_argument(flag, dest=name, action=argparse.BooleanOptionalAction, default=None, help=text)
            continue
        if get_origin(info.annotation) is tuple:  # a list of numbers: the flag takes any number of them
            group.add_argument(flag, dest=name, type=float, nargs="*", default=None, metavar="N", help=text)
            continue
        kind: Any = info.annotation if info.annotation in (int, float) else str
        if name in ("home", "port_file"):
            kind = Path
        choices = get_args(LogLevel) if name == "log_level" else None
        group.add_argument(flag, dest=name, type=kind, default=None, choices=choices, help=text)
    return p


def load_settings(argv: Sequence[str] | None = None) -> Settings:
    """Settings from defaults, then the environment, then the command line."""
    parser = build_parser()
    args = parser.parse_args(argv)
    given = {k: v for k, v in vars(args).items() if v is not None}
    try:
        return Settings(**given)
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())
        parser.error(problems)


# -- logging --


class JsonFormatter(logging.Formatter):
    """One JSON object per line: ts, level, logger, event (the message) and any ``extra`` fields."""

    RESERVED = frozenset(vars(logging.makeLogRecord({})).keys()) | {"message", "asctime", "color_message"}

    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "ts": round(record.created, 3),
            "level": record.levelname.lower(),
            "logger": record.name,
            "event": record.getMessage(),
        }
        out.update({k: v for k, v in vars(record).items() if k not in self.RESERVED})
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str)


def setup_logging(level: str) -> None:
    """JSON lines on stderr for comat's and uvicorn's loggers."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter())
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access"):
        logging.getLogger(name).handlers[:] = []
        logging.getLogger(name).propagate = True


# -- first start --


def ensure_bundled_model(registry: Registry) -> None:
    """Publish the bundled model as ``halfcheetah-medium@default`` when the registry holds no model at all."""
    from comat_core.bundled import BUNDLED_NAME, publish_bundled

    if registry.list_models():
        return
    version = publish_bundled(registry)
    if version is None:
        log.warning("empty registry and no bundled model in this installation", extra={"model": BUNDLED_NAME})
        return
    log.info("published the bundled model", extra={"model": version.ref, "aliases": list(version.aliases)})


# -- serving --


class _UvicornServer(uvicorn.Server):
    """uvicorn.Server whose signals are ours: uvicorn's own handling re-raises SIGTERM after shutting down."""

    @contextlib.contextmanager
    def capture_signals(self) -> Iterator[None]:
        yield


async def _start_grpc(service: PlanningService, settings: Settings) -> tuple[Any, int | None]:
    if settings.grpc_port < 0:
        return None, None
    try:
        from service.grpc.server import serve_grpc
    except ImportError as exc:
        raise SystemExit(
            f"comat-serve: the gRPC server is not available ({exc}); run with --grpc-port -1 to serve REST only"
        ) from exc
    started = await serve_grpc(
        service,
        settings.host,
        settings.grpc_port,
        session_idle_s=settings.session_idle_s,
        max_message_bytes=settings.max_body_bytes,
        api_token=settings.api_token,
        default_model=settings.default_model,
    )
    return started, started.port  # its stop() reports NOT_SERVING and closes the sessions before stopping


async def _start_http(service: PlanningService, settings: Settings) -> tuple[_UvicornServer, asyncio.Task[None], int]:
    from service.rest import create_app
    from service.rest.deps import AppOptions

    app = create_app(service, AppOptions(default_model=settings.default_model, max_body_bytes=settings.max_body_bytes,
                                         admin_token=settings.admin_token, api_token=settings.api_token))
    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.http_port,
        log_config=None,
        access_log=settings.access_log,
        lifespan="off",
        timeout_graceful_shutdown=int(SHUTDOWN_GRACE_S),
    )
    server = _UvicornServer(config)
    task = asyncio.create_task(server.serve(), name="uvicorn")
    while not server.started:
        if task.done():
            task.result()  # raises what stopped it (e.g. the port is taken)
            raise SystemExit("comat-serve: the HTTP server stopped while starting")
        await asyncio.sleep(0.01)
    port = int(server.servers[0].sockets[0].getsockname()[1])
    return server, task, port


def write_port_file(path: Path, info: dict[str, Any]) -> None:
    """Write ``info`` as JSON atomically (readers never see half a file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(info) + "\n")
    os.replace(tmp, path)


def bound_io_threads(loop: asyncio.AbstractEventLoop, n: int) -> None:
    """Run blocking request work on at most ``n`` threads: ``asyncio.to_thread`` (plans, registry reads of both
    transports) and Starlette's threadpool for the sync routes each get ``n``, instead of asyncio's
    ``min(32, cpus + 4)`` and anyio's 40, so a burst leaves no more threads behind than that."""
    from concurrent.futures import ThreadPoolExecutor

    import anyio.to_thread

    loop.set_default_executor(ThreadPoolExecutor(max_workers=n, thread_name_prefix="comat-io"))
    anyio.to_thread.current_default_thread_limiter().total_tokens = n


async def serve(settings: Settings) -> int:
    """Run both servers until SIGTERM or SIGINT; return the exit status."""
    from comat_core.planning.service import PlanningService
    from comat_core.registry import open_registry

    registry = open_registry(settings.home, index=settings.index, blobs=settings.blobs,
                             index_timeout_s=settings.registry_timeout_s)
    ensure_bundled_model(registry)
    service = PlanningService(registry, settings.service_config())
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    bound_io_threads(loop, settings.io_threads)
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    http, http_task, http_port = await _start_http(service, settings)
    grpc_server, grpc_port = await _start_grpc(service, settings)
    ready = {"event": "ready", "http_port": http_port, "grpc_port": grpc_port}
    log.info("ready", extra={k: v for k, v in ready.items() if k != "event"} | {"host": settings.host})
    if settings.port_file is not None:
        write_port_file(settings.port_file, ready)
    stopper = asyncio.create_task(stop.wait())
    await asyncio.wait({stopper, http_task}, return_when=asyncio.FIRST_COMPLETED)
    status = 0 if stop.is_set() else 1
    started = time.monotonic()
    log.info("stopping", extra={"reason": "signal" if stop.is_set() else "http server ended"})
    http.should_exit = True  # stop taking connections, let in-flight requests finish
    # Work still running a second before the grace period ends is stopped (between two tokens) and failed
    # with ServiceClosed, so its callers get a proper 503 / UNAVAILABLE rather than a cut connection.
    closer = asyncio.create_task(_close_after(service, SHUTDOWN_GRACE_S - 1.0))
    stopping: list[Any] = [http_task]
    if grpc_server is not None:
        stopping.append(grpc_server.stop(SHUTDOWN_GRACE_S))
    for outcome in await asyncio.gather(*stopping, return_exceptions=True):
        if isinstance(outcome, BaseException):
            log.warning("a server stopped with an error", extra={"error": repr(outcome)})
            status = status or 1
    stopper.cancel()
    closer.cancel()
    await asyncio.to_thread(service.close)
    log.info("stopped", extra={"seconds": round(time.monotonic() - started, 3)})
    return status


async def _close_after(service: Any, seconds: float) -> None:
    await asyncio.sleep(seconds)
    await asyncio.to_thread(service.close)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``comat-serve``."""
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads OpenMP: spinning starves small ops
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # numpy's idle BLAS threads would spin on a search core
    settings = load_settings(argv)
    setup_logging(settings.log_level)
    import torch

    from comat_core.planning import kernels

    if settings.threads > 0:
        torch.set_num_threads(settings.threads)
    log.info("starting", extra={"settings": settings.model_dump(mode="json"), "torch_threads": torch.get_num_threads(),
                                "kernels": kernels.status()})  # builds the native kernels now, not on a first plan
    from service.otel import setup_tracing

    provider = setup_tracing(settings.otel)  # before any request: nothing imports opentelemetry without --otel
    gc.freeze()  # what startup created is permanent: full collections no longer walk it in the middle of a plan
    try:
        return asyncio.run(serve(settings))
    finally:
        if provider is not None:
            provider.shutdown()  # exports the spans still buffered


if __name__ == "__main__":
    raise SystemExit(main())
