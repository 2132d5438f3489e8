"""The REST transport against a real uvicorn server on 127.0.0.1: plans, errors, models, metrics, bursts."""

from __future__ import annotations

import asyncio
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from servers import RestServer, agents_json, block_worker, make_agents, publish_tiny, rest_server

from client.http import AsyncPlannerHttpClient, PlannerHttpClient
from comat_core.errors import DeadlineExceeded, InvalidRequest, ModelNotFound, QueueFull
from comat_core.planning.service import PlanningService, ServiceConfig
from comat_core.registry import Registry
from service.rest.deps import AppOptions

FAST = {"beam_width": 4, "horizon": 1}
ADMIN = "test-admin-token"
AUTH = {"Authorization": f"Bearer {ADMIN}"}


@pytest.fixture
def service(registry: Registry) -> Iterator[PlanningService]:
    svc = PlanningService(registry, ServiceConfig(max_wait_ms=10.0, max_agents=8))
    yield svc
    svc.close()


@pytest.fixture
def server(service: PlanningService) -> Iterator[RestServer]:
    with rest_server(service, AppOptions(default_model="tiny", max_body_bytes=64 * 1024, admin_token=ADMIN)) as srv:
        yield srv


@pytest.fixture
def http(server: RestServer) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.url, timeout=10.0) as client:
        yield client


def plan_json(**overrides: Any) -> dict[str, Any]:
    body: dict[str, Any] = {"model": "tiny", "agents": agents_json(make_agents()), "planner": dict(FAST)}
    body.update(overrides)
    return body


def error_of(response: httpx.Response) -> dict[str, Any]:
    err: dict[str, Any] = response.json()["error"]
    assert set(err) == {"code", "message", "field"} and err["message"]
    return err


@pytest.mark.parametrize("path", ["/v1/plan", "/plan"])
def test_plan_shapes(http: httpx.Client, path: str) -> None:
    response = http.post(path, json=plan_json())
    assert response.status_code == 200, response.text
    data = response.json()
    assert data["model"] == {"name": "tiny", "version": 1}
    assert [a["agent"] for a in data["agents"]] == [0, 1]
    assert all(len(a["action"]) == 2 and a["trajectory"] is None for a in data["agents"])
    assert set(data["timings"]) == {"queue_ms", "plan_ms", "total_ms", "batch_size"}


def test_defaults_episode_start_and_trajectory(http: httpx.Client) -> None:
    body = {
        "agents": [{"observation": [0.1, 0.2, 0.3]}, {"observation": [0.0, 0.0, 1.0]}],
        "planner": {**FAST, "return_trajectory": True},
        "plan_agents": [1],
    }
    response = http.post("/v1/plan", json=body)  # default model, no history, one agent planned
    assert response.status_code == 200, response.text
    (agent,) = response.json()["agents"]
    assert agent["agent"] == 1
    assert len(agent["trajectory"]["actions"]) == 2  # the current step and one planned ahead


def test_seeded_plan_equals_service_plan(http: httpx.Client, service: PlanningService) -> None:
    agents = make_agents(h=2, seed=5)
    response = http.post("/v1/plan", json=plan_json(agents=agents_json(agents), planner={**FAST, "seed": 9}))
    direct = service.plan("tiny", agents, {**FAST, "seed": 9})
    for got, want in zip(response.json()["agents"], direct.agents, strict=True):
        np.testing.assert_allclose(got["action"], want.action, rtol=0, atol=0)
        assert got["predicted_return"] == pytest.approx(want.predicted_return)


def test_unknown_model_is_404(http: httpx.Client) -> None:
    for ref in ("nope", "tiny:7", "tiny@prod"):
        response = http.post("/v1/plan", json=plan_json(model=ref))
        assert response.status_code == 404
        assert error_of(response)["code"] == "model_not_found"
    assert http.get("/v1/models/nope").status_code == 404
    assert http.get("/v1/models/tiny/versions/3").status_code == 404


def _nan_body() -> str:
    body = plan_json()
    body["agents"][0]["observation"][1] = float("nan")
    return json.dumps(body)  # Python writes NaN, which JSON parsers may or may not accept


