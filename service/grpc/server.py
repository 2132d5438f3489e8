"""Build and start the gRPC server: the Planner servicer, the standard health service and server reflection.

``start_grpc_server(service, host, port)`` is what ``comat-serve`` calls; :func:`serve_grpc` returns the same
server together with its session table (tests look at it). Port 0 binds a free port; the bound one is
returned. A request over ``max_message_bytes`` is refused by gRPC itself with RESOURCE_EXHAUSTED.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass
from typing import Any

import grpc
from google.protobuf.message import DecodeError
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from comat_core import tracing
from comat_core.errors import InvalidRequest, Unauthorized
from comat_core.planning.service import PlanningService
from comat_wire.grpc._gen import planner_pb2 as pb
from service.auth import bearer, is_token
from service.grpc.errors import abort
from service.grpc.servicer import PlannerServicer
from service.grpc.sessions import SessionManager
from service.readiness import readiness
from service.request_ids import REQUEST_ID_HEADER, request_id_of

log = logging.getLogger(__name__)

SERVICE_NAME: str = pb.DESCRIPTOR.services_by_name["Planner"].full_name
"""``comat.v1.Planner``."""

_TASKS: set[asyncio.Task[None]] = set()


class _Undecodable:
    """A request whose bytes do not parse as its message (handed to the method, which refuses it)."""

    def __init__(self, message: str, error: Exception) -> None:
        self.text = f"request: not a valid {message} message ({error})"


def _lenient(message: type[Any]) -> Callable[[bytes], Any]:
    def parse(data: bytes) -> Any:
        try:
            return message.FromString(data)
        except DecodeError as exc:
            return _Undecodable(message.DESCRIPTOR.full_name, exc)

    return parse


async def _refuse_undecodable(request: Any, context: grpc.aio.ServicerContext) -> None:
    """End the call with INVALID_ARGUMENT naming ``request`` when its bytes did not parse."""
    if isinstance(request, _Undecodable):
        await abort(context, InvalidRequest(request.text, "request"))


def _unary(method: Callable[..., Awaitable[Any]]) -> Callable[..., Awaitable[Any]]:
    async def handle(request: Any, context: grpc.aio.ServicerContext) -> Any:
        await _refuse_undecodable(request, context)
        return await method(request, context)

    return handle


def _streaming(method: Callable[..., AsyncIterator[Any]]) -> Callable[..., AsyncIterator[Any]]:
    async def handle(requests: AsyncIterator[Any], context: grpc.aio.ServicerContext) -> AsyncIterator[Any]:
        async def checked() -> AsyncIterator[Any]:
            async for request in requests:
                await _refuse_undecodable(request, context)
                yield request

        async for reply in method(checked(), context):
            yield reply

    return handle


def add_planner(servicer: PlannerServicer, server: grpc.aio.Server) -> None:
    """The generated registration, with requests that do not parse refused as INVALID_ARGUMENT naming
    ``request`` (gRPC alone would answer INTERNAL)."""
    handlers = {
        "Plan": grpc.unary_unary_rpc_method_handler(
            _unary(servicer.Plan), request_deserializer=_lenient(pb.PlanRequest),
            response_serializer=pb.PlanResponse.SerializeToString),
        "PlanStream": grpc.stream_stream_rpc_method_handler(
            _streaming(servicer.PlanStream), request_deserializer=_lenient(pb.StreamRequest),
            response_serializer=pb.StreamReply.SerializeToString),
        "PlanAgent": grpc.unary_unary_rpc_method_handler(
            _unary(servicer.PlanAgent), request_deserializer=_lenient(pb.AgentPlanRequest),
            response_serializer=pb.AgentPlanResponse.SerializeToString),
        "PlanAgentStream": grpc.stream_stream_rpc_method_handler(
            _streaming(servicer.PlanAgentStream), request_deserializer=_lenient(pb.AgentPlanRequest),
            response_serializer=pb.AgentPlanResponse.SerializeToString),
        "ListModels": grpc.unary_unary_rpc_method_handler(
            _unary(servicer.ListModels), request_deserializer=_lenient(pb.ListModelsRequest),
            response_serializer=pb.ListModelsResponse.SerializeToString),
        "GetModel": grpc.unary_unary_rpc_method_handler(
            _unary(servicer.GetModel), request_deserializer=_lenient(pb.GetModelRequest),
            response_serializer=pb.GetModelResponse.SerializeToString),
    }
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(SERVICE_NAME, handlers),))
    server.add_registered_method_handlers(SERVICE_NAME, handlers)


@dataclass
class GrpcServer:
    """A started server with the pieces tests and the launcher look at."""

    server: grpc.aio.Server
    port: int
    sessions: SessionManager
    health: health.aio.HealthServicer
    sweeper: asyncio.Task[None]
    """Sweeps idle sessions until the server stops."""

    async def stop(self, grace: float | None = 5.0) -> None:
        """Report NOT_SERVING, close every session, and stop (in-flight calls get ``grace`` seconds)."""
        await self.health.enter_graceful_shutdown()
        self.sessions.close_all("the server is shutting down")
        await self.server.stop(grace)


async def _sweep_until_stopped(server: grpc.aio.Server, sessions: SessionManager) -> None:
    """Sweep idle sessions for as long as the server runs, then close the rest."""
    sweeper = asyncio.create_task(sessions.run_sweeper())
    try:
        await server.wait_for_termination()
    finally:
        sweeper.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await sweeper
        sessions.close_all("the server stopped")


class PlannerInterceptor(grpc.aio.ServerInterceptor):
    """An interceptor of the ``comat.v1.Planner`` calls only: :meth:`wrap` gets each one's handler; every other
    service's calls (health, reflection), and calls no handler serves, pass as they are."""

    async def intercept_service(
        self, continuation: Callable[[grpc.HandlerCallDetails], Awaitable[grpc.RpcMethodHandler]],
        details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler:
        handler = await continuation(details)
        if handler is None or not details.method.startswith(f"/{SERVICE_NAME}/"):
            return handler
        return self.wrap(handler, details)

    def wrap(self, handler: grpc.RpcMethodHandler, details: grpc.HandlerCallDetails) -> grpc.RpcMethodHandler:
        """The handler that serves a ``comat.v1.Planner`` call instead of ``handler``."""
        raise NotImplementedError


class TokenInterceptor(PlannerInterceptor):
    """The ``--api-token`` over gRPC: every ``comat.v1.Planner`` call must carry the metadata
    ``authorization: Bearer <token>``, or it ends with UNAUTHENTICATED before the method runs. Health and
    reflection stay open, as ``/healthz`` does over REST."""

    def __init__(self, token: str) -> None:
        self._token = token

    def wrap(self, handler: grpc.RpcMethodHandler, details: grpc.HandlerCallDetails) -> grpc.RpcMethodHandler:
        given = bearer(str(dict(details.invocation_metadata or ()).get("authorization", "")))
        if is_token(given, self._token):
            return handler
        message = "this server needs its API token: send the metadata 'authorization: Bearer <token>'"
        if given is not None:
            message += " (this token is not it)"

        async def refuse(request: Any, context: grpc.aio.ServicerContext) -> None:
            await abort(context, Unauthorized(message))

        kind = {(False, False): grpc.unary_unary_rpc_method_handler,
                (False, True): grpc.unary_stream_rpc_method_handler,
                (True, False): grpc.stream_unary_rpc_method_handler,
                (True, True): grpc.stream_stream_rpc_method_handler}
        make = kind[(handler.request_streaming, handler.response_streaming)]
        return make(refuse, request_deserializer=handler.request_deserializer,
                    response_serializer=handler.response_serializer)


class TraceInterceptor(PlannerInterceptor):
    """Gives every ``comat.v1.Planner`` call an id: the caller's ``x-request-id`` metadata when it is a sane token,
    else a new one, sent back as initial metadata ``x-request-id`` and carried by every span of the call
    (``comat.request_id``). With tracing on (``comat-serve --otel``) a unary call is a SERVER span named
    ``comat.v1.Planner/Plan`` whose parent is the caller's W3C ``traceparent`` metadata, if it sent one; the steps
    of a stream are traced each as a span of its own, with the stream's request id."""

    def wrap(self, handler: grpc.RpcMethodHandler, details: grpc.HandlerCallDetails) -> grpc.RpcMethodHandler:
        metadata = {str(k): v for k, v in (details.invocation_metadata or ()) if isinstance(v, str)}
        rid = request_id_of(metadata.get(REQUEST_ID_HEADER))
        name = details.method.removeprefix("/")
        echoed = ((REQUEST_ID_HEADER, rid),)
        if not handler.request_streaming and not handler.response_streaming:
            inner = handler.unary_unary

            async def unary(request: Any, context: grpc.aio.ServicerContext) -> Any:
                token = tracing.request_id.set(rid)
                try:
                    await context.send_initial_metadata(echoed)
                    with tracing.span(name, kind="server", parent=tracing.extract(metadata),
                                      **{"rpc.system": "grpc", "rpc.service": SERVICE_NAME,
                                         "rpc.method": name.rsplit("/", 1)[-1]}):
                        return await inner(request, context)
                finally:
                    tracing.request_id.reset(token)

            return grpc.unary_unary_rpc_method_handler(unary, request_deserializer=handler.request_deserializer,
                                                       response_serializer=handler.response_serializer)
        if handler.request_streaming and handler.response_streaming:
            streamed = handler.stream_stream

            async def stream(requests: AsyncIterator[Any], context: grpc.aio.ServicerContext) -> AsyncIterator[Any]:
                tracing.request_id.set(rid)  # in the call's own task, for as long as the call lasts
                await context.send_initial_metadata(echoed)
                async for reply in streamed(requests, context):
                    yield reply

            return grpc.stream_stream_rpc_method_handler(stream, request_deserializer=handler.request_deserializer,
                                                         response_serializer=handler.response_serializer)
        return handler


class ReadinessHealth(health.aio.HealthServicer):
    """The standard health service, answering from :func:`service.readiness.readiness` on every ``Check`` of the
    server (``""``) or of ``comat.v1.Planner``: SERVING while the replica is ready (or degraded), NOT_SERVING while
    the registry's index is unreachable or the default model cannot load. Once the server shuts down it stays
    NOT_SERVING. ``Watch`` sees every change a ``Check`` finds."""

    def __init__(self, service: PlanningService, default_model: str | None) -> None:
        super().__init__()
        self._service = service
        self._default_model = default_model
        self._probe: asyncio.Task[bool] | None = None

    async def _ready(self) -> bool:
        found = await asyncio.to_thread(readiness, self._service, self._default_model)
        status = health_pb2.HealthCheckResponse.SERVING if found.ready else health_pb2.HealthCheckResponse.NOT_SERVING
        for name in ("", SERVICE_NAME):
            await self.set(name, status)
        return found.ready

    async def Check(self, request: health_pb2.HealthCheckRequest, context: Any) -> Any:
        if request.service in ("", SERVICE_NAME):
            if self._probe is None or self._probe.done():  # concurrent checks share one probe
                self._probe = asyncio.create_task(self._ready())
            await asyncio.shield(self._probe)
        return await super().Check(request, context)


async def serve_grpc(
    service: PlanningService,
    host: str,
    port: int,
    *,
    session_idle_s: float = 60.0,
    max_message_bytes: int = 4 * 1024 * 1024,
    max_sessions: int = 1024,
    api_token: str | None = None,
    default_model: str | None = None,
) -> GrpcServer:
    """Build the server (Planner + health + reflection), bind ``host:port`` (0 = any free port) and start it.
    With ``api_token`` every Planner call needs it (:class:`TokenInterceptor`). Health answers from the
    replica's readiness (:class:`ReadinessHealth`): the registry, and ``default_model`` when given."""
    interceptors: list[grpc.aio.ServerInterceptor] = [TraceInterceptor()]
    if api_token:
        interceptors.append(TokenInterceptor(api_token))
    server = grpc.aio.server(
        interceptors=interceptors,
        options=[
            ("grpc.max_receive_message_length", max_message_bytes),
            ("grpc.max_send_message_length", max_message_bytes),
        ]
    )
    sessions = SessionManager(service, idle_s=session_idle_s, max_sessions=max_sessions)
    add_planner(PlannerServicer(service, sessions), server)
    health_servicer = ReadinessHealth(service, default_model)
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection.enable_server_reflection(
        (SERVICE_NAME, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name, reflection.SERVICE_NAME), server
    )
    bound = server.add_insecure_port(f"{host}:{port}")
    if bound == 0:
        raise OSError(f"gRPC server could not bind {host}:{port}")
    await server.start()
    for name in ("", SERVICE_NAME):  # "" is the server as a whole
        await health_servicer.set(name, health_pb2.HealthCheckResponse.SERVING)
    sweeper = asyncio.get_running_loop().create_task(_sweep_until_stopped(server, sessions))
    _TASKS.add(sweeper)  # the loop keeps only weak references to tasks
    sweeper.add_done_callback(_TASKS.discard)
    log.info("gRPC server listening on %s:%d", host, bound)
    return GrpcServer(server, bound, sessions, health_servicer, sweeper)


async def start_grpc_server(
    service: PlanningService,
    host: str,
    port: int,
    *,
    session_idle_s: float = 60.0,
    max_message_bytes: int = 4 * 1024 * 1024,
) -> tuple[grpc.aio.Server, int]:
    """Build, register (Planner servicer, health, reflection) and start the server; return it and its port."""
    started = await serve_grpc(
        service, host, port, session_idle_s=session_idle_s, max_message_bytes=max_message_bytes
    )
    return started.server, started.port
