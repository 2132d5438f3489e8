"""Decentralized planning: an agent planned from its own window and the messages its neighbours sent gets, bit
for bit in fp32, the action the joint plan gives it, at every step of an episode (t < T_p included)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from helpers import planner_model

from comat_core.errors import InvalidRequest
from comat_core.planning.planner import Planner, PlannerConfig
from comat_wire.agents import AgentHistory, AgentState, Message, step_seed

STEPS = 6  # past T_p = 3: the windows fill, then slide


def _episode(planner: Planner, config: PlannerConfig, seed: int = 0) -> None:
    """Play a synthetic episode both ways; the joint plan's actions drive it (the decentralized ones are equal)."""
    cfg = planner.model.config
    rng = np.random.default_rng(seed)
    act_shape: tuple[int, ...] = () if cfg.n_actions else (cfg.act_dim,)
    histories = [AgentHistory(cfg.context_len) for _ in range(cfg.n_agents)]
    inbox: list[list[Message]] = [[] for _ in range(cfg.n_agents)]  # what each agent received for this step
    obs = rng.normal(size=(cfg.n_agents, cfg.obs_dim))
    for t in range(STEPS):
        states = [h.state(obs[i], act_shape, None) for i, h in enumerate(histories)]
        s = step_seed(seed, t)
        joint = planner.plan([states], config, seeds=[s])[0]
        outbox: list[list[Message]] = [[] for _ in range(cfg.n_agents)]
        for i in range(cfg.n_agents):
            plan, sent = planner.plan_agent(i, states[i], inbox[i], config, seed=s)
            want = joint.agents[i]
            assert np.array_equal(np.asarray(plan.action), np.asarray(want.action)), (t, i)
            assert plan.predicted_return == want.predicted_return, (t, i)
            assert {m.receiver for m in sent} == (set(cfg.neighbours[i]) if planner.message_shape else set())
            for m in sent:
                outbox[m.receiver].append(m)
        reward = float(rng.normal())
        for i, h in enumerate(histories):
            h.push(obs[i], np.asarray(joint.agents[i].action), reward)
        inbox = outbox
        obs = rng.normal(size=(cfg.n_agents, cfg.obs_dim))


@pytest.mark.parametrize(("n_agents", "discrete", "context"), [
    (2, False, "attention"), (4, False, "attention"), (2, True, "attention"), (4, True, "attention"),
    (2, False, "mlp"), (2, False, "none"),
])
@pytest.mark.parametrize("mode", ["beam", "greedy"])
def test_decentralized_plans_equal_the_joint_plan(n_agents: int, discrete: bool, context: str, mode: str) -> None:
    planner = Planner(planner_model(n_agents, discrete, context, perturb=True))
    _episode(planner, PlannerConfig(beam_width=4, horizon=1, mode=mode, precision="fp32"))  # type: ignore[arg-type]


def test_the_message_shape_is_the_models() -> None:
    planner = Planner(planner_model(2))
    assert planner.message_shape == (3, 16)  # T_p queries of n_embd
    assert Planner(planner_model(2, context="mlp")).message_shape == (1, 16)
    assert Planner(planner_model(2, context="none")).message_shape is None


def test_messages_must_come_from_a_neighbour_in_the_models_shape() -> None:
    planner = Planner(planner_model(2))
    state = AgentState.start(np.zeros(3), act_dim=2)
    config = PlannerConfig(beam_width=2, horizon=1, seed=0)
    good = np.zeros((3, 16), np.float32)
    with pytest.raises(InvalidRequest, match="not a neighbour"):
        planner.plan_agent(0, state, [Message(0, 0, good, np.ones(3, bool))], config)
    with pytest.raises(InvalidRequest, match="context values"):
        planner.plan_agent(0, state, [Message(1, 0, np.zeros((2, 16), np.float32), np.ones(2, bool))], config)
    with pytest.raises(InvalidRequest, match="finite"):
        planner.plan_agent(0, state, [Message(1, 0, np.full((3, 16), np.nan, np.float32), np.ones(3, bool))], config)
    with pytest.raises(InvalidRequest) as bad:
        planner.plan_agent(5, state, [], config)
    assert bad.value.field == "agent"


