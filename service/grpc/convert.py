"""Conversions between the ``comat.v1`` messages and comat's own types (AgentState, PlanResult, dicts).

Pure functions used by both the servicer (message -> AgentState, PlanResult -> message) and the client
(arguments -> message, message -> the REST-shaped dict), so the two transports answer in one shape.
Malformed input raises :class:`~comat_core.errors.InvalidRequest` naming the field.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from comat_core.artifact import LoadedModel
from comat_core.episode import AgentState
from comat_core.errors import InvalidRequest
from comat_core.planner import AgentPlan
from comat_core.planning import PlanResult
from comat_core.registry import ModelSummary, ModelVersion
from service.grpc._gen import planner_pb2 as pb
from service.grpc.steps import OpenSpec, StepInput, StepOutput

PLANNER_FIELDS = (
    "beam_width", "horizon", "n_expand", "cdf_act", "discount", "mode", "precision", "seed", "return_trajectory",
    "decoding",
)
"""Every field of ``PlannerOverrides`` (the same names as PlannerConfig's)."""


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


def agent_state(msg: pb.AgentInput, index: int, loaded: LoadedModel) -> AgentState:
    """One ``AgentInput`` as an :class:`AgentState` (the service checks it against the model's spec)."""
    f = f"agents[{index}]"
    cfg, hist = loaded.config, msg.history
    h = len(hist.rewards)
    hobs = _rows(hist.observations, h, cfg.obs_dim, f"{f}.history.observations")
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


def _set_action(msg: pb.AgentPlan | pb.StreamReply, action: np.ndarray | int) -> None:
    if isinstance(action, int | np.integer):
        msg.discrete_action = int(action)
    else:
        msg.action.extend(np.asarray(action, dtype=np.float32).reshape(-1).tolist())


def agent_plan(plan: AgentPlan) -> pb.AgentPlan:
    msg = pb.AgentPlan(agent=plan.agent, predicted_return=float(plan.predicted_return))
    _set_action(msg, plan.action)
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
    _set_action(msg, out.action)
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
        cfg, spec = manifest["model_config"], manifest["env_spec"]
        msg.shape.CopyFrom(pb.ModelShape(
            n_agents=int(cfg["n_agents"]), obs_dim=int(cfg["obs_dim"]), act_dim=int(cfg["act_dim"]),
            n_actions=int(cfg.get("n_actions") or 0), discrete=spec.get("action_kind") == "discrete",
            context_len=int(cfg["context_len"]), horizon=int(cfg["horizon"]),
        ))
    return msg


# -- client side: arguments in, dicts out --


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
        "shape": {
            "n_agents": msg.shape.n_agents, "obs_dim": msg.shape.obs_dim, "act_dim": msg.shape.act_dim,
            "n_actions": msg.shape.n_actions, "discrete": msg.shape.discrete,
            "context_len": msg.shape.context_len, "horizon": msg.shape.horizon,
        } if msg.HasField("shape") else None,
    }
