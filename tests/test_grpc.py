"""The gRPC transport against a real grpc.aio server on 127.0.0.1 (port 0) over a real registry and service.

Unary plans equal the planning service's (and REST's); per-agent streaming episodes of 2 and 4 agents, each
agent on its own stream in its own thread, plan what joint unary plans with seeds step_seed(s, t) plan; the
error table; isolation of sessions; cleanup on cancel, on a closed channel and on idle; health, reflection,
model listing; the generated code is reproducible.
"""

from __future__ import annotations

import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc
from servers import GrpcTestServer, block_worker, make_agents, publish_tiny, rest_server

from client.grpc import PlannerGrpcClient
from client.http import PlannerHttpClient
from comat_core.episode import AgentState, step_seed
from comat_core.errors import DeadlineExceeded, InvalidRequest, ModelNotFound, QueueFull
from comat_core.planning.service import PlanningService, ServiceConfig
from comat_core.registry import Registry, open_registry
from comat_wire.grpc import messages as convert
from comat_wire.grpc._gen import planner_pb2 as pb
from comat_wire.grpc._gen import planner_pb2_grpc as pb_grpc
from service.grpc.sessions import SessionAborted

REPO = Path(__file__).resolve().parents[1]
PLANNER = {"beam_width": 4, "horizon": 1}


@pytest.fixture
def registry(tmp_path: Path) -> Registry:
    reg = open_registry(tmp_path / "home")
    publish_tiny(reg, tmp_path)
    publish_tiny(reg, tmp_path, name="tiny4", n_agents=4, seed=1)
    return reg


@pytest.fixture
def start(registry: Registry) -> Iterator[Callable[..., GrpcTestServer]]:
    """Start servers (each over its own planning service with the given ServiceConfig fields)."""
    made: list[tuple[GrpcTestServer, PlanningService]] = []

    def _start(service_config: dict[str, Any] | None = None, **server_kwargs: Any) -> GrpcTestServer:
        service = PlanningService(registry, ServiceConfig(**{"max_wait_ms": 1.0, **(service_config or {})}))
        server = GrpcTestServer(service, **server_kwargs)
        made.append((server, service))
        return server

    yield _start
    for server, service in made:
        server.stop()
        service.close()


@pytest.fixture
def server(start: Callable[..., GrpcTestServer]) -> GrpcTestServer:
    return start()


@pytest.fixture
def client(server: GrpcTestServer) -> Iterator[PlannerGrpcClient]:
    with PlannerGrpcClient(server.target) as c:
        yield c


def actions(response: dict[str, Any]) -> list[Any]:
    return [a["action"] for a in response["agents"]]


# -- unary plans --


def test_unary_plan_equals_the_planning_service(server: GrpcTestServer, client: PlannerGrpcClient) -> None:
    agents = make_agents(2, h=2, seed=3)
    planner = {**PLANNER, "seed": 5}
    got = client.plan("tiny", agents, planner)
    want = server.service.plan("tiny", agents, planner)
    assert got["model"] == {"name": "tiny", "version": 1}
    assert [a["agent"] for a in got["agents"]] == [0, 1]
    for g, w in zip(got["agents"], want.agents, strict=True):
        np.testing.assert_array_equal(g["action"], w.action)
        assert g["predicted_return"] == pytest.approx(w.predicted_return, rel=1e-6)
        assert g["trajectory"] is None
    assert set(got["timings"]) == {"queue_ms", "plan_ms", "total_ms", "batch_size"}
    assert got["timings"]["total_ms"] > 0 and got["timings"]["batch_size"] >= 1


def test_unary_plan_agents_subset_and_trajectory(client: PlannerGrpcClient) -> None:
    agents = make_agents(2, h=0, seed=1)  # an episode's first step: empty histories
    planner = {**PLANNER, "seed": 2, "return_trajectory": True}
    full = client.plan("tiny", agents, planner)
    one = client.plan("tiny", agents, planner, plan_agents=[1])
    assert [a["agent"] for a in one["agents"]] == [1]
    assert one["agents"][0]["action"] == full["agents"][1]["action"]
    traj = one["agents"][0]["trajectory"]
    assert np.shape(traj["observations"]) == (2, 3) and np.shape(traj["actions"]) == (2, 2)
    assert len(traj["rewards"]) == len(traj["values"]) == 2


