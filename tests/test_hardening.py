"""Inputs an attacker or a careless client sends, replayed against a real ``comat-serve`` with its defaults.

Every one must come back as a 4xx / INVALID_ARGUMENT naming the field, never a 500, and the server must stay
healthy after each. Writes need the admin token; without one they are disabled.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import grpc
import httpx
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from servers import agents_json, comat_serve, make_agents, publish_tiny

from client.grpc import PlannerGrpcClient
from client.http import PlannerHttpClient
from comat_core.errors import Forbidden, InvalidRequest, Unauthorized
from comat_core.registry import open_registry

ADMIN = "hardening-admin-token"
BIG = 2**63  # one past int64


@pytest.fixture(scope="module")
def serve(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    root = tmp_path_factory.mktemp("hardening")
    registry = open_registry(root / "home")
    publish_tiny(registry, root)
    publish_tiny(registry, root, seed=1, aliases=())
    with comat_serve(root / "home", "--default-model", "tiny", "--admin-token", ADMIN) as ports:
        yield ports


@pytest.fixture
def http(serve: dict[str, Any]) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=serve["url"], timeout=30.0) as client:
        yield client
    assert httpx.get(f"{serve['url']}/healthz", timeout=10).status_code == 200  # still standing


def body(**overrides: Any) -> dict[str, Any]:
    out: dict[str, Any] = {"model": "tiny", "agents": agents_json(make_agents()),
                           "planner": {"beam_width": 4, "horizon": 1}}
    out.update(overrides)
    return out


def refused(response: httpx.Response, status: int = 422) -> dict[str, Any]:
    assert response.status_code == status, response.text
    err: dict[str, Any] = response.json()["error"]
    return err


def test_a_ragged_history_is_a_422_naming_it(http: httpx.Client) -> None:
    agents = agents_json(make_agents())
    agents[0]["history"]["observations"] = [[0.0], [0.0, 0.0]]
    err = refused(http.post("/v1/plan", json=body(agents=agents)))
    assert err["field"] is not None and err["field"].startswith("agents[0].history")


def test_integers_past_int64_are_422s(http: httpx.Client) -> None:
    agents = agents_json(make_agents())
    agents[0]["history"]["actions"] = [BIG]
    assert refused(http.post("/v1/plan", json=body(agents=agents)))["field"].startswith("agents[0].history.actions")
    assert refused(http.post("/v1/plan", json=body(plan_agents=[BIG])))["field"].startswith("plan_agents")
    assert refused(http.post("/v1/plan", json=body(planner={"seed": BIG})))["field"] == "planner.seed"


def test_numbers_past_float32_are_422s_naming_the_range(http: httpx.Client) -> None:
    """JSON's doubles are read whole: 1e39 is out of float32's range, not silently infinity."""
    agents = agents_json(make_agents())
    agents[1]["observation"][0] = 1e39
    err = refused(http.post("/v1/plan", json=body(agents=agents)))
    assert err["field"] == "agents[1].observation" and "float32 range" in err["message"]
    agents = agents_json(make_agents())
    agents[0]["history"]["rewards"] = [-1e39]
    assert refused(http.post("/v1/plan", json=body(agents=agents)))["field"] == "agents[0].history.rewards"


def test_versions_past_the_contract_are_refused_not_500(http: httpx.Client, serve: dict[str, Any]) -> None:
    assert refused(http.get(f"/v1/models/tiny/versions/{BIG}"))["field"] == "version"
    assert refused(http.post("/v1/plan", json=body(model=f"tiny:{BIG}")))["field"] == "model"
    auth = {"Authorization": f"Bearer {ADMIN}"}
    assert refused(http.put("/v1/models/tiny/aliases/x", json={"version": BIG}, headers=auth))["field"] == "version"
    with PlannerGrpcClient(serve["target"]) as client, pytest.raises(InvalidRequest) as bad:
        client.plan(f"tiny:{BIG}", make_agents(), planner={"beam_width": 4, "horizon": 1})
    assert bad.value.field == "model"


def test_one_request_cannot_ask_for_unbounded_work(http: httpx.Client) -> None:
    heavy = {"beam_width": 1024, "n_expand": 16, "horizon": 1}
    assert refused(http.post("/v1/plan", json=body(planner=heavy)))["field"] == "planner.beam_width"
    assert refused(http.post("/v1/plan", json=body(planner={"n_expand": 17, "horizon": 1})))["field"] == \
        "planner.n_expand"
    naive = refused(http.post("/v1/plan", json=body(planner={"mode": "naive", "beam_width": 4, "horizon": 1})))
    assert naive["field"] == "planner.mode" and "--allow-naive" in naive["message"]
    assert refused(http.post("/v1/plan", json=body(deadline_ms=1e308)))["field"] == "deadline_ms"
    assert http.post("/v1/plan", json=body()).status_code == 200


def test_a_deadline_that_has_passed_is_a_504_and_frees_the_server(http: httpx.Client) -> None:
    """A deadline of 0 ms has passed before any work: the widest plan the limits allow is answered 504, not
    planned. (Plans stopped between tokens when their deadline passes: test_planning_service.)"""
    wide = {"beam_width": 256, "n_expand": 16, "horizon": 1}  # the most work the server's limits allow
    late = http.post("/v1/plan", json=body(planner=wide, deadline_ms=0))
    assert refused(late, 504)["code"] == "deadline_exceeded"
    assert http.post("/v1/plan", json=body()).status_code == 200


def test_a_plan_above_the_memory_budget_is_a_422_before_any_work(tmp_path: Path) -> None:
    publish_tiny(open_registry(tmp_path / "home"), tmp_path)
    with comat_serve(tmp_path / "home", "--default-model", "tiny", "--max-plan-mib", "4") as ports:
        wide = {"beam_width": 256, "n_expand": 16, "horizon": 1}  # about 20 MiB for the tiny model
        err = refused(httpx.post(f"{ports['url']}/v1/plan", json=body(planner=wide), timeout=30))
        assert err["field"] == "planner.beam_width" and "MiB of working memory" in err["message"]
        with PlannerGrpcClient(ports["target"]) as client, pytest.raises(InvalidRequest) as bad:
            client.plan("tiny", make_agents(), planner=wide)
        assert bad.value.field == "planner.beam_width"
        assert httpx.post(f"{ports['url']}/v1/plan", json=body(), timeout=30).status_code == 200


def test_a_burst_leaves_the_threads_bounded(tmp_path: Path) -> None:
    """60 concurrent plans and model reads on a server with --io-threads 2: all answered, and afterwards the
    process holds at most its idle threads plus the two of each pool that runs blocking work."""
    import threading

    publish_tiny(open_registry(tmp_path / "home"), tmp_path)
    with comat_serve(tmp_path / "home", "--default-model", "tiny", "--io-threads", "2") as ports:
        def threads() -> int:
            status = Path(f"/proc/{ports['proc'].pid}/status").read_text()
            return int(next(line for line in status.splitlines() if line.startswith("Threads:")).split()[1])

        with httpx.Client(base_url=ports["url"], timeout=60) as warm:  # a plan and a read start both pools
            assert warm.post("/v1/plan", json=body()).status_code == 200
            assert warm.get("/v1/models/tiny").status_code == 200
        idle = threads()
        codes: list[int] = []

        def one() -> None:
            with httpx.Client(base_url=ports["url"], timeout=60) as client:
                codes.extend([client.post("/v1/plan", json=body()).status_code,
                              client.get("/v1/models/tiny").status_code])

        burst = [threading.Thread(target=one) for _ in range(60)]
        for t in burst:
            t.start()
        for t in burst:
            t.join()
        assert codes == [200] * 120
        assert threads() <= idle + 2


def test_writes_need_the_admin_token(http: httpx.Client) -> None:
    move = {"version": 2}
    missing = http.put("/v1/models/tiny/aliases/canary", json=move)
    assert refused(missing, 401)["code"] == "unauthorized" and missing.headers["www-authenticate"] == "Bearer"
    wrong = http.put("/v1/models/tiny/aliases/canary", json=move, headers={"Authorization": "Bearer nope"})
    assert refused(wrong, 401)["code"] == "unauthorized"
    auth = {"Authorization": f"Bearer {ADMIN}"}
    assert http.put("/v1/models/tiny/aliases/canary", json=move, headers=auth).status_code == 200
    assert refused(http.put("/v1/models/tiny/aliases/prod%0A", json=move, headers=auth))["field"] == "alias"
    assert http.post("/v1/plan", json=body(model="tiny@canary")).json()["model"]["version"] == 2


def test_without_an_admin_token_writes_are_disabled(tmp_path: Path) -> None:
    publish_tiny(open_registry(tmp_path / "home"), tmp_path)
    with comat_serve(tmp_path / "home", "--default-model", "tiny", "--api-token", "reader") as ports:
        reader = {"Authorization": "Bearer reader"}
        put = httpx.put(f"{ports['url']}/v1/models/tiny/aliases/default", json={"version": 1}, headers=reader)
        assert refused(put, 403)["code"] == "forbidden" and "--admin-token" in put.json()["error"]["message"]
        # an API token guards plans and model reads; health stays open for probes
        assert refused(httpx.post(f"{ports['url']}/v1/plan", json=body()), 401)["code"] == "unauthorized"
        assert httpx.post(f"{ports['url']}/v1/plan", json=body(), headers=reader).status_code == 200
        assert refused(httpx.get(f"{ports['url']}/v1/models"), 401)["code"] == "unauthorized"
        assert httpx.get(f"{ports['url']}/healthz").status_code == 200
        with PlannerHttpClient(ports["url"]) as anonymous, pytest.raises(Unauthorized):
            anonymous.plan("tiny", make_agents(), planner={"beam_width": 4, "horizon": 1})
        with PlannerHttpClient(ports["url"], token="reader") as client, pytest.raises(Forbidden):
            client.set_alias("tiny", "default", 1)

        # the same token guards every gRPC Planner call, unary and streaming; health stays open
        planner = {"beam_width": 4, "horizon": 1}
        with PlannerGrpcClient(ports["target"]) as anonymous:
            with pytest.raises(Unauthorized, match="API token"):
                anonymous.plan("tiny", make_agents(), planner=planner)
            with pytest.raises(Unauthorized):
                anonymous.models()
            channel = grpc.insecure_channel(ports["target"])
            health = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=10)
            assert health.status == health_pb2.HealthCheckResponse.SERVING
            channel.close()
        with PlannerGrpcClient(ports["target"], token="nope") as wrong, pytest.raises(Unauthorized, match="not it"):
            wrong.plan("tiny", make_agents(), planner=planner)
        with PlannerGrpcClient(ports["target"], token="reader") as client:
            assert client.plan("tiny", make_agents(), planner=planner)["model"]["version"] == 1
            stream = client.agent_plan_stream(timeout_s=30)
            assert stream.step("tiny", 0, make_agents(h=0)[0], [], planner=planner)["model"]["version"] == 1
            stream.close()


def test_a_huge_model_name_gets_a_short_clear_error(http: httpx.Client, serve: dict[str, Any]) -> None:
    name = "x" * 100_000
    with PlannerGrpcClient(serve["target"]) as client, pytest.raises(InvalidRequest) as bad:
        client.plan(name, make_agents(), planner={"beam_width": 4, "horizon": 1})
    assert bad.value.field == "model" and len(str(bad.value)) < 300
    assert refused(http.post("/v1/plan", json=body(model=name)))["field"] == "model"


def test_a_wrong_method_says_what_is_allowed(http: httpx.Client) -> None:
    response = http.get("/v1/plan")
    assert refused(response, 405)["code"] == "method_not_allowed" and "POST" in response.headers["allow"]


# -- the registry stores only artifacts that load --


def _rehash(art: Path) -> None:
    """Make the manifest's weights hash match whatever the weights file now holds (as an attacker would)."""
    import hashlib
    import json

    manifest = json.loads((art / "manifest.json").read_text())
    manifest["weights_sha256"] = hashlib.sha256((art / "model.safetensors").read_bytes()).hexdigest()
    (art / "manifest.json").write_text(json.dumps(manifest))


