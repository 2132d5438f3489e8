"""REST client of the planning service (httpx), sync and async, raising comat's own error types.

    with PlannerHttpClient("http://127.0.0.1:8000") as client:
        plan = client.plan("halfcheetah-medium@default", agents, planner={"beam_width": 16, "seed": 0})
        actions = [a["action"] for a in plan["agents"]]

Refusals raise the error the body's code names, from the one table of :mod:`comat_wire.errors` (404
ModelNotFound, 422 InvalidRequest with its ``field``, 429 QueueFull, 503 ``unavailable`` ServiceClosed, 503
``registry_unavailable`` RegistryUnavailable, 504 DeadlineExceeded, ...); 400 and 413 are InvalidRequest too,
anything else unexpected a ComatError. It loads neither torch nor
MuJoCo (the client-only install of ``docs/service.md``).
"""

from __future__ import annotations

from typing import Any

import httpx

from comat_wire.calls import called_with
from comat_wire.rest import agent_answer, agent_plan_body, error_of, plan_body


def raise_for_error(response: httpx.Response) -> None:
    """Raise the comat error a non-2xx response stands for (:func:`comat_wire.rest.error_of`)."""
    if not response.is_success:
        raise error_of(response.status_code, response.content)


class PlannerHttpClient:
    """Blocking client; one connection pool, reused across calls. ``token``: the server's ``--api-token``."""

    def __init__(self, base_url: str, timeout: float = 30.0, token: str | None = None) -> None:
        headers = {"Authorization": f"Bearer {token}"} if token else None
        self._http = httpx.Client(base_url=base_url.rstrip("/"), timeout=timeout, headers=headers)

    @called_with(plan_body)
    def plan(self, body: dict[str, Any]) -> dict[str, Any]:
        """Plan one joint step (the arguments of :func:`~comat_wire.rest.plan_body`: model, agents, planner,
        plan_agents, deadline_ms); the response JSON ({"model", "agents", "timings"})."""
        return self._json("POST", "/v1/plan", body)

    @called_with(agent_plan_body)
    def plan_agent(self, body: dict[str, Any]) -> dict[str, Any]:
        """Decentralized: plan ``agent`` from its own ``state`` and the ``messages`` its neighbours sent it (the
        arguments of :func:`~comat_wire.rest.agent_plan_body`); the answer's ``messages``
        (:class:`~comat_wire.agents.Message`) go to the neighbours for the next step."""
        return agent_answer(self._json("POST", "/v1/plan/agent", body), body["agent"])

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

    def set_alias(self, name: str, alias: str, version: int, admin_token: str | None = None) -> dict[str, Any]:
        """Point ``name@alias`` at ``version`` (the server must have an admin token, sent here or as ``token``)."""
        headers = {"Authorization": f"Bearer {admin_token}"} if admin_token else None
        response = self._http.request("PUT", f"/v1/models/{name}/aliases/{alias}", json={"version": version},
                                      headers=headers)
        raise_for_error(response)
        data: dict[str, Any] = response.json()
        return data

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

    def __init__(self, base_url: str, timeout: float = 30.0, max_connections: int = 256,
                 token: str | None = None) -> None:
        limits = httpx.Limits(max_connections=max_connections, max_keepalive_connections=max_connections)
        headers = {"Authorization": f"Bearer {token}"} if token else None
        self._http = httpx.AsyncClient(base_url=base_url.rstrip("/"), timeout=timeout, limits=limits,
                                       headers=headers)

    @called_with(plan_body)
    async def plan(self, body: dict[str, Any]) -> dict[str, Any]:
        """Plan one joint step (the arguments of :meth:`PlannerHttpClient.plan`); the response JSON."""
        response = await self._http.post("/v1/plan", json=body)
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