def test_rest_and_grpc_give_the_same_plan(server: GrpcTestServer, client: PlannerGrpcClient) -> None:
    agents = make_agents(2, h=1, seed=7)
    planner = {**PLANNER, "seed": 9}
    with rest_server(server.service) as rest, PlannerHttpClient(rest.url) as http:
        via_rest = http.plan("tiny", agents, planner=planner)
    via_grpc = client.plan("tiny", agents, planner)
    assert via_grpc["model"] == via_rest["model"]
    assert actions(via_grpc) == actions(via_rest)  # float32 values: exact through both encodings
    assert [a["predicted_return"] for a in via_grpc["agents"]] == pytest.approx(
        [a["predicted_return"] for a in via_rest["agents"]], rel=1e-6)


def test_list_and_get_models(client: PlannerGrpcClient, registry: Registry) -> None:
    models = {m["name"]: m for m in client.models()}
    assert set(models) == {"tiny", "tiny4"}
    assert models["tiny"]["latest_version"] == 1 and models["tiny"]["aliases"] == {"default": 1}
    detail = client.model("tiny4")
    assert [v["version"] for v in detail["versions"]] == [1]
    shape = detail["versions"][0].pop("shape")
    assert detail["versions"][0] == registry.resolve("tiny4:1").to_dict()
    cfg = registry.load("tiny4:1").config
    assert shape == {"n_agents": 4, "obs_dim": cfg.obs_dim, "act_dim": cfg.act_dim, "n_actions": 0,
                     "discrete": False, "context_len": cfg.context_len, "horizon": cfg.horizon,
                     "message_shape": [cfg.context_len, cfg.n_embd]}
    with pytest.raises(ModelNotFound):
        client.model("nope")


def test_a_grpc_client_learns_the_model_shape_without_rest(client: PlannerGrpcClient, registry: Registry) -> None:
    from comat_eval.transports import _describe_grpc

    info = _describe_grpc(client, "tiny", "", 5.0)
    loaded = registry.load("tiny:1")
    cfg, shape = loaded.config, info.shape
    assert shape is not None and shape == loaded.shape  # GetModel's shape is the one the server plans with
    assert (info.ref, shape.n_agents, shape.context_len, shape.horizon) == ("tiny:1", 2, cfg.context_len, cfg.horizon)


def test_a_burst_of_concurrent_plans_loses_nothing(server: GrpcTestServer, client: PlannerGrpcClient) -> None:
    from concurrent.futures import ThreadPoolExecutor

    def plan(k: int) -> list[Any]:
        return actions(client.plan("tiny", make_agents(2, h=1, seed=k % 4), {**PLANNER, "seed": k % 4}))

    with ThreadPoolExecutor(16) as pool:
        got = list(pool.map(plan, range(48)))
    assert len(got) == 48
    for k, acts in enumerate(got):  # the same seeded request gives the same plan, whatever it was batched with
        assert acts == got[k % 4]


def test_discrete_models_with_legal_masks(start: Callable[..., GrpcTestServer], registry: Registry,
                                          tmp_path: Path) -> None:
    publish_tiny(registry, tmp_path, name="disc", discrete=True)
    server = start()
    legal = np.array([[False, True, False, True, False], [True, False, False, False, False]])
    with PlannerGrpcClient(server.target) as c:
        agents = [AgentState(np.full(3, 0.1 * i, np.float32), np.zeros((1, 3), np.float32), np.array([i + 1]),
                             np.zeros(1, np.float32), legal[i]) for i in range(2)]
        got = c.plan("disc", agents, {**PLANNER, "seed": 4})
        want = server.service.plan("disc", agents, {**PLANNER, "seed": 4})
        assert actions(got) == [int(a.action) for a in want.agents]
        assert all(legal[i, a] for i, a in enumerate(actions(got)))
        streams = [c.agent_stream("disc-ep", "disc", i, 2, planner=PLANNER, seed=4) for i in range(2)]
        for t in range(3):
            for i, st in enumerate(streams):
                reply = st.step(np.full(3, 0.1 * t, np.float32), None if t == 0 else 1.0, legal=legal[i])
                assert isinstance(reply["action"], int) and legal[i, reply["action"]]
        with pytest.raises(InvalidRequest) as err:
            streams[0].step(np.zeros(3), 1.0, legal=np.ones(4, bool))
        assert err.value.field == "step.legal"
        streams[1].close()


# -- errors --


