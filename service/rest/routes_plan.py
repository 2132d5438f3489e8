"""``POST /v1/plan`` (and ``/plan``): decode, hand to the planning service, encode."""

from __future__ import annotations

from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Depends, Request

from comat_core.episode import AgentState
from comat_core.errors import InvalidRequest
from comat_core.planning.request import check_float32_range
from comat_core.planning.service import PlanningService, PlanResult
from comat_wire.agents import Message
from service.rest.deps import AppOptions, get_options, get_service, require_api
from service.rest.schemas import AgentIn, AgentPlanRequest, AgentPlanResponse, ErrorOut, PlanRequest, PlanResponse

router = APIRouter(tags=["plan"], dependencies=[Depends(require_api)])

ERRORS: dict[int | str, dict[str, Any]] = {
    400: {"model": ErrorOut, "description": "the body is not JSON"},
    401: {"model": ErrorOut, "description": "the server has an API token and the request did not send it"},
    404: {"model": ErrorOut, "description": "unknown model, version or alias"},
    413: {"model": ErrorOut, "description": "request body too large"},
    422: {"model": ErrorOut, "description": "malformed request (the field is named)"},
    429: {"model": ErrorOut, "description": "planning queue full: retry later"},
    500: {"model": ErrorOut, "description": "the model answered a non-finite action, predicted return or message "
          "(code non_finite_plan, naming the model version): the plan was withheld"},
    503: {"model": ErrorOut, "description": "the server is shutting down (unavailable), or the registry cannot be "
          "reached (registry_unavailable): retry"},
    504: {"model": ErrorOut, "description": "deadline passed before the plan was ready"},
}


def to_agent_state(agent: AgentIn) -> AgentState:
    """One request agent as the planner's AgentState (shapes are checked by the service)."""
    h = agent.history
    actions = h.actions
    discrete = bool(actions) and isinstance(actions[0], int)
    return AgentState(
        observation=np.asarray(agent.observation, np.float64),
        history_observations=_ragged_ok(h.observations, np.float64),
        history_actions=_ragged_ok(actions, np.int64) if discrete else _ragged_ok(actions, np.float64),
        history_rewards=np.asarray(h.rewards, np.float64),
        legal=None if agent.legal is None else np.asarray(agent.legal, bool),
    )


def _ragged_ok(rows: list[Any], dtype: type) -> Any:
    """An array, or the nested lists unchanged when ragged or out of range (the service then names the field,
    the shape or the range). JSON's numbers are read as float64 so the range check sees what was sent."""
    try:
        return np.asarray(rows, dtype)
    except (ValueError, OverflowError):
        return rows


def _agent_json(a: Any) -> dict[str, Any]:
    return {
        "agent": a.agent,
        "action": int(a.action) if isinstance(a.action, int | np.integer) else np.asarray(a.action).tolist(),
        "predicted_return": float(a.predicted_return),
        "trajectory": a.trajectory,
    }


def _timings_json(result: PlanResult) -> dict[str, Any]:
    t = result.timings
    return {
        "queue_ms": t["queue_s"] * 1e3,
        "plan_ms": t["plan_s"] * 1e3,
        "total_ms": t["total_s"] * 1e3,
        "batch_size": int(t["batch_size"]),
    }


def to_response(result: PlanResult) -> dict[str, Any]:
    """A PlanResult as the response JSON (milliseconds)."""
    return {
        "model": {"name": result.model, "version": result.version},
        "agents": [_agent_json(a) for a in result.agents],
        "timings": _timings_json(result),
    }


@router.post("/v1/plan", response_model=PlanResponse, responses=ERRORS, summary="Plan one joint step")
@router.post("/plan", response_model=PlanResponse, responses=ERRORS, include_in_schema=False)
async def plan(
    body: PlanRequest,
    request: Request,
    service: Annotated[PlanningService, Depends(get_service)],
    options: Annotated[AppOptions, Depends(get_options)],
) -> dict[str, Any]:
    """Plan the next action of every agent (or of ``plan_agents``); the other agents give context only."""
    arrival: float = request.state.arrival
    deadline = None if body.deadline_ms is None else arrival + body.deadline_ms / 1000.0
    result = await service.plan_async(
        body.model or options.default_model,
        [to_agent_state(a) for a in body.agents],
        body.planner.overrides(),
        deadline=deadline,
        only=body.plan_agents,
    )
    return to_response(result)


@router.post("/v1/plan/agent", response_model=AgentPlanResponse, responses=ERRORS,
             summary="Plan one agent from its own window and its neighbours' messages (decentralized)")
async def plan_agent(
    body: AgentPlanRequest,
    request: Request,
    service: Annotated[PlanningService, Depends(get_service)],
    options: Annotated[AppOptions, Depends(get_options)],
) -> dict[str, Any]:
    """The agent's action (bit for bit what the joint plan gives it) and the messages it sends its neighbours
    for the next step. Needs no server-side state: any replica can answer any step."""
    arrival: float = request.state.arrival
    deadline = None if body.deadline_ms is None else arrival + body.deadline_ms / 1000.0
    state = to_agent_state(body.state)
    messages = [Message(m.sender, body.agent, _matrix(m.context, f"messages[{k}].context"), np.asarray(m.valid, bool))
                for k, m in enumerate(body.messages)]
    result = await service.plan_agent_async(body.model or options.default_model, body.agent, state, messages,
                                            body.planner.overrides(), deadline=deadline)
    return {
        "model": {"name": result.model, "version": result.version},
        "agent": _agent_json(result.agents[0]),
        "messages": [{"receiver": m.receiver, "context": np.asarray(m.context).tolist(),
                      "valid": np.asarray(m.valid).tolist()} for m in result.messages or []],
        "timings": _timings_json(result),
    }


def _matrix(rows: list[list[float]], field: str) -> np.ndarray:
    """Rows of floats as a matrix; ragged rows are a 422 naming the field."""
    if len({len(r) for r in rows}) > 1:
        raise InvalidRequest(f"{field}: every row has the same length (the model's message_shape)", field)
    if not (rows and rows[0]):
        return np.zeros((len(rows), 0), np.float32)
    wide = np.asarray(rows, np.float64)
    if np.isfinite(wide).all():  # a NaN or infinity is named by the message check
        check_float32_range(wide, field)
    return wide.astype(np.float32)
