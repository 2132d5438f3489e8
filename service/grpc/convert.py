"""Server-side conversions between the ``comat.v1`` messages and comat's planning types.

Pure functions used by the servicer (message -> AgentState, PlanResult -> message). The client's side
(arguments -> message, message -> the REST-shaped dict) is :mod:`comat_wire.grpc.messages`. Malformed input
raises :class:`~comat_core.errors.InvalidRequest` naming the field.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from comat_core.artifact import LoadedModel
from comat_core.episode import AgentState
from comat_core.errors import InvalidRequest
from comat_core.planning.planner import AgentPlan
from comat_core.planning.service import PlanResult
from comat_core.registry import ModelSummary, ModelVersion
from comat_wire.agents import Message
from comat_wire.grpc._gen import planner_pb2 as pb
from comat_wire.grpc.messages import PLANNER_FIELDS, message_from_pb, message_to_pb, set_action, shape_to_pb
from comat_wire.models import ModelShape
from service.grpc.steps import OpenSpec, StepInput, StepOutput

# -- server side: messages in --


def _rows(values: Sequence[float], h: int, width: int, field: str) -> np.ndarray:
    """A flattened (h, width) field back to its rows (a wrong length is reported with the shape it implies)."""
    arr = np.asarray(values, dtype=np.float32)
    if h == 0:
        if arr.size:
            raise InvalidRequest(f"{field}: {arr.size} values but the history is empty (no rewards)", field)
        return arr.reshape(0, width)
    if arr.size % h:
        raise InvalidRequest(f"{field}: {arr.size} values do not make {h} rows (one per reward)", field)
    return arr.reshape(h, arr.size // h)


def agent_state(msg: pb.AgentInput, index: int | str, loaded: LoadedModel) -> AgentState:
    """One ``AgentInput`` as an :class:`AgentState` (the service checks it against the model's spec); errors
    name ``agents[index]``, or the field ``index`` when it is one (``state``)."""
    f = index if isinstance(index, str) else f"agents[{index}]"
    cfg, hist = loaded.config, msg.history
    h = len(hist.rewards)
    hobs = _rows(hist.observations, h, loaded.obs_dim, f"{f}.history.observations")
    if len(hist.actions) and len(hist.discrete_actions):
        raise InvalidRequest(f"{f}.history: set actions or discrete_actions, not both", f"{f}.history")
    acts: np.ndarray
    if loaded.env_spec.discrete and not len(hist.actions):
        acts = np.asarray(hist.discrete_actions, dtype=np.int64)
    elif len(hist.discrete_actions):
        raise InvalidRequest(
            f"{f}.history.discrete_actions: the model's actions are continuous (use history.actions)",
            f"{f}.history.discrete_actions",
        )
    else:
        acts = _rows(hist.actions, h, cfg.act_dim, f"{f}.history.actions")
    legal = np.asarray(msg.legal, dtype=bool) if len(msg.legal) else None
    obs = np.asarray(msg.observation, dtype=np.float32)
    return AgentState(obs, hobs, acts, np.asarray(hist.rewards, np.float32), legal)


def agent_states(agents: Sequence[pb.AgentInput], loaded: LoadedModel) -> list[AgentState]:
    """Every agent of a ``PlanRequest``, in order, for the model ``loaded``."""
    return [agent_state(a, i, loaded) for i, a in enumerate(agents)]


def overrides(msg: pb.PlannerOverrides) -> dict[str, Any]:
    """The fields set in ``msg`` (unset fields keep the planner's defaults)."""
    return {name: getattr(msg, name) for name in PLANNER_FIELDS if msg.HasField(name)}


def open_spec(msg: pb.StreamOpen) -> OpenSpec:
    """A stream's opening message."""
    return OpenSpec(
        session_id=msg.session_id,
        model=msg.model,
        agent=msg.agent,
        n_agents=msg.n_agents,
        planner=overrides(msg.planner),
        seed=msg.seed if msg.HasField("seed") else None,
    )


def step_input(msg: pb.StreamStep) -> StepInput:
    """A stream's step message (checked against the session's model by the session)."""
    taken: np.ndarray | int | None = None
    if len(msg.action_taken) and msg.HasField("discrete_action_taken"):
        raise InvalidRequest("step: set action_taken or discrete_action_taken, not both", "step.action_taken")
    if len(msg.action_taken):
        taken = np.asarray(msg.action_taken, dtype=np.float32)
    elif msg.HasField("discrete_action_taken"):
        taken = int(msg.discrete_action_taken)
    return StepInput(
        t=msg.t,
        observation=np.asarray(msg.observation, dtype=np.float32),
        reward=msg.reward if msg.HasField("reward") else None,
        legal=np.asarray(msg.legal, dtype=bool) if len(msg.legal) else None,
        action_taken=taken,
    )


# -- server side: messages out --


def timings(values: Mapping[str, float]) -> pb.Timings:
    """The service's timings (seconds) in milliseconds."""
    return pb.Timings(
        queue_ms=1e3 * float(values.get("queue_s", 0.0)),
        plan_ms=1e3 * float(values.get("plan_s", 0.0)),
        total_ms=1e3 * float(values.get("total_s", 0.0)),
        batch_size=int(values.get("batch_size", 0)),
    )


def agent_plan(plan: AgentPlan) -> pb.AgentPlan:
    msg = pb.AgentPlan(agent=plan.agent, predicted_return=float(plan.predicted_return))
    set_action(msg, plan.action)
    if plan.trajectory is not None:
        tr = plan.trajectory
        msg.trajectory.CopyFrom(pb.Trajectory(
            observations=np.asarray(tr["observations"], np.float64).reshape(-1).tolist(),
            actions=np.asarray(tr["actions"], np.float64).reshape(-1).tolist(),
            rewards=np.asarray(tr["rewards"], np.float64).reshape(-1).tolist(),
            values=np.asarray(tr["values"], np.float64).reshape(-1).tolist(),
        ))
    return msg


def plan_response(result: PlanResult) -> pb.PlanResponse:
    """A :class:`PlanResult` as a ``PlanResponse``."""
    return pb.PlanResponse(
        model=pb.ModelId(name=result.model, version=result.version),
        agents=[agent_plan(a) for a in result.agents],
        timings=timings(result.timings),
    )


def stream_reply(out: StepOutput) -> pb.StreamReply:
    """A session's answer to one step."""
    msg = pb.StreamReply(
        t=out.t,
        agent=out.agent,
        predicted_return=out.predicted_return,
        model=pb.ModelId(name=out.model, version=out.version),
        timings=timings(out.timings),
        wait_ms=1e3 * out.wait_s,
    )
    set_action(msg, out.action)
    return msg


def model_summary(summary: ModelSummary) -> pb.ModelSummary:
    return pb.ModelSummary(
        name=summary.name,
        n_versions=summary.n_versions,
        latest_version=summary.latest_version or 0,
        aliases=dict(summary.aliases),
        updated_at=summary.updated_at,
    )


def model_version(version: ModelVersion, manifest: Mapping[str, Any] | None = None) -> pb.ModelVersionInfo:
    """A version as a message; with its ``manifest``, the shapes a client builds requests with."""
    msg = pb.ModelVersionInfo(**version.to_dict())
    if manifest is not None:
        msg.shape.CopyFrom(shape_to_pb(ModelShape.from_config(manifest["model_config"], manifest["env_spec"])))
    return msg


def agent_request(msg: pb.AgentPlanRequest, loaded: LoadedModel) -> tuple[AgentState, list[Message]]:
    """A decentralized request's state and received messages (the service checks both against the model)."""
    state = agent_state(msg.state, "state", loaded)
    return state, [message_from_pb(m) for m in msg.messages]


def agent_plan_response(result: PlanResult) -> pb.AgentPlanResponse:
    """A decentralized :class:`PlanResult` as an ``AgentPlanResponse``."""
    return pb.AgentPlanResponse(
        model=pb.ModelId(name=result.model, version=result.version),
        agent=agent_plan(result.agents[0]),
        messages=[message_to_pb(m) for m in result.messages or []],
        timings=timings(result.timings),
    )