def test_grpc_calls_land_in_the_shared_metrics(server: GrpcTestServer, client: PlannerGrpcClient) -> None:
    from service.metrics import metrics_for

    client.plan("tiny", make_agents(2), PLANNER)
    with pytest.raises(ModelNotFound):
        client.plan("nope", make_agents(2))
    text = metrics_for(server.service).render()[0].decode()
    assert 'comat_request_duration_seconds_count{code="OK",route="Plan",transport="grpc"} 1.0' in text
    assert 'comat_errors_total{code="NOT_FOUND",transport="grpc"} 1.0' in text


def test_unknown_model_is_not_found(client: PlannerGrpcClient) -> None:
    with pytest.raises(ModelNotFound, match="nope"):
        client.plan("nope", make_agents(2))
    stream = client.agent_stream("s", "nope", 0, 2)
    with pytest.raises(ModelNotFound):
        stream.step(np.zeros(3))


@pytest.mark.parametrize(
    ("mutate", "field", "text"),
    [
        (lambda a: setattr(a[0], "observation", a[0].observation[:2]), "agents[0].observation",
         "expected shape [3], got [2]"),
        (lambda a: a[1].observation.__setitem__(1, np.nan), "agents[1].observation", "finite"),
        (lambda a: a[0].history_rewards.__setitem__(0, np.inf), "agents[0].history.rewards", "finite"),
        (lambda a: setattr(a[1], "history_observations", a[1].history_observations[:, :2]),
         "agents[1].history.observations", "got [1, 2]"),
        (lambda a: a.pop(), "agents", "2 agents, got 1"),
    ],
)
def test_bad_requests_are_invalid_argument_naming_the_field(
    client: PlannerGrpcClient, mutate: Callable[[list[AgentState]], Any], field: str, text: str
) -> None:
    agents = make_agents(2, h=1)
    mutate(agents)
    with pytest.raises(InvalidRequest, match=text.replace("[", r"\[")) as err:
        client.plan("tiny", agents)
    assert err.value.field == field
    assert str(err.value).startswith(field)


def test_the_status_carries_the_field_in_details_and_metadata(server: GrpcTestServer) -> None:
    request = convert.plan_request("tiny", make_agents(2, h=1), {"beam_width": 0})
    with grpc.insecure_channel(server.target) as channel, pytest.raises(grpc.RpcError) as err:
        pb_grpc.PlannerStub(channel).Plan(request)
    call: Any = err.value
    assert call.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert call.details().startswith("planner.beam_width:")
    assert ("comat-field", "planner.beam_width") in tuple(call.trailing_metadata())


def test_an_oversized_request_is_refused(start: Callable[..., GrpcTestServer]) -> None:
    server = start(max_message_bytes=64 * 1024)
    agents = make_agents(2)
    agents[0].observation = np.zeros(40_000, np.float32)  # 160 kB
    with PlannerGrpcClient(server.target) as c:
        with pytest.raises(InvalidRequest) as err:
            c.plan("tiny", agents)
        assert err.value.field == "request"
        assert c.plan("tiny", make_agents(2), PLANNER)["agents"]  # the server is fine
    request = convert.plan_request("tiny", agents)
    with grpc.insecure_channel(server.target) as channel, pytest.raises(grpc.RpcError) as raw:
        pb_grpc.PlannerStub(channel).Plan(request)
    assert raw.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED  # type: ignore[attr-defined]


def test_a_full_queue_is_resource_exhausted(start: Callable[..., GrpcTestServer]) -> None:
    server = start({"max_queue": 1, "batching": False})
    service = server.service
    release = block_worker(service)  # the worker is held after one batch: later requests stay queued
    queued = service.submit("tiny", make_agents(2), PLANNER)
    with PlannerGrpcClient(server.target) as c, pytest.raises(QueueFull):
        c.plan("tiny", make_agents(2), PLANNER)
    release.set()
    queued.result(30)


def test_an_expired_deadline_is_deadline_exceeded_and_not_planned(start: Callable[..., GrpcTestServer]) -> None:
    server = start({"batching": False})
    service = server.service
    release = block_worker(service)
    with PlannerGrpcClient(server.target) as c, pytest.raises(DeadlineExceeded):
        c.plan("tiny", make_agents(2), PLANNER, timeout_s=0.1)  # queued behind the held worker, then expired
    release.set()
    assert service.plan("tiny", make_agents(2), PLANNER).agents  # queued after the expired one
    assert service.stats()["models"]["tiny:1"]["planned"] == 2  # the held one and this one: the expired was dropped


