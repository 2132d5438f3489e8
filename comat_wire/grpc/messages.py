"""Client-side conversions of the ``comat.v1`` messages: call arguments in, REST-shaped dicts out.

The gRPC client (``client.grpc``) builds its requests and reads its answers here, so a gRPC answer has the shape
of the REST one. Malformed arguments raise :class:`~comat_wire.errors.InvalidRequest` naming the field. The
server's side (messages to comat's planning types) is ``service.grpc.convert``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import fields
from typing import Any

import numpy as np

from comat_wire.agents import AgentState, Message
from comat_wire.errors import InvalidRequest
from comat_wire.grpc._gen import planner_pb2 as pb
from comat_wire.models import ModelShape

PLANNER_FIELDS = tuple(f.name for f in pb.PlannerOverrides.DESCRIPTOR.fields)
"""Every field of the contract's ``PlannerOverrides`` (the same names as PlannerConfig's: a test holds them equal)."""
SHAPE_FIELDS = tuple(f.name for f in fields(ModelShape) if f.name != "message_shape")
"""The fields :class:`~comat_wire.models.ModelShape` and the ``ModelShape`` message share by name (the message
spells ``message_shape`` as ``message_len`` and ``message_dim``: a test holds the two equal)."""


def set_action(msg: pb.AgentPlan | pb.StreamReply, action: np.ndarray | int) -> None:
    """Write an action into its message: a discrete index, or a float vector."""
    if isinstance(action, int | np.integer):
        msg.discrete_action = int(action)
    else:
        msg.action.extend(np.asarray(action, dtype=np.float32).reshape(-1).tolist())


def planner_message(planner: Mapping[str, Any] | None) -> pb.PlannerOverrides:
    """Planner overrides as a message; an unknown key raises InvalidRequest ``planner.<key>``."""
    msg = pb.PlannerOverrides()
    for key, value in (planner or {}).items():
        if key not in PLANNER_FIELDS:
            raise InvalidRequest(
                f"planner.{key}: unknown planner setting (known: {', '.join(sorted(PLANNER_FIELDS))})",
                f"planner.{key}",
            )
        if value is not None:
            try:
                setattr(msg, key, value)
            except (TypeError, ValueError) as exc:
                raise InvalidRequest(f"planner.{key}: {exc}", f"planner.{key}") from exc
    return msg


def agent_input(state: AgentState) -> pb.AgentInput:
    """An :class:`AgentState` as an ``AgentInput`` (discrete histories go to ``discrete_actions``)."""
    acts = np.asarray(state.history_actions)
    hist = pb.History(
        observations=np.asarray(state.history_observations, np.float32).reshape(-1).tolist(),
        rewards=np.asarray(state.history_rewards, np.float32).reshape(-1).tolist(),
    )
    if acts.ndim == 1 and acts.dtype.kind in "iu":
        hist.discrete_actions.extend(acts.tolist())
    else:
        hist.actions.extend(acts.astype(np.float32).reshape(-1).tolist())
    legal = [] if state.legal is None else np.asarray(state.legal, bool).reshape(-1).tolist()
    return pb.AgentInput(
        observation=np.asarray(state.observation, np.float32).reshape(-1).tolist(), history=hist, legal=legal
    )


def plan_request(
    model: str,
    agents: Sequence[AgentState],
    planner: Mapping[str, Any] | None = None,
    plan_agents: Sequence[int] | None = None,
) -> pb.PlanRequest:
    """The arguments of a plan call as a ``PlanRequest``."""
    return pb.PlanRequest(
        model=model,
        agents=[agent_input(a) for a in agents],
        plan_agents=list(plan_agents or []),
        planner=planner_message(planner),
    )


def _action(msg: pb.AgentPlan | pb.StreamReply) -> list[float] | int:
    return int(msg.discrete_action) if msg.HasField("discrete_action") else list(msg.action)


def _timings_dict(msg: pb.Timings) -> dict[str, float]:
    return {"queue_ms": msg.queue_ms, "plan_ms": msg.plan_ms, "total_ms": msg.total_ms,
            "batch_size": msg.batch_size}


def _trajectory_dict(msg: pb.Trajectory) -> dict[str, Any]:
    n = len(msg.rewards)
    return {
        "observations": np.asarray(msg.observations).reshape(n, -1).tolist() if n else [],
        "actions": np.asarray(msg.actions).reshape(n, -1).tolist() if n else [],
        "rewards": list(msg.rewards),
        "values": list(msg.values),
    }


def response_dict(msg: pb.PlanResponse) -> dict[str, Any]:
    """A ``PlanResponse`` shaped exactly like the REST ``POST /v1/plan`` response JSON."""
    return {
        "model": {"name": msg.model.name, "version": msg.model.version},
        "agents": [
            {
                "agent": a.agent,
                "action": _action(a),
                "predicted_return": a.predicted_return,
                "trajectory": _trajectory_dict(a.trajectory) if a.HasField("trajectory") else None,
            }
            for a in msg.agents
        ],
        "timings": _timings_dict(msg.timings),
    }


def reply_dict(msg: pb.StreamReply) -> dict[str, Any]:
    """A ``StreamReply`` as the streaming client's step dict."""
    return {
        "t": msg.t,
        "agent": msg.agent,
        "action": _action(msg),
        "predicted_return": msg.predicted_return,
        "model": {"name": msg.model.name, "version": msg.model.version},
        "timings": {**_timings_dict(msg.timings), "wait_ms": msg.wait_ms},
    }