@pytest.mark.parametrize(
    ("change", "field"),
    [
        (lambda b: b["agents"][0].update(observation=[1.0, 2.0]), "agents[0].observation"),
        (lambda b: b["agents"][1]["history"].update(actions=[[1.0, 2.0, 3.0]]), "agents[1].history.actions"),
        (lambda b: b["agents"][0].pop("observation"), "agents[0].observation"),
        (lambda b: b["agents"][0].update(observation=["x", 1, 2]), "agents[0].observation[0]"),
        (
            lambda b: b["agents"][0]["history"].update(
                observations=[[0.0] * 3] * 3, actions=[[0.0] * 2] * 3, rewards=[0.0] * 3
            ),
            "agents[0].history",
        ),
        (lambda b: b["planner"].update(beam_widht=3), "planner.beam_widht"),
        (lambda b: b["planner"].update(beam_width=0), "planner.beam_width"),
        (lambda b: b["planner"].update(horizon=5), "planner.horizon"),
        (lambda b: b["planner"].update(mode="best"), "planner.mode"),
        (lambda b: b.update(agents=b["agents"][:1]), "agents"),
        (lambda b: b.update(agents=b["agents"] * 5), "agents"),  # 10 agents > max_agents 8
        (lambda b: b.update(plan_agents=[0, 2]), "plan_agents"),
        (lambda b: b.update(deadline_ms=-1), "deadline_ms"),
        (lambda b: b.update(extra=1), "extra"),
    ],
)
def test_malformed_requests_are_422_naming_the_field(http: httpx.Client, change: Any, field: str) -> None:
    body = plan_json()
    change(body)
    response = http.post("/v1/plan", json=body)
    assert response.status_code == 422, response.text
    err = error_of(response)
    assert (err["code"], err["field"]) == ("invalid_request", field)


def test_nan_is_422_naming_the_field(http: httpx.Client) -> None:
    response = http.post("/v1/plan", content=_nan_body(), headers={"content-type": "application/json"})
    assert response.status_code == 422
    assert error_of(response)["field"].startswith("agents[0].observation")


def test_not_json_is_422(http: httpx.Client) -> None:
    response = http.post("/v1/plan", content=b"{not json", headers={"content-type": "application/json"})
    assert response.status_code == 422
    assert error_of(response)["code"] == "invalid_request"


def test_oversized_body_is_413(http: httpx.Client) -> None:
    body = plan_json()
    body["agents"][0]["history"]["observations"] = [[0.5] * 3] * 10_000  # ~150 kB > the 64 KiB limit
    response = http.post("/v1/plan", json=body)
    assert response.status_code == 413
    assert error_of(response)["code"] == "payload_too_large" and "65536 bytes" in error_of(response)["message"]

    def chunks() -> Iterator[bytes]:  # no content-length: the limit holds for chunked bodies too
        data = json.dumps(body).encode()
        for i in range(0, len(data), 8192):
            yield data[i : i + 8192]

    response = http.post("/v1/plan", content=chunks(), headers={"content-type": "application/json"})
    assert response.status_code == 413
    assert http.post("/v1/plan", json=plan_json()).status_code == 200  # the server is fine afterwards


def test_full_queue_is_429(registry: Registry) -> None:
    with PlanningService(registry, ServiceConfig(max_queue=1, max_wait_ms=0.0)) as svc, rest_server(svc) as srv:
        release = block_worker(svc)
        queued = svc.submit("tiny", make_agents(), FAST)
        response = httpx.post(f"{srv.url}/v1/plan", json=plan_json(), timeout=10)
        assert response.status_code == 429
        assert error_of(response)["code"] == "queue_full"
        with PlannerHttpClient(srv.url) as client, pytest.raises(QueueFull):
            client.plan("tiny", make_agents(), FAST)
        release.set()
        assert len(queued.result(10).agents) == 2


def test_deadline_is_504(registry: Registry) -> None:
    with PlanningService(registry, ServiceConfig(max_wait_ms=0.0)) as svc, rest_server(svc) as srv:
        release = block_worker(svc)  # held for up to 10 s: an answer within the 5 s timeout came at the deadline
        response = httpx.post(f"{srv.url}/v1/plan", json=plan_json(deadline_ms=100), timeout=5)
        assert response.status_code == 504
        assert error_of(response)["code"] == "deadline_exceeded"
        with PlannerHttpClient(srv.url) as client, pytest.raises(DeadlineExceeded):
            client.plan("tiny", make_agents(), FAST, deadline_ms=0)
        release.set()