# -- streaming episodes --


class ToyEnv:
    """A deterministic multi-agent loop with tiny dims: each observation drifts with its own action."""

    def __init__(self, n_agents: int, seed: int) -> None:
        self.obs = np.random.default_rng(seed).normal(size=(n_agents, 3)).astype(np.float32)

    def step(self, acts: np.ndarray) -> tuple[np.ndarray, float]:
        """(A, 2) actions -> next (A, 3) observations and the team reward."""
        a = acts.astype(np.float32)
        self.obs = np.tanh(self.obs + 0.5 * np.concatenate([a, a[:, :1]], axis=1)).astype(np.float32)
        return self.obs, float(np.float32(-np.square(a).sum()))


def run_streamed_episode(target: str, model: str, n_agents: int, steps: int, seed: int, session: str
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[list[int]]]:
    """Each agent on its own stream in its own thread, the env stepping between (a barrier per step).

    Returns observations (T, A, 3), actions (T, A, 2), rewards (T,) and each agent's answered t's.
    """
    env = ToyEnv(n_agents, seed)
    obs = np.zeros((steps, n_agents, 3), np.float32)
    acts = np.zeros((steps, n_agents, 2), np.float32)
    rewards = np.zeros(steps, np.float32)
    answered: list[list[int]] = [[] for _ in range(n_agents)]
    errors: list[BaseException] = []

    def env_step() -> None:  # run by one thread once every agent has acted at step t
        t = len([r for r in answered[0]]) - 1
        nxt, rewards[t] = env.step(acts[t])
        if t + 1 < steps:
            obs[t + 1] = nxt

    barrier = threading.Barrier(n_agents, action=env_step)
    obs[0] = env.obs

    def agent(i: int) -> None:
        try:
            with PlannerGrpcClient(target) as c:
                stream = c.agent_stream(session, model, i, n_agents, planner=PLANNER, seed=seed)
                for t in range(steps):
                    reply = stream.step(obs[t, i], None if t == 0 else float(rewards[t - 1]))
                    answered[i].append(reply["t"])
                    acts[t, i] = reply["action"]
                    barrier.wait(10)
                stream.close()
        except BaseException as exc:
            errors.append(exc)
            barrier.abort()

    threads = [threading.Thread(target=agent, args=(i,)) for i in range(n_agents)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(60)
    if errors:
        raise errors[0]
    return obs, acts, rewards, answered


def joint_replay(client: PlannerGrpcClient, model: str, obs: np.ndarray, acts: np.ndarray, rewards: np.ndarray,
                 seed: int, context_len: int = 2) -> np.ndarray:
    """The actions joint unary plans seeded step_seed(seed, t) give for the same history."""
    steps, n_agents = obs.shape[:2]
    out = np.zeros_like(acts)
    for t in range(steps):
        h = min(t, context_len)
        agents = [AgentState(obs[t, i], obs[t - h : t, i], acts[t - h : t, i], rewards[t - h : t])
                  for i in range(n_agents)]
        response = client.plan(model, agents, {**PLANNER, "seed": step_seed(seed, t)})
        out[t] = actions(response)
    return out


@pytest.mark.parametrize(("model", "n_agents"), [("tiny", 2), ("tiny4", 4)])
def test_streamed_episode_equals_joint_unary_plans(
    server: GrpcTestServer, client: PlannerGrpcClient, model: str, n_agents: int
) -> None:
    steps, seed = 20, 42
    obs, acts, rewards, answered = run_streamed_episode(server.target, model, n_agents, steps, seed, f"ep-{model}")
    assert answered == [list(range(steps))] * n_agents  # every step answered, in order
    server.wait_sessions([])  # every agent closed: the session is gone
    np.testing.assert_array_equal(acts, joint_replay(client, model, obs, acts, rewards, seed))


def _raw_stream(target: str, messages: list[pb.StreamRequest]) -> grpc.RpcError | list[pb.StreamReply]:
    with grpc.insecure_channel(target) as channel:
        try:
            return list(pb_grpc.PlannerStub(channel).PlanStream(iter(messages), timeout=10))
        except grpc.RpcError as err:
            return err


def test_stream_errors_name_the_field(server: GrpcTestServer, client: PlannerGrpcClient) -> None:
    step0 = pb.StreamRequest(step=pb.StreamStep(t=0, observation=[0.0, 0.0, 0.0]))
    err: Any = _raw_stream(server.target, [step0])
    assert err.code() == grpc.StatusCode.INVALID_ARGUMENT and err.details().startswith("open:")
    opening = pb.StreamRequest(open=pb.StreamOpen(session_id="bad", model="tiny", agent=0, n_agents=2))
    bad = pb.StreamRequest(step=pb.StreamStep(t=0, observation=[0.0, 0.0]))
    err = _raw_stream(server.target, [opening, bad])
    assert err.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert err.details() == "step.observation: expected shape [3], got [2]"
    assert ("comat-field", "step.observation") in tuple(err.trailing_metadata())
    s = client.agent_stream("nan", "tiny", 0, 2)
    with pytest.raises(InvalidRequest) as nan:
        s.step([0.0, float("nan"), 0.0])
    assert nan.value.field == "step.observation"
    wrong = client.agent_stream("x", "tiny", 0, 3)
    with pytest.raises(InvalidRequest) as n_agents:
        wrong.step(np.zeros(3))
    assert n_agents.value.field == "open.n_agents"
    server.wait_sessions([])


def test_streams_of_one_session_must_agree(server: GrpcTestServer, client: PlannerGrpcClient) -> None:
    first = client.agent_stream("agree", "tiny", 0, 2, planner=PLANNER, seed=1)
    first.step(np.zeros(3))
    twin = client.agent_stream("agree", "tiny", 0, 2, planner=PLANNER, seed=1)
    with pytest.raises(InvalidRequest) as err:
        twin.step(np.zeros(3))
    assert err.value.field == "open.agent"
    other = client.agent_stream("agree", "tiny", 1, 2, planner=PLANNER, seed=2)
    with pytest.raises(InvalidRequest) as err:
        other.step(np.zeros(3))
    assert err.value.field == "open.seed"
    assert server.session_ids() == ["agree"]  # the refused streams did not harm the session
    first.close()
    server.wait_sessions([])


def test_garbage_on_one_stream_does_not_affect_another_session(
    server: GrpcTestServer, client: PlannerGrpcClient
) -> None:
    results: dict[str, Any] = {}

    def good() -> None:
        results["good"] = run_streamed_episode(server.target, "tiny", 2, 8, 3, "good")

    th = threading.Thread(target=good)
    th.start()
    for k in range(5):  # garbage on other sessions while the good episode runs
        bad = client.agent_stream(f"bad-{k}", "tiny", 0, 2)
        bad.step(np.zeros(3))
        with pytest.raises(InvalidRequest):
            bad.step(np.full(3, np.inf), reward=0.0)
        _raw_stream(server.target, [pb.StreamRequest()])
    th.join(60)
    obs, acts, rewards, answered = results["good"]
    assert answered == [list(range(8))] * 2
    np.testing.assert_array_equal(acts, joint_replay(client, "tiny", obs, acts, rewards, 3))
    server.wait_sessions([])


@pytest.mark.parametrize("how", ["cancel", "close_channel"])
def test_a_vanished_client_leaves_no_session(server: GrpcTestServer, client: PlannerGrpcClient, how: str) -> None:
    stay = client.agent_stream("gone", "tiny", 0, 2, planner=PLANNER, seed=0)
    leaver_client = PlannerGrpcClient(server.target)
    leave = leaver_client.agent_stream("gone", "tiny", 1, 2, planner=PLANNER, seed=0)
    for t in range(3):
        reward = None if t == 0 else 0.0
        stay.step(np.zeros(3), reward)
        leave.step(np.zeros(3), reward)
    assert server.session_ids() == ["gone"]
    if how == "cancel":
        leave.cancel()
    else:
        leaver_client.close()
    server.wait_sessions([])
    with pytest.raises(SessionAborted):
        stay.step(np.zeros(3), 0.0)
    leaver_client.close()


def test_idle_sessions_are_swept(start: Callable[..., GrpcTestServer]) -> None:
    server = start(session_idle_s=0.2)
    with PlannerGrpcClient(server.target) as c:
        stream = c.agent_stream("idle", "tiny", 0, 2, planner=PLANNER)
        stream.step(np.zeros(3))
        assert server.session_ids() == ["idle"]
        server.wait_sessions([], timeout=3.0)
        with pytest.raises(SessionAborted, match="idle"):
            stream.step(np.zeros(3), 0.0)


def test_the_session_table_is_bounded(start: Callable[..., GrpcTestServer]) -> None:
    server = start(max_sessions=1)
    with PlannerGrpcClient(server.target) as c:
        c.agent_stream("one", "tiny", 0, 2, planner=PLANNER).step(np.zeros(3))
        with pytest.raises(QueueFull):
            c.agent_stream("two", "tiny", 0, 2, planner=PLANNER).step(np.zeros(3))


# -- health, reflection, generated code --


def test_health_is_serving(server: GrpcTestServer) -> None:
    with grpc.insecure_channel(server.target) as channel:
        stub = health_pb2_grpc.HealthStub(channel)
        for name in ("", "comat.v1.Planner"):
            status = stub.Check(health_pb2.HealthCheckRequest(service=name), timeout=5).status
            assert status == health_pb2.HealthCheckResponse.SERVING


def test_reflection_lists_the_planner(server: GrpcTestServer) -> None:
    with grpc.insecure_channel(server.target) as channel:
        stub = reflection_pb2_grpc.ServerReflectionStub(channel)
        replies = stub.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")]),
                                            timeout=5)
        names = {s.name for r in replies for s in r.list_services_response.service}
    assert {"comat.v1.Planner", "grpc.health.v1.Health"} <= names


