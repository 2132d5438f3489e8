"""Traces: with tracing on, a plan over REST and over gRPC is one tree of OpenTelemetry spans (the server's span,
the planning service's, the registry's resolve and load, the batch queue, the search), each carrying the request
id, under the caller's W3C parent; with tracing off the core never imports opentelemetry."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import grpc
import httpx
import pytest
from servers import GrpcTestServer, agents_json, make_agents, rest_server

from comat_core import tracing
from comat_core.planning.service import PlanningService, ServiceConfig
from comat_core.registry import Registry
from comat_wire.grpc import messages as convert
from comat_wire.grpc._gen import planner_pb2_grpc as pb_grpc

sdk = pytest.importorskip("opentelemetry.sdk.trace", reason="the otel extra (in dev) is not installed")
from opentelemetry.sdk.trace.export import SimpleSpanProcessor  # noqa: E402
from opentelemetry.sdk.trace.export.in_memory_span_exporter import InMemorySpanExporter  # noqa: E402
from opentelemetry.trace import SpanKind  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
FAST = {"beam_width": 2, "horizon": 1}
TRACE_ID = "4bf92f3577b34da6a3ce929d0e0e4736"
PARENT_ID = "00f067aa0ba902b7"
TRACEPARENT = f"00-{TRACE_ID}-{PARENT_ID}-01"


@pytest.fixture
def spans() -> Iterator[InMemorySpanExporter]:
    exporter = InMemorySpanExporter()
    provider = sdk.TracerProvider()
    provider.add_span_processor(SimpleSpanProcessor(exporter))
    tracing.enable(provider)
    try:
        yield exporter
    finally:
        tracing.disable()
        provider.shutdown()


@pytest.fixture
def service(registry: Registry) -> Iterator[PlanningService]:
    with PlanningService(registry, ServiceConfig(max_wait_ms=0.0)) as svc:
        yield svc


def tree(exporter: InMemorySpanExporter, root_name: str, rid: str) -> tuple[Any, dict[int, list[Any]]]:
    """The one finished span called ``root_name`` of request ``rid``, and every finished span's children by parent
    span id."""
    finished = exporter.get_finished_spans()
    roots = [s for s in finished if s.name == root_name and s.attributes.get("comat.request_id") == rid]
    assert len(roots) == 1, [(s.name, dict(s.attributes)) for s in finished]
    children: dict[int, list[Any]] = {}
    for s in finished:
        if s.parent is not None:
            children.setdefault(s.parent.span_id, []).append(s)
    return roots[0], children


def names(spans: list[Any]) -> list[str]:
    return sorted(s.name for s in spans)


def assert_plan_subtree(plan: Any, children: dict[int, list[Any]], rid: str, version: str,
                        loads: bool) -> None:
    """``comat.plan``'s children: the registry's resolve (and load, the first time), the queue, the search."""
    below = children.get(plan.context.span_id, [])
    want = ["comat.queue", "comat.registry.resolve", "comat.search"]
    assert names(below) == sorted([*want, *(["comat.registry.load"] if loads else [])])
    by_name = {s.name: s for s in below}
    assert by_name["comat.registry.resolve"].attributes["comat.version"] == version
    queue, search = by_name["comat.queue"], by_name["comat.search"]
    slack = 100_000  # ns: the worker's monotonic instants are converted to the spans' wall clock one at a time
    assert plan.start_time <= queue.start_time + slack and queue.start_time <= queue.end_time
    assert abs(queue.end_time - search.start_time) <= slack and search.end_time <= plan.end_time + slack
    assert search.attributes["comat.batch_size"] == 1 and search.attributes["comat.version"] == version
    for s in [plan, *below]:
        assert s.attributes["comat.request_id"] == rid, s.name
        assert s.context.trace_id == plan.context.trace_id


def test_a_rest_plan_is_one_span_tree_with_its_request_id(spans: InMemorySpanExporter,
                                                          service: PlanningService) -> None:
    with rest_server(service) as srv:
        body = {"model": "tiny", "agents": agents_json(make_agents()), "planner": FAST}
        answer = httpx.post(f"{srv.url}/v1/plan", json=body, timeout=30,
                            headers={"X-Request-ID": "rest-req-1", "traceparent": TRACEPARENT})
        assert answer.status_code == 200 and answer.headers["x-request-id"] == "rest-req-1"
        unnamed = httpx.post(f"{srv.url}/v1/plan", json={**body, "model": "nope"}, timeout=30)
        assert unnamed.status_code == 404 and len(unnamed.headers["x-request-id"]) == 32  # one made up
    server, children = tree(spans, "POST /v1/plan", "rest-req-1")
    # the second request is a tree of its own, with the id the server made up, and its span says how it ended
    other = next(s for s in spans.get_finished_spans()
                 if s.name == "POST /v1/plan" and s.attributes["comat.request_id"] != "rest-req-1")
    assert other.attributes["http.response.status_code"] == 404 and other.context.trace_id != server.context.trace_id
    assert server.kind == SpanKind.SERVER and format(server.context.trace_id, "032x") == TRACE_ID
    assert format(server.parent.span_id, "016x") == PARENT_ID
    assert server.attributes["http.route"] == "/v1/plan" and server.attributes["http.response.status_code"] == 200
    (plan,) = children[server.context.span_id]
    assert plan.name == "comat.plan" and plan.attributes["comat.model"] == "tiny"
    assert_plan_subtree(plan, children, "rest-req-1", "tiny:1", loads=True)


def test_a_grpc_plan_is_one_span_tree_with_its_request_id(spans: InMemorySpanExporter,
                                                          service: PlanningService) -> None:
    server = GrpcTestServer(service)
    try:
        with grpc.insecure_channel(server.target) as channel:
            stub = pb_grpc.PlannerStub(channel)
            request = convert.plan_request("tiny", make_agents(), FAST)
            _, call = stub.Plan.with_call(request, timeout=30,
                                          metadata=(("x-request-id", "grpc-req-1"), ("traceparent", TRACEPARENT)))
            assert dict(call.initial_metadata())["x-request-id"] == "grpc-req-1"
            _, call = stub.Plan.with_call(request, timeout=30, metadata=(("x-request-id", "not a/sane id"),))
            assert dict(call.initial_metadata())["x-request-id"] != "not a/sane id"
    finally:
        server.stop()
    rpc, children = tree(spans, "comat.v1.Planner/Plan", "grpc-req-1")
    assert rpc.kind == SpanKind.SERVER and format(rpc.context.trace_id, "032x") == TRACE_ID
    assert rpc.attributes["rpc.system"] == "grpc" and rpc.attributes["rpc.method"] == "Plan"
    below = children[rpc.context.span_id]
    # the servicer resolves the reference once (loading the model the first time), then plans that exact version
    assert names(below) == ["comat.plan", "comat.registry.load", "comat.registry.resolve"]
    plan = next(s for s in below if s.name == "comat.plan")
    assert plan.attributes["comat.model"] == "tiny:1"
    assert_plan_subtree(plan, children, "grpc-req-1", "tiny:1", loads=False)


def test_serve_sets_up_the_exporters_the_standard_variables_name(monkeypatch: pytest.MonkeyPatch) -> None:
    from opentelemetry.sdk.trace.export import ConsoleSpanExporter

    from service.main import load_settings
    from service.otel import exporters_from_env, setup_tracing

    assert load_settings(["--otel"]).otel and not load_settings([]).otel
    monkeypatch.setenv("COMAT_OTEL", "1")
    assert load_settings([]).otel
    monkeypatch.setenv("OTEL_TRACES_EXPORTER", "console")
    assert [type(e) for e in exporters_from_env()] == [ConsoleSpanExporter]
    monkeypatch.setenv("OTEL_TRACES_EXPORTER", "none")
    assert exporters_from_env() == []
    monkeypatch.setenv("OTEL_TRACES_EXPORTER", "zipkin")
    with pytest.raises(SystemExit, match="unknown exporter"):
        exporters_from_env()
    assert setup_tracing(False) is None and not tracing.enabled()
    monkeypatch.setenv("OTEL_TRACES_EXPORTER", "none")
    provider = setup_tracing(True)
    try:
        assert tracing.enabled() and provider.resource.attributes["service.name"] == "comat-serve"
    finally:
        tracing.disable()
        provider.shutdown()


_UNTRACED = """
import json, sys
from pathlib import Path
import numpy as np
sys.path.insert(0, "tests")
from helpers import tiny_config, tiny_model
from comat_core.artifact import save_artifact
from comat_core.config import EnvSpec
from comat_core.episode import AgentState
from comat_core.planning.service import PlanningService
from comat_core.registry import open_registry
from comat_core.tokenizer import Tokenizer
home = Path(sys.argv[1])
cfg = tiny_config(2)
cols = np.random.default_rng(0).normal(size=(300, 2, cfg.transition_dim))
tok = Tokenizer.fit(cols, cfg.obs_dim, cfg.act_dim, cfg.n_bins)
spec = EnvSpec(name="tiny", n_agents=2, obs_dim=3, act_dim=2)
reg = open_registry(home)
reg.publish(save_artifact(home / "art", tiny_model(cfg), tok, spec), "tiny")
agents = [AgentState(np.zeros(3), np.zeros((0, 3)), np.zeros((0, 2)), np.zeros(0)) for _ in range(2)]
with PlanningService(reg) as svc:
    result = svc.plan("tiny", agents, {"beam_width": 2, "horizon": 1})
print(json.dumps({"version": result.version,
                  "otel": sorted(m for m in sys.modules if m.startswith("opentelemetry"))}))
"""


def test_without_tracing_the_core_never_imports_opentelemetry(tmp_path: Path) -> None:
    """The planning service with the tracing hook off plans as before and loads no opentelemetry module."""
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE"}
    done = subprocess.run([sys.executable, "-c", _UNTRACED, str(tmp_path)], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout.splitlines()[-1]) == {"version": 1, "otel": []}