def _edit_manifest(art: Path, section: str, **values: Any) -> None:
    import json

    manifest = json.loads((art / "manifest.json").read_text())
    manifest[section].update(values)
    (art / "manifest.json").write_text(json.dumps(manifest))


def _truncated(art: Path) -> None:
    weights = art / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:-100])
    _rehash(art)


def _pickled(art: Path) -> None:
    import pickle

    (art / "model.safetensors").write_bytes(pickle.dumps({"w": [1.0, 2.0]}))
    _rehash(art)


@pytest.mark.parametrize(("spoil", "message"), [
    (_truncated, "not a readable safetensors"),
    (_pickled, "not a readable safetensors"),
    (lambda art: _edit_manifest(art, "model_config", n_embd=32, n_head=2), "do not fit the model_config"),
    (lambda art: _edit_manifest(art, "env_spec", obs_dim=5), "env spec disagrees"),
    (lambda art: _edit_manifest(art, "model_config", n_embd=4096, n_layer=16, n_head=16), "parameters, at most"),
], ids=["truncated", "pickle", "wider-config", "env-mismatch", "huge-config"])
def test_publish_refuses_artifacts_that_cannot_load(tmp_path: Path, spoil: Any, message: str) -> None:
    from servers import tiny_artifact

    from comat_core.errors import ArtifactError

    registry = open_registry(tmp_path / "home")
    art = tiny_artifact(tmp_path / "art")
    spoil(art)
    with pytest.raises(ArtifactError, match=message):
        registry.publish(art, "spoiled")
    assert registry.list_models() == [] and registry.verify() == []
    blobs = tmp_path / "home" / "registry" / "blobs"
    assert not blobs.exists() or not any(blobs.iterdir())  # nothing left behind