def summary_dict(msg: pb.ModelSummary) -> dict[str, Any]:
    return {
        "name": msg.name,
        "n_versions": msg.n_versions,
        "latest_version": msg.latest_version or None,
        "aliases": dict(msg.aliases),
        "updated_at": msg.updated_at,
    }


def version_dict(msg: pb.ModelVersionInfo) -> dict[str, Any]:
    """Shaped like ``ModelVersion.to_dict()``."""
    return {
        "name": msg.name,
        "version": msg.version,
        "weights_sha256": msg.weights_sha256,
        "manifest_sha256": msg.manifest_sha256,
        "weights_size": msg.weights_size,
        "created_at": msg.created_at,
        "aliases": list(msg.aliases),
        "tags": dict(msg.tags),
        "metrics": dict(msg.metrics),
        "shape": shape_from_pb(msg.shape).to_dict() if msg.HasField("shape") else None,
    }


def shape_to_pb(shape: ModelShape) -> pb.ModelShape:
    """A :class:`~comat_wire.models.ModelShape` as its message (no context: a 0 x 0 message shape)."""
    tc, d = shape.message_shape or (0, 0)
    return pb.ModelShape(**{name: getattr(shape, name) for name in SHAPE_FIELDS}, message_len=tc, message_dim=d)


def shape_from_pb(msg: pb.ModelShape) -> ModelShape:
    """A ``ModelShape`` message back as the dataclass."""
    return ModelShape(**{name: getattr(msg, name) for name in SHAPE_FIELDS},
                      message_shape=(msg.message_len, msg.message_dim) if msg.message_len else None)


def message_to_pb(m: Message) -> pb.ContextMessage:
    """A :class:`Message` as a ``ContextMessage`` (context flattened row-major)."""
    return pb.ContextMessage(sender=int(m.sender), receiver=int(m.receiver),
                             context=np.asarray(m.context, np.float32).reshape(-1).tolist(),
                             valid=np.asarray(m.valid, bool).reshape(-1).tolist())


def message_from_pb(msg: pb.ContextMessage) -> Message:
    """A ``ContextMessage`` back as a :class:`Message` of (Tc, D) floats (Tc = the number of valid flags)."""
    tc = len(msg.valid)
    context = np.asarray(msg.context, np.float32)
    if tc == 0 or context.size % tc:
        raise InvalidRequest(f"messages: {context.size} context values do not split into {tc} rows", "messages")
    return Message(int(msg.sender), int(msg.receiver), context.reshape(tc, -1), np.asarray(msg.valid, bool))


def agent_plan_request(model: str, agent: int, state: AgentState, messages: Sequence[Message] = (),
                       planner: Mapping[str, Any] | None = None) -> pb.AgentPlanRequest:
    """The arguments of a decentralized plan call as an ``AgentPlanRequest``."""
    return pb.AgentPlanRequest(model=model, agent=agent, state=agent_input(state),
                               messages=[message_to_pb(m) for m in messages], planner=planner_message(planner))


def agent_response_dict(msg: pb.AgentPlanResponse) -> dict[str, Any]:
    """An ``AgentPlanResponse`` shaped like the REST ``POST /v1/plan/agent`` response (messages as
    :class:`Message` objects, ready to hand to the neighbours)."""
    a = msg.agent
    return {
        "model": {"name": msg.model.name, "version": msg.model.version},
        "agent": {"agent": a.agent, "action": _action(a), "predicted_return": a.predicted_return,
                  "trajectory": _trajectory_dict(a.trajectory) if a.HasField("trajectory") else None},
        "messages": [message_from_pb(m) for m in msg.messages],
        "timings": _timings_dict(msg.timings),
    }
