"""Synchronous gRPC client of the planning service: unary plans, model listing, and per-agent episode streams.

``PlannerGrpcClient.plan`` answers with the same dict as the REST client (``client.http``), so evaluation code is
transport agnostic. ``agent_stream`` opens one agent's ``PlanStream`` into an episode session: each
``AgentStream.step`` sends that agent's step and waits for its action. Failed calls raise comat's errors
(ModelNotFound, InvalidRequest with its field, QueueFull, DeadlineExceeded, SessionAborted).
"""

from __future__ import annotations

import queue
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any, NamedTuple, TypeVar

import grpc
import numpy as np

from comat_wire.agents import AgentState, Message
from comat_wire.calls import called_with
from comat_wire.grpc import messages as convert
from comat_wire.grpc._gen import planner_pb2 as pb
from comat_wire.grpc._gen import planner_pb2_grpc as pb_grpc
from comat_wire.grpc.status import error_from_rpc

Reply = TypeVar("Reply")


class AgentStream:
    """One agent's stream of an episode session; use :meth:`PlannerGrpcClient.agent_stream` to open one.

    Not thread-safe: drive each stream from one thread (different streams may run in different threads).
    """

    def __init__(self, stub: pb_grpc.PlannerStub, open_msg: pb.StreamOpen, timeout_s: float | None = None) -> None:
        self._requests: queue.Queue[pb.StreamRequest | None] = queue.Queue()  # None: end the requests
        self._requests.put(pb.StreamRequest(open=open_msg))
        self._call = stub.PlanStream(self._iterate(), timeout=timeout_s)
        self._replies: Iterator[pb.StreamReply] = iter(self._call)
        self.agent = open_msg.agent
        self.t = 0
        """The next step's index."""
        self._closed = False

    def _iterate(self) -> Iterator[pb.StreamRequest]:
        """The request side of the call, fed by :meth:`step`; ends on close, cancel, or once the call is over."""
        while True:
            try:
                item = self._requests.get(timeout=1.0)
            except queue.Empty:
                call = getattr(self, "_call", None)
                if call is not None and not call.is_active():  # abandoned without close: do not block forever
                    return
                continue
            if item is None:
                return
            yield item

    def step(
        self,
        observation: Sequence[float] | np.ndarray,
        reward: float | None = None,
        legal: Sequence[bool] | np.ndarray | None = None,
        action_taken: Sequence[float] | np.ndarray | int | None = None,
    ) -> dict[str, Any]:
        """Send this agent's step and wait for its action.

        ``reward`` is the team reward after the previous step (None at t = 0); ``action_taken`` the action
        executed at the previous step when it was not the planned one (a discrete index or an (act_dim,) vector).
        Returns ``{"t", "agent", "action", "predicted_return", "model": {"name", "version"}, "timings"}``.
        """
        if self._closed:
            raise RuntimeError("the stream is closed")
        msg = pb.StreamStep(t=self.t, observation=np.asarray(observation, np.float32).reshape(-1).tolist())
        if reward is not None:
            msg.reward = float(reward)
        if legal is not None:
            msg.legal.extend(np.asarray(legal, bool).reshape(-1).tolist())
        if isinstance(action_taken, int | np.integer):
            msg.discrete_action_taken = int(action_taken)
        elif action_taken is not None:
            msg.action_taken.extend(np.asarray(action_taken, np.float32).reshape(-1).tolist())
        self._requests.put(pb.StreamRequest(step=msg))
        try:
            reply = next(self._replies)
        except grpc.RpcError as err:
            self._closed = True
            raise error_from_rpc(err) from None
        except StopIteration:
            self._closed = True
            raise RuntimeError("the server ended the stream without answering") from None
        self.t += 1
        return convert.reply_dict(reply)

    def close(self) -> None:
        """End this agent's part of the episode (``close``) and wait for the server to finish the stream."""
        if self._closed:
            return
        self._closed = True
        self._requests.put(pb.StreamRequest(close=pb.StreamClose()))
        self._requests.put(None)
        try:
            for _ in self._replies:
                pass
        except grpc.RpcError as err:
            if err.code() != grpc.StatusCode.CANCELLED:
                raise error_from_rpc(err) from None

    def cancel(self) -> None:
        """Abandon the stream at once (the server closes the whole session, like a vanished client)."""
        self._closed = True
        self._call.cancel()
        self._requests.put(None)

    def __enter__(self) -> AgentStream:
        return self

    def __exit__(self, *exc: object) -> None:
        if exc[0] is None:
            self.close()
        else:
            self.cancel()


class AgentPlanStream:
    """One agent's ``PlanAgentStream``: :meth:`step` sends a complete request and waits for its answer."""

    def __init__(self, stub: pb_grpc.PlannerStub, timeout_s: float | None = None) -> None:
        self._requests: queue.Queue[pb.AgentPlanRequest | None] = queue.Queue()
        self._call = stub.PlanAgentStream(iter(self._requests.get, None), timeout=timeout_s)
        self._replies: Iterator[pb.AgentPlanResponse] = iter(self._call)

    @called_with(convert.agent_plan_request)
    def step(self, request: pb.AgentPlanRequest) -> dict[str, Any]:
        """This step's answer (the arguments of :meth:`PlannerGrpcClient.plan_agent` but its timeout), shaped like
        :meth:`PlannerGrpcClient.plan_agent`'s."""
        self._requests.put(request)
        try:
            return convert.agent_response_dict(next(self._replies))
        except grpc.RpcError as err:
            raise error_from_rpc(err) from None

    def close(self) -> None:
        """End the stream (the server answers every step sent before)."""
        self._requests.put(None)
        for _ in self._replies:  # drain to the end of the call
            pass