def test_generated_code_is_reproducible(tmp_path: Path) -> None:
    out = subprocess.run([sys.executable, str(REPO / "scripts" / "gen_proto.py"), "--out", str(tmp_path)],
                         capture_output=True, text=True, check=True)
    assert "planner_pb2.py" in out.stdout
    for name in ("__init__.py", "planner_pb2.py", "planner_pb2.pyi", "planner_pb2_grpc.py"):
        assert (tmp_path / name).read_bytes() == (REPO / "comat_wire" / "grpc" / "_gen" / name).read_bytes(), name


def test_the_model_shape_is_one_description_on_both_sides_of_the_wire(registry: Registry) -> None:
    """The ModelShape dataclass and the proto's message hold the same fields (the message's message_len and
    message_dim are the dataclass' message_shape), and a shape crosses the message and its JSON form unchanged."""
    import dataclasses

    from comat_wire.models import ModelShape

    names = [f.name for f in dataclasses.fields(ModelShape) if f.name != "message_shape"]
    assert [f.name for f in pb.ModelShape.DESCRIPTOR.fields] == [*names, "message_len", "message_dim"]
    shape = registry.load("tiny:1").shape
    assert shape.message_shape is not None
    for each in (shape, dataclasses.replace(shape, message_shape=None)):
        assert convert.shape_from_pb(convert.shape_to_pb(each)) == each
        assert ModelShape.from_dict(each.to_dict()) == each


