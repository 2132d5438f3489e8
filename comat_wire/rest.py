"""The REST wire, client side: request bodies, and the comat error a refused request stands for.

Plain JSON and numpy: :mod:`client.http` sends these with httpx, any other HTTP stack can too.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from comat_wire.agents import AgentState, Message
from comat_wire.errors import ComatError, InvalidRequest, error_with_code, make_error


def agent_json(agent: AgentState) -> dict[str, Any]:
    """One AgentState as the REST request's agent object."""
    return {
        "observation": np.asarray(agent.observation, np.float64).tolist(),
        "history": {
            "observations": np.asarray(agent.history_observations, np.float64).tolist(),
            "actions": np.asarray(agent.history_actions).tolist(),
            "rewards": np.asarray(agent.history_rewards, np.float64).tolist(),
        },
        "legal": None if agent.legal is None else np.asarray(agent.legal, bool).tolist(),
    }


def plan_body(
    model: str,
    agents: Sequence[AgentState],
    planner: Mapping[str, Any] | None = None,
    plan_agents: Sequence[int] | None = None,
    deadline_ms: float | None = None,
) -> dict[str, Any]:
    """The JSON body of ``POST /v1/plan``."""
    body: dict[str, Any] = {"model": model, "agents": [agent_json(a) for a in agents]}
    if planner:
        body["planner"] = dict(planner)
    if plan_agents is not None:
        body["plan_agents"] = list(plan_agents)
    if deadline_ms is not None:
        body["deadline_ms"] = deadline_ms
    return body


def error_of(status: int, body: bytes | str) -> ComatError:
    """The comat error a non-2xx response (its status and body) stands for.

    The body's ``error.code`` names it (the table of :mod:`comat_wire.errors`); 400, 413 (payload too large)
    and other 4xx refusals of the request itself are an :class:`InvalidRequest`, anything else a ComatError
    with the status.
    """
    try:
        doc = json.loads(body)
        err = doc.get("error") if isinstance(doc, dict) else None
    except ValueError:
        err = None
    err = err if isinstance(err, dict) else {}
    text = body.decode(errors="replace") if isinstance(body, bytes) else body
    message = str(err.get("message") or f"HTTP {status}: {text[:200]}")
    field = err.get("field")
    cls = error_with_code(err.get("code"))
    if cls is not None:
        return make_error(cls, message, field)
    if status in (400, 413, 422):
        return InvalidRequest(message, field)
    return ComatError(f"HTTP {status}: {message}")


def agent_plan_body(model: str, agent: int, state: AgentState, messages: Sequence[Message] = (),
                    planner: Mapping[str, Any] | None = None, deadline_ms: float | None = None) -> dict[str, Any]:
    """The JSON body of ``POST /v1/plan/agent``."""
    body: dict[str, Any] = {
        "model": model, "agent": agent, "state": agent_json(state),
        "messages": [{"sender": int(m.sender), "context": np.asarray(m.context, np.float64).tolist(),
                      "valid": np.asarray(m.valid, bool).tolist()} for m in messages],
    }
    if planner:
        body["planner"] = dict(planner)
    if deadline_ms is not None:
        body["deadline_ms"] = deadline_ms
    return body


def agent_answer(doc: Mapping[str, Any], agent: int) -> dict[str, Any]:
    """A ``POST /v1/plan/agent`` response with its ``messages`` as :class:`Message` objects (from ``agent``)."""
    out = dict(doc)
    out["messages"] = [Message(agent, int(m["receiver"]), np.asarray(m["context"], np.float32),
                               np.asarray(m["valid"], bool)) for m in doc.get("messages", [])]
    return out