class _BearerToken(grpc.UnaryUnaryClientInterceptor, grpc.UnaryStreamClientInterceptor,
                   grpc.StreamUnaryClientInterceptor, grpc.StreamStreamClientInterceptor):
    """Adds ``authorization: Bearer <token>`` to every call of the channel (streams included)."""

    def __init__(self, token: str) -> None:
        self._pair = ("authorization", f"Bearer {token}")

    def _details(self, details: Any) -> Any:
        return _Details(details.method, details.timeout, [*(details.metadata or ()), self._pair],
                        details.credentials, details.wait_for_ready, details.compression)

    def intercept_unary_unary(self, continuation: Any, details: Any, request: Any) -> Any:
        return continuation(self._details(details), request)

    def intercept_unary_stream(self, continuation: Any, details: Any, request: Any) -> Any:
        return continuation(self._details(details), request)

    def intercept_stream_unary(self, continuation: Any, details: Any, requests: Any) -> Any:
        return continuation(self._details(details), requests)

    def intercept_stream_stream(self, continuation: Any, details: Any, requests: Any) -> Any:
        return continuation(self._details(details), requests)


class _Details(NamedTuple("_Details", [("method", str), ("timeout", Any), ("metadata", Any), ("credentials", Any),
                                        ("wait_for_ready", Any), ("compression", Any)]),
               grpc.ClientCallDetails):
    """The call's details with our metadata added (grpc's own type is not public)."""


class PlannerGrpcClient:
    """A client of one server, e.g. ``PlannerGrpcClient("127.0.0.1:50051")``; a context manager.
    ``token``: the server's ``--api-token``, sent with every call."""

    def __init__(self, target: str, *, max_message_bytes: int = 4 * 1024 * 1024, token: str | None = None) -> None:
        self.target = target
        self.channel = grpc.insecure_channel(
            target,
            options=[
                ("grpc.max_send_message_length", max_message_bytes),
                ("grpc.max_receive_message_length", max_message_bytes),
            ],
        )
        if token:
            self.channel = grpc.intercept_channel(self.channel, _BearerToken(token))
        self.stub = pb_grpc.PlannerStub(self.channel)

    def plan(
        self,
        model: str,
        agents: Sequence[AgentState],
        planner: Mapping[str, Any] | None = None,
        plan_agents: Sequence[int] | None = None,
        timeout_s: float | None = None,
    ) -> dict[str, Any]:
        """Plan the next action of ``plan_agents`` (default all); the answer is shaped like the REST response.

        ``timeout_s`` is the call's gRPC deadline (the server stops trying once it passes).
        """
        request = convert.plan_request(model, agents, planner, plan_agents)
        return convert.response_dict(self._call(self.stub.Plan, request, timeout_s))

    def plan_agent(
        self,
        model: str,
        agent: int,
        state: AgentState,
        messages: Sequence[Message] = (),
        planner: Mapping[str, Any] | None = None,
        timeout_s: float | None = None,
    ) -> dict[str, Any]:
        """Decentralized: plan ``agent`` from its own ``state`` and the ``messages`` its neighbours sent it;
        the answer (shaped like REST ``POST /v1/plan/agent``) carries the messages it sends them next."""
        request = convert.agent_plan_request(model, agent, state, messages, planner)
        return convert.agent_response_dict(self._call(self.stub.PlanAgent, request, timeout_s))

    def models(self, timeout_s: float | None = 30.0) -> list[dict[str, Any]]:
        """Every model name: ``{"name", "n_versions", "latest_version", "aliases", "updated_at"}``."""
        response = self._call(self.stub.ListModels, pb.ListModelsRequest(), timeout_s)
        return [convert.summary_dict(m) for m in response.models]

    def model(self, name: str, timeout_s: float | None = 30.0) -> dict[str, Any]:
        """One model name: ``{"name", "versions": [...oldest first], "aliases"}``."""
        response = self._call(self.stub.GetModel, pb.GetModelRequest(name=name), timeout_s)
        return {
            "name": response.name,
            "versions": [convert.version_dict(v) for v in response.versions],
            "aliases": dict(response.aliases),
        }

    def agent_stream(
        self,
        session_id: str,
        model: str,
        agent: int,
        n_agents: int,
        planner: Mapping[str, Any] | None = None,
        seed: int | None = None,
        timeout_s: float | None = None,
    ) -> AgentStream:
        """Open agent ``agent``'s stream into episode session ``session_id`` (created by its first stream).

        With a session ``seed`` s, step t is planned with seed ``step_seed(s, t)``. ``timeout_s`` bounds the whole
        stream. An invalid opening is reported by the first :meth:`AgentStream.step`.
        """
        open_msg = pb.StreamOpen(session_id=session_id, model=model, agent=agent, n_agents=n_agents,
                                 planner=convert.planner_message(planner))
        if seed is not None:
            open_msg.seed = seed
        return AgentStream(self.stub, open_msg, timeout_s)

    def agent_plan_stream(self, timeout_s: float | None = None) -> AgentPlanStream:
        """A ``PlanAgentStream``: one agent's decentralized steps on one stream (the server keeps no state)."""
        return AgentPlanStream(self.stub, timeout_s)

    @staticmethod
    def _call(rpc: Callable[..., Reply], request: Any, timeout_s: float | None) -> Reply:
        """One unary call; a failed one raises the comat error its status stands for."""
        try:
            return rpc(request, timeout=timeout_s)
        except grpc.RpcError as err:
            raise error_from_rpc(err) from None

    def close(self) -> None:
        self.channel.close()

    def __enter__(self) -> PlannerGrpcClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