def test_the_received_messages_are_what_the_plan_reads() -> None:
    """Without its neighbour's message an agent plans differently: the context really comes over the wire."""
    planner = Planner(planner_model(2, perturb=True))
    config = PlannerConfig(beam_width=4, horizon=1, precision="fp32")
    rng = np.random.default_rng(3)
    states = [AgentState(rng.normal(size=3), rng.normal(size=(2, 3)), rng.uniform(-1, 1, (2, 2)), rng.normal(size=2))
              for _ in range(2)]
    sent = planner.messages([(1, states[1])])[0]  # agent 1's message to agent 0, from agent 1's history
    assert [m.receiver for m in sent] == [0] and sent[0].valid.tolist() == [False, True, True]  # h = 2 of T_p = 3
    with_msg, _ = planner.plan_agent(0, states[0], sent, config, seed=1)
    without, _ = planner.plan_agent(0, states[0], [], config, seed=1)
    joint = planner.plan([states], config, seeds=[1])[0].agents[0]
    assert with_msg.predicted_return == joint.predicted_return != without.predicted_return


def test_the_planning_service_plans_decentralized_requests_like_the_planner(tmp_path: Path) -> None:
    from servers import publish_tiny

    from comat_core.planning.service import PlanningService, ServiceConfig
    from comat_core.registry import open_registry

    registry = open_registry(tmp_path / "home")
    publish_tiny(registry, tmp_path)
    with PlanningService(registry, ServiceConfig(max_wait_ms=5.0)) as svc:
        _, loaded = svc.loaded("tiny")
        planner = Planner(loaded)
        rng = np.random.default_rng(0)
        states = [AgentState(rng.normal(size=3), rng.normal(size=(2, 3)), rng.uniform(-1, 1, (2, 2)),
                             rng.normal(size=2)) for _ in range(2)]
        planner_cfg = {"beam_width": 4, "horizon": 1, "seed": 7, "precision": "fp32"}
        joint = svc.plan("tiny", states, planner_cfg)
        inbox = planner.messages([(1, states[1])])[0]
        futures = [svc.submit("tiny", [states[0]] * 2, planner_cfg, only=[0], received=inbox),
                   svc.submit("tiny", [states[1]] * 2, planner_cfg, only=[1],
                              received=planner.messages([(0, states[0])])[0])]
        answers = [f.result(30) for f in futures]
        for i, answer in enumerate(answers):
            assert np.array_equal(answer.agents[0].action, joint.agents[i].action)
            assert answer.messages is not None and [m.receiver for m in answer.messages] == [1 - i]
        with pytest.raises(InvalidRequest) as bad:
            svc.submit("tiny", [states[0]] * 2, planner_cfg, only=[0], received=[inbox[0], inbox[0]])
        assert bad.value.field == "messages"
        with pytest.raises(InvalidRequest, match=r"none came from \[1\]") as missing:  # history, yet no message
            svc.submit("tiny", [states[0]] * 2, planner_cfg, only=[0], received=[])
        assert missing.value.field == "messages"
        start = AgentState.start(states[0].observation, act_dim=2)  # the episode's first step goes without
        assert svc.submit("tiny", [start] * 2, planner_cfg, only=[0], received=[]).result(30).messages


def _rest_agent_body(agent: int, state: AgentState, inbox: list[dict], planner: dict) -> dict:
    from servers import agents_json

    return {"model": "tiny", "agent": agent, "state": agents_json([state])[0],
            "messages": [{"sender": m["sender"], "context": m["context"], "valid": m["valid"]} for m in inbox],
            "planner": planner}


@pytest.mark.parametrize("n_agents", [2, 4])
def test_over_rest_each_agent_plans_alone_and_gets_the_joint_action(tmp_path: Path, n_agents: int) -> None:
    import httpx
    from servers import agents_json, publish_tiny, rest_server

    from comat_core.planning.service import PlanningService, ServiceConfig
    from comat_core.registry import open_registry

    registry = open_registry(tmp_path / "home")
    publish_tiny(registry, tmp_path, n_agents=n_agents)
    planner = {"beam_width": 4, "horizon": 1, "precision": "fp32"}
    rng = np.random.default_rng(1)
    histories = [AgentHistory(2) for _ in range(n_agents)]
    inbox: list[list[dict]] = [[] for _ in range(n_agents)]
    with PlanningService(registry, ServiceConfig(max_wait_ms=2.0)) as svc, rest_server(svc) as srv, \
            httpx.Client(base_url=srv.url, timeout=30) as http:
        shape = http.get("/v1/models/tiny/versions/1").json()["message_shape"]
        assert shape == [2, 16]  # T_p 2 queries of n_embd 16
        for t in range(4):  # past T_p = 2
            obs = rng.normal(size=(n_agents, 3))
            states = [h.state(obs[i], (2,), None) for i, h in enumerate(histories)]
            seeded = {**planner, "seed": step_seed(5, t)}
            joint = http.post("/v1/plan", json={"model": "tiny", "agents": agents_json(states), "planner": seeded})
            assert joint.status_code == 200, joint.text
            outbox: list[list[dict]] = [[] for _ in range(n_agents)]
            for i in range(n_agents):
                answer = http.post("/v1/plan/agent", json=_rest_agent_body(i, states[i], inbox[i], seeded))
                assert answer.status_code == 200, answer.text
                got = answer.json()
                assert got["agent"]["action"] == joint.json()["agents"][i]["action"], (t, i)
                for m in got["messages"]:
                    assert np.shape(m["context"]) == tuple(shape)
                    outbox[m["receiver"]].append({**m, "sender": i})
            for i, h in enumerate(histories):
                h.push(obs[i], np.asarray(joint.json()["agents"][i]["action"]), 0.5)
            inbox = outbox
        bad = http.post("/v1/plan/agent", json={**_rest_agent_body(0, states[0], inbox[0], planner),
                                                "messages": [{"sender": 0, "context": [[0.0] * 16] * 2,
                                                              "valid": [True, True]}]})
        assert bad.status_code == 422 and bad.json()["error"]["field"].startswith("messages[0]")


