"""The ``comat.v1.Planner`` servicer: decode, call the planning service or a session, encode. Nothing else.

Every comat error leaves as the status of :mod:`comat_wire.grpc.status`; deadlines come from the call's gRPC
deadline (``context.time_remaining()``) and are passed on as the planning service's absolute deadline.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator

import grpc

from comat_core.errors import ComatError, InvalidRequest
from comat_core.planning.service import PlanningService
from comat_wire.grpc._gen import planner_pb2 as pb
from comat_wire.grpc._gen import planner_pb2_grpc as pb_grpc
from comat_wire.grpc.status import status_of
from service.grpc import convert
from service.grpc.errors import abort
from service.grpc.sessions import AgentHandle, SessionManager
from service.metrics import metrics_for


def deadline_of(context: grpc.aio.ServicerContext) -> float | None:
    """The call's deadline as an absolute ``time.monotonic()``, or None when the client set none."""
    remaining = context.time_remaining()
    return None if remaining is None else time.monotonic() + remaining


class PlannerServicer(pb_grpc.PlannerServicer):
    """Plans through one :class:`PlanningService`; streaming episodes live in ``sessions``."""

    def __init__(self, service: PlanningService, sessions: SessionManager) -> None:
        self.service = service
        self.sessions = sessions
        self.metrics = metrics_for(service)  # the same collectors as REST: one /metrics for both transports

    def _observe(self, route: str, started: float, exc: ComatError | None = None) -> None:
        code = grpc.StatusCode.OK if exc is None else status_of(exc)[0]
        self.metrics.observe_request("grpc", route, code.name, time.monotonic() - started)
        if exc is not None:
            self.metrics.error("grpc", code.name)

    async def Plan(self, request: pb.PlanRequest, context: grpc.aio.ServicerContext) -> pb.PlanResponse:
        """Unary plan: the same request and answer as REST ``POST /v1/plan``."""
        deadline = deadline_of(context)
        started = time.monotonic()
        try:
            # Resolve once (off the loop: a first use loads the model) and plan that exact version.
            version, loaded = await asyncio.to_thread(self.service.loaded, request.model)
            agents = convert.agent_states(request.agents, loaded)
            result = await self.service.plan_async(
                version.ref, agents, convert.overrides(request.planner), deadline=deadline,
                only=list(request.plan_agents) or None,
            )
        except ComatError as exc:
            self._observe("Plan", started, exc)
            await abort(context, exc)
        self._observe("Plan", started)
        return convert.plan_response(result)

    async def PlanStream(
        self, request_iterator: AsyncIterator[pb.StreamRequest], context: grpc.aio.ServicerContext
    ) -> AsyncIterator[pb.StreamReply]:
        """One agent's stream of an episode session: ``open`` first, then one reply per ``step``."""
        handle: AgentHandle | None = None
        clean = False  # only an explicit close ends a stream cleanly: a cancelled call reads as a plain EOF
        try:
            async for req in request_iterator:
                kind = req.WhichOneof("kind")
                if handle is None:
                    if kind != "open":
                        raise InvalidRequest("open: the first message of a stream must be open", "open")
                    handle = await self.sessions.open(convert.open_spec(req.open))
                elif kind == "close":
                    clean = True
                    break
                elif kind == "step":
                    started = time.monotonic()
                    try:
                        out = await handle.step(convert.step_input(req.step), deadline_of(context))
                    except ComatError as exc:
                        self._observe("PlanStream.step", started, exc)
                        raise
                    self._observe("PlanStream.step", started)
                    yield convert.stream_reply(out)
                else:
                    raise InvalidRequest("step: after open, every message is a step or the final close", "step")
        except ComatError as exc:
            await abort(context, exc)
        finally:  # closed, cancelled, failed or abandoned: the session must know this agent has gone
            if handle is not None:
                handle.detach(clean)

    async def _plan_agent(self, route: str, request: pb.AgentPlanRequest, context: grpc.aio.ServicerContext
                          ) -> pb.AgentPlanResponse:
        """One decentralized request, observed under ``route``; a comat error ends the call with its status."""
        started = time.monotonic()
        try:
            # Resolve once (off the loop) and plan that exact version, as Plan does.
            version, loaded = await asyncio.to_thread(self.service.loaded, request.model)
            state, messages = convert.agent_request(request, loaded)
            result = await self.service.plan_agent_async(
                version.ref, request.agent, state, messages, convert.overrides(request.planner),
                deadline=deadline_of(context),
            )
        except ComatError as exc:
            self._observe(route, started, exc)
            await abort(context, exc)
        self._observe(route, started)
        return convert.agent_plan_response(result)

    async def PlanAgent(self, request: pb.AgentPlanRequest, context: grpc.aio.ServicerContext
                        ) -> pb.AgentPlanResponse:
        """Decentralized: one agent from its own window and its neighbours' messages; no server-side state."""
        return await self._plan_agent("PlanAgent", request, context)

    async def PlanAgentStream(self, request_iterator: AsyncIterator[pb.AgentPlanRequest],
                              context: grpc.aio.ServicerContext) -> AsyncIterator[pb.AgentPlanResponse]:
        """One agent's steps on one stream, each request complete in itself: the server keeps nothing."""
        async for request in request_iterator:
            yield await self._plan_agent("PlanAgentStream", request, context)

    async def ListModels(self, request: pb.ListModelsRequest, context: grpc.aio.ServicerContext
                         ) -> pb.ListModelsResponse:
        """Every model name in the registry."""
        summaries = await asyncio.to_thread(self.service.registry.list_models)
        return pb.ListModelsResponse(models=[convert.model_summary(s) for s in summaries])

    async def GetModel(self, request: pb.GetModelRequest, context: grpc.aio.ServicerContext) -> pb.GetModelResponse:
        """One model name's versions (oldest first) and aliases, like REST; NOT_FOUND if it has none."""
        registry = self.service.registry

        def read() -> list[pb.ModelVersionInfo]:
            return [convert.model_version(v, registry.manifest(v.ref)) for v in registry.versions(request.name)]

        try:
            versions = await asyncio.to_thread(read)
        except ComatError as exc:
            await abort(context, exc)
        aliases = {a: v.version for v in versions for a in v.aliases}
        return pb.GetModelResponse(name=request.name, versions=versions, aliases=aliases)