def test_model_endpoints_and_alias_move(http: httpx.Client, registry: Registry, tmp_path: Path) -> None:
    publish_tiny(registry, tmp_path, seed=1, aliases=())
    models = http.get("/v1/models").json()["models"]
    assert [(m["name"], m["n_versions"], m["aliases"]) for m in models] == [("tiny", 2, {"default": 1})]
    detail = http.get("/v1/models/tiny").json()
    assert [v["version"] for v in detail["versions"]] == [1, 2] and detail["aliases"] == {"default": 1}
    version = http.get("/v1/models/tiny/versions/2").json()
    assert version["env_spec"]["obs_dim"] == 3 and version["config"]["context_len"] == 2
    assert version["metrics"]["val_loss"] == 2.0
    assert http.post("/v1/plan", json=plan_json(model="tiny@default")).json()["model"]["version"] == 1
    moved = http.put("/v1/models/tiny/aliases/default", json={"version": 2}, headers=AUTH)
    assert moved.status_code == 200 and "default" in moved.json()["aliases"]
    assert http.post("/v1/plan", json=plan_json(model="tiny@default")).json()["model"]["version"] == 2
    assert http.put("/v1/models/tiny/aliases/default", json={"version": 9}, headers=AUTH).status_code == 404
    bad = http.put("/v1/models/tiny/aliases/bad name", json={"version": 1}, headers=AUTH)
    assert bad.status_code == 422 and error_of(bad)["field"] == "alias"


def test_health_ready_openapi(http: httpx.Client, service: PlanningService) -> None:
    health = http.get("/healthz")
    assert health.status_code == 200 and health.json()["status"] == "ok"
    ready = http.get("/readyz")
    assert ready.status_code == 200 and ready.json()["detail"] == "tiny:1"
    assert "/v1/plan" in http.get("/openapi.json").json()["paths"]
    with rest_server(service, AppOptions(default_model="absent")) as srv:
        not_ready = httpx.get(f"{srv.url}/readyz", timeout=10)
        assert not_ready.status_code == 503 and "absent" in not_ready.json()["detail"]


def test_metrics_have_the_histograms(http: httpx.Client) -> None:
    assert http.post("/v1/plan", json=plan_json()).status_code == 200
    assert http.post("/v1/plan", json=plan_json(model="nope")).status_code == 404
    text = http.get("/metrics").text
    for needle in (
        'comat_request_duration_seconds_bucket{code="200",le="0.5",route="/v1/plan",transport="rest"}',
        'comat_request_duration_seconds_count{code="404",route="/v1/plan",transport="rest"}',
        "comat_plan_duration_seconds_bucket",
        "comat_batch_size_bucket",
        "comat_queue_depth 0.0",
        'comat_errors_total{code="model_not_found",transport="rest"} 1.0',
    ):
        assert needle in text, needle


def test_http_client_maps_errors(server: RestServer) -> None:
    with PlannerHttpClient(server.url) as client:
        plan = client.plan("tiny", make_agents(), FAST, plan_agents=[0])
        assert [a["agent"] for a in plan["agents"]] == [0]
        assert [m["name"] for m in client.models()] == ["tiny"]
        assert client.ready()
        with pytest.raises(ModelNotFound):
            client.plan("nope", make_agents())
        with pytest.raises(InvalidRequest) as err:
            client.plan("tiny", make_agents(obs_dim=4))
        assert err.value.field == "agents[0].observation"


def test_burst_of_concurrent_requests_all_answered(server: RestServer, service: PlanningService) -> None:
    requests = [make_agents(seed=s) for s in range(32)]

    async def burst() -> list[dict[str, Any]]:
        async with AsyncPlannerHttpClient(server.url) as client:
            return await asyncio.gather(*(client.plan("tiny", a, {**FAST, "seed": s}) for s, a in enumerate(requests)))

    answers = asyncio.run(burst())
    assert max(a["timings"]["batch_size"] for a in answers) > 1
    for s, (agents, answer) in enumerate(zip(requests, answers, strict=True)):
        want = service.plan("tiny", agents, {**FAST, "seed": s})
        got = [a["action"] for a in answer["agents"]]
        np.testing.assert_array_equal(np.array(got, np.float32), np.array([a.action for a in want.agents]))


def test_a_burst_of_plans_leaves_the_thread_count_bounded(server: RestServer) -> None:
    """Plans run their submission in the loop's bounded executor; no dependency takes a worker thread."""
    import os
    import threading

    async def burst() -> None:
        async with AsyncPlannerHttpClient(server.url) as client:
            await asyncio.gather(*[client.plan("tiny", make_agents(), FAST) for _ in range(50)])

    asyncio.run(burst())
    names = [t.name for t in threading.enumerate()]
    assert not [n for n in names if n.startswith("AnyIO worker")], names
    assert sum(n.startswith("asyncio") for n in names) <= min(32, (os.cpu_count() or 1) + 4)