@pytest.mark.mujoco
@pytest.mark.slow
def test_agents_in_their_own_processes_across_two_replicas_play_the_joint_episode(tmp_path: Path) -> None:
    """comat-eval --transport decentral: each agent a process of its own, exchanging only messages, its calls
    alternating between two comat-serve replicas of one registry; the returns are the joint transport's."""
    from servers import comat_serve
    from test_evaluate import train_tiny_halfcheetah

    from comat_core.registry import open_registry
    from comat_eval.evaluate import evaluate
    from comat_eval.transports import open_transport

    home = tmp_path / "home"
    open_registry(home).publish(train_tiny_halfcheetah(tmp_path / "run"), "tiny-hc", aliases=("default",))
    planner = {"beam_width": 4, "horizon": 1, "precision": "fp32"}
    flags = ("--default-model", "tiny-hc", "--no-batching")
    with comat_serve(home, *flags) as a, comat_serve(home, *flags) as b:
        with open_transport("grpc-unary", "tiny-hc", planner, target=a["target"]) as joint:
            want = evaluate(joint, "2-halfcheetah", [0, 1], max_steps=6, progress=False)
        both = f"{a['target']},{b['target']}"
        with open_transport("decentral", "tiny-hc", planner, target=both) as apart:
            got = evaluate(apart, "2-halfcheetah", [0, 1], max_steps=6, progress=False)
    assert got["transport"] == "decentral" and got["model"] == want["model"]
    assert [e["return"] for e in got["episodes"]] == [e["return"] for e in want["episodes"]]


def test_over_grpc_unary_and_stream_discrete_agents_get_the_joint_actions(tmp_path: Path) -> None:
    from servers import comat_serve, publish_tiny

    from client.grpc import PlannerGrpcClient
    from comat_core.registry import open_registry

    publish_tiny(open_registry(tmp_path / "home"), tmp_path, n_agents=4, discrete=True)
    planner = {"beam_width": 4, "horizon": 1, "precision": "fp32"}
    rng = np.random.default_rng(2)
    histories = [AgentHistory(2) for _ in range(4)]
    inbox: list[list[Message]] = [[] for _ in range(4)]
    with comat_serve(tmp_path / "home", "--default-model", "tiny") as ports, \
            PlannerGrpcClient(ports["target"]) as client:
        shape = next(v["shape"] for v in client.model("tiny")["versions"])
        assert shape["message_shape"] == [2, 16]
        streams = [client.agent_plan_stream(timeout_s=60) for _ in range(4)]
        for t in range(3):
            obs = rng.normal(size=(4, 3))
            legal = np.ones((4, 5), bool)
            legal[:, t] = False  # a masked action is never chosen
            states = [h.state(obs[i], (), legal[i]) for i, h in enumerate(histories)]
            seeded = {**planner, "seed": step_seed(9, t)}
            joint = client.plan("tiny", states, planner=seeded)
            outbox: list[list[Message]] = [[] for _ in range(4)]
            for i in range(4):
                unary = client.plan_agent("tiny", i, states[i], inbox[i], planner=seeded)
                streamed = streams[i].step("tiny", i, states[i], inbox[i], planner=seeded)
                assert unary["agent"]["action"] == streamed["agent"]["action"] == joint["agents"][i]["action"]
                assert unary["agent"]["action"] != t
                for m in unary["messages"]:
                    outbox[m.receiver].append(m)
            for i, h in enumerate(histories):
                h.push(obs[i], np.asarray(joint["agents"][i]["action"]), 1.0)
            inbox = outbox
        for stream in streams:
            stream.close()