def test_every_planner_setting_is_the_table_s_everywhere() -> None:
    """The settings table is PlannerConfig's fields (and defaults), REST's PlannerIn, the proto's
    PlannerOverrides (type and the allowed values its comment states) and the wire package's list: a setting added
    or a bound changed in one place and not the others fails."""
    import dataclasses
    import re

    from comat_core.planning.settings import SETTINGS, PlannerConfig
    from comat_wire.grpc.messages import PLANNER_FIELDS
    from service.rest.schemas import PlannerIn

    names = [s.name for s in SETTINGS]
    assert [f.name for f in dataclasses.fields(PlannerConfig)] == names
    assert [f.default for f in dataclasses.fields(PlannerConfig)] == [s.default for s in SETTINGS]
    assert set(PLANNER_FIELDS) == set(names)
    assert list(PlannerIn.model_fields) == names
    proto = (REPO / "proto" / "comat" / "v1" / "planner.proto").read_text()
    body = proto[proto.index("message PlannerOverrides {"):]
    body = body[: body.index("\n}")]
    wire_types = {"int32": int, "int64": int, "double": float, "string": str, "bool": bool}
    found = re.findall(r"((?:\s*//[^\n]*\n)+)\s*optional (\w+) (\w+) = \d+;", body)
    assert sorted(name for _, _, name in found) == sorted(names)
    by_name = {s.name: s for s in SETTINGS}
    for comment, kind, name in found:
        text = " ".join(line.strip().lstrip("/").strip() for line in comment.strip().splitlines())
        assert text.endswith(f"Allowed: {by_name[name].describe()}"), (name, text)
        assert wire_types[kind] is by_name[name].type, name