def test_names_match_whole(tmp_path: Path) -> None:
    from servers import tiny_artifact

    registry = open_registry(tmp_path / "home")
    art = tiny_artifact(tmp_path / "art")
    for bad in ("evil\n", "x" * 129, "-dash", "a b"):
        with pytest.raises(InvalidRequest):
            registry.publish(art, bad)
    assert registry.publish(art, "fine.name_1-2").version == 1


def test_grpc_bytes_that_do_not_parse_are_invalid_argument(serve: dict[str, Any]) -> None:
    import grpc

    garbage = b"\xff\xfe not a protobuf \x00"
    with grpc.insecure_channel(serve["target"]) as channel:
        unary = channel.unary_unary("/comat.v1.Planner/Plan")
        with pytest.raises(grpc.RpcError) as bad:
            unary(garbage, timeout=10)
        assert bad.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "comat.v1.PlanRequest" in bad.value.details()
        stream = channel.stream_stream("/comat.v1.Planner/PlanStream")
        with pytest.raises(grpc.RpcError) as bad_stream:
            list(stream(iter([garbage]), timeout=10))
        assert bad_stream.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    with PlannerGrpcClient(serve["target"]) as client:  # and the server still plans
        assert client.plan("tiny", make_agents(), planner={"beam_width": 4, "horizon": 1})["agents"]


