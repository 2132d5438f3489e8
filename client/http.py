"""REST client of the planning service (httpx), sync and async, raising comat's own error types.

    with PlannerHttpClient("http://127.0.0.1:8000") as client:
        plan = client.plan("halfcheetah-medium@default", agents, planner={"beam_width": 16, "seed": 0})
        actions = [a["action"] for a in plan["agents"]]

Statuses map back to :mod:`comat_core.errors`: 404 ModelNotFound, 413 and 422 InvalidRequest (with its
``field``), 429 QueueFull, 504 DeadlineExceeded; anything else unexpected is a ComatError.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import httpx
import numpy as np

from comat_core.episode import AgentState
from comat_core.errors import ComatError, DeadlineExceeded, InvalidRequest, ModelNotFound, QueueFull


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


def raise_for_error(response: httpx.Response) -> None:
    """Raise the comat error a non-2xx response stands for."""
    if response.is_success:
        return
    try:
        err = response.json().get("error", {})
    except ValueError:
        err = {}
    message = err.get("message") or f"HTTP {response.status_code}: {response.text[:200]}"
    status = response.status_code
    if status == 404:
        raise ModelNotFound(message)
    if status in (413, 422):
        raise InvalidRequest(message, err.get("field"))
    if status == 429:
        raise QueueFull(message)
    if status == 504:
        raise DeadlineExceeded(message)
    raise ComatError(f"HTTP {status}: {message}")


class PlannerHttpClient:
    """Blocking client; one connection pool, reused across calls."""

    def __init__(self, base_url: str, timeout: float = 30.0) -> None:
        self._http = httpx.Client(base_url=base_url.rstrip("/"), timeout=timeout)

    def plan(
        self,
        model: str,
        agents: Sequence[AgentState],
        planner: Mapping[str, Any] | None = None,
        plan_agents: Sequence[int] | None = None,
        deadline_ms: float | None = None,
    ) -> dict[str, Any]:
        """Plan one joint step; the response JSON ({"model", "agents", "timings"})."""
        return self._json("POST", "/v1/plan", plan_body(model, agents, planner, plan_agents, deadline_ms))

    def models(self) -> list[dict[str, Any]]:
        """Every model in the server's registry (name, n_versions, latest_version, aliases)."""
        models: list[dict[str, Any]] = self._json("GET", "/v1/models")["models"]
        return models

    def model(self, name: str) -> dict[str, Any]:
        """One model's versions and aliases."""
        return self._json("GET", f"/v1/models/{name}")

    def version(self, name: str, version: int) -> dict[str, Any]:
        """One version, with its env spec and model config."""
        return self._json("GET", f"/v1/models/{name}/versions/{version}")

    def set_alias(self, name: str, alias: str, version: int) -> dict[str, Any]:
        """Point ``name@alias`` at ``version``."""
        return self._json("PUT", f"/v1/models/{name}/aliases/{alias}", {"version": version})

    def ready(self) -> bool:
        """Whether ``/readyz`` says the server can plan with its default model."""
        try:
            return self._http.get("/readyz").status_code == 200
        except httpx.TransportError:
            return False

    def _json(self, method: str, path: str, body: Any = None) -> dict[str, Any]:
        response = self._http.request(method, path, json=body)
        raise_for_error(response)
        data: dict[str, Any] = response.json()
        return data

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> PlannerHttpClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class AsyncPlannerHttpClient:
    """The same over ``httpx.AsyncClient``, for many concurrent requests from one event loop."""

    def __init__(self, base_url: str, timeout: float = 30.0, max_connections: int = 256) -> None:
        limits = httpx.Limits(max_connections=max_connections, max_keepalive_connections=max_connections)
        self._http = httpx.AsyncClient(base_url=base_url.rstrip("/"), timeout=timeout, limits=limits)

    async def plan(
        self,
        model: str,
        agents: Sequence[AgentState],
        planner: Mapping[str, Any] | None = None,
        plan_agents: Sequence[int] | None = None,
        deadline_ms: float | None = None,
    ) -> dict[str, Any]:
        """Plan one joint step; the response JSON."""
        response = await self._http.post("/v1/plan", json=plan_body(model, agents, planner, plan_agents, deadline_ms))
        raise_for_error(response)
        data: dict[str, Any] = response.json()
        return data

    async def models(self) -> list[dict[str, Any]]:
        response = await self._http.get("/v1/models")
        raise_for_error(response)
        models: list[dict[str, Any]] = response.json()["models"]
        return models

    async def close(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> AsyncPlannerHttpClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()