# comat-serve whose plans never end on their own: each one asks its stop check, token after token, until it says
# stop. The grace period is 3 s instead of 10 so that the test waits less; what happens within it is the same.
ENDLESS_PLANS = """
import sys
import threading

import service.main
from comat_core.planning import planner


def endless(self, requests, config=None, *, stop, **kwargs):
    while not stop():
        threading.Event().wait(0.01)
    raise planner.SearchStopped("stopped")


planner.Planner.plan = endless
service.main.SHUTDOWN_GRACE_S = 3.0
sys.exit(service.main.main(sys.argv[1:]))
"""


def test_sigterm_ends_the_plans_in_flight_with_a_proper_error(tmp_path: Path) -> None:
    """Plans that would outlast any grace period: the one in flight is stopped a second before the period ends,
    the queued ones are failed, all answered 503 unavailable (JSON, never a cut connection or a 500), and the
    server exits 0."""
    import json
    import os
    import signal
    import subprocess
    import sys
    from concurrent.futures import ThreadPoolExecutor

    home = tmp_path / "home"
    publish_tiny(open_registry(home), tmp_path)
    port_file = tmp_path / "ports.json"
    cmd = [sys.executable, "-c", ENDLESS_PLANS, "--http-port", "0", "--grpc-port", "-1", "--port-file",
           str(port_file), "--home", str(home), "--threads", "1", "--log-level", "warning", "--default-model",
           "tiny", "--no-batching"]
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", "COMAT_HOME": str(home)}
    repo = Path(__file__).resolve().parents[1]
    log = tmp_path / "serve.log"
    with log.open("w") as out:
        proc = subprocess.Popen(cmd, cwd=repo, env=env, stdout=out, stderr=subprocess.STDOUT, text=True)
    try:
        until = time.monotonic() + 60
        while not port_file.exists():
            assert proc.poll() is None and time.monotonic() < until, log.read_text()[-3000:]
            time.sleep(0.05)
        url = f"http://127.0.0.1:{json.loads(port_file.read_text())['http_port']}"
        with ThreadPoolExecutor(4) as pool:
            def post() -> httpx.Response:
                return httpx.post(f"{url}/v1/plan", json=body(), timeout=60)

            answers = [pool.submit(post) for _ in range(4)]
            until = time.monotonic() + 60
            while "comat_queue_depth 3.0" not in httpx.get(f"{url}/metrics", timeout=10).text:
                assert time.monotonic() < until  # one plan in flight, three queued: now stop the server
                time.sleep(0.05)
            proc.send_signal(signal.SIGTERM)
            replies = [a.result() for a in answers]
        assert proc.wait(timeout=60) == 0, log.read_text()[-3000:]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
    assert [r.status_code for r in replies] == [503] * 4, [r.text[:300] for r in replies]
    errors = [r.json()["error"] for r in replies]
    assert all(e["code"] == "unavailable" for e in errors)
    stopped = [e for e in errors if "the plan was stopped" in e["message"]]
    assert len(stopped) == 1, errors  # the one in flight; the three queued never started
