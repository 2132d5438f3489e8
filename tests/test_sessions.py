"""Streaming episode sessions without a transport: step checks, readiness, history rows, joining, cleanup."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from servers import publish_tiny

from comat_core.episode import AgentState, step_seed
from comat_core.errors import DeadlineExceeded, InvalidRequest, ModelNotFound
from comat_core.planning.service import PlanningService, ServiceConfig
from comat_core.registry import open_registry
from comat_wire.models import ModelShape
from service.grpc.sessions import Session, SessionAborted, SessionManager, SessionsFull
from service.grpc.steps import OpenSpec, SessionModel, StepInput, check_step

CONT = SessionModel("m", 1, ModelShape(n_agents=4, obs_dim=3, act_dim=2, n_actions=0, discrete=False, context_len=2,
                                       horizon=1), neighbours=((1, 3), (0, 2), (1, 3), (0, 2)))
DISC = SessionModel("d", 1, ModelShape(n_agents=2, obs_dim=3, act_dim=1, n_actions=5, discrete=True, context_len=2,
                                       horizon=1), neighbours=((1,), (0,)))
PLANNER = {"beam_width": 4, "horizon": 1}


def obs(value: float = 0.5, n: int = 3) -> np.ndarray:
    return np.full(n, value, np.float32)


# -- check_step: every bad step names its field --


@pytest.mark.parametrize(
    ("model", "expected_t", "step", "field"),
    [
        (CONT, 0, StepInput(1, obs()), "step.t"),
        (CONT, 2, StepInput(1, obs(), 0.0), "step.t"),
        (CONT, 0, StepInput(0, obs(n=2)), "step.observation"),
        (CONT, 0, StepInput(0, np.array([0.0, np.nan, 1.0], np.float32)), "step.observation"),
        (CONT, 0, StepInput(0, obs(), reward=1.0), "step.reward"),
        (CONT, 1, StepInput(1, obs()), "step.reward"),
        (CONT, 1, StepInput(1, obs(), reward=float("inf")), "step.reward"),
        (CONT, 0, StepInput(0, obs(), legal=np.ones(5, bool)), "step.legal"),
        (CONT, 0, StepInput(0, obs(), action_taken=np.zeros(2, np.float32)), "step.action_taken"),
        (CONT, 1, StepInput(1, obs(), 0.0, action_taken=np.zeros(3, np.float32)), "step.action_taken"),
        (CONT, 1, StepInput(1, obs(), 0.0, action_taken=2), "step.discrete_action_taken"),
        (DISC, 0, StepInput(0, obs(), legal=np.ones(4, bool)), "step.legal"),
        (DISC, 0, StepInput(0, obs(), legal=np.zeros(5, bool)), "step.legal"),
        (DISC, 1, StepInput(1, obs(), 0.0, action_taken=5), "step.discrete_action_taken"),
        (DISC, 1, StepInput(1, obs(), 0.0, action_taken=np.zeros(1, np.float32)), "step.discrete_action_taken"),
    ],
)
def test_bad_steps_name_their_field(model: SessionModel, expected_t: int, step: StepInput, field: str) -> None:
    with pytest.raises(InvalidRequest) as err:
        check_step(step, model, expected_t)
    assert err.value.field == field
    assert str(err.value).startswith(field)


def test_a_good_step_is_normalised() -> None:
    step = check_step(StepInput(1, [1, 2, 3], 0.5, legal=[True, False, True, True, True], action_taken=2), DISC, 1)
    assert step.observation.dtype == np.float32 and step.observation.shape == (3,)
    assert step.legal is not None and step.legal.dtype == bool
    assert step.action_taken == 2 and step.reward == 0.5


# -- readiness and the rows of a plan request --


def _session(model: SessionModel = CONT) -> Session:
    return Session(OpenSpec("s", "m", 0, model.shape.n_agents, dict(PLANNER), seed=3), model, 0.0)


def _do(session: Session, agent: int, t: int, value: float, reward: float | None = None) -> None:
    """Agent ``agent`` sends step t and is planned with action (value, -value)."""
    session.record(agent, check_step(StepInput(t, obs(value), reward), session.model, t))
    session.records[agent][t].action = np.array([value, -value], np.float32)


def test_an_agent_waits_only_for_its_neighbours_previous_step() -> None:
    s = _session()
    assert s.blocker(0, 0) is None  # the first step needs nobody
    _do(s, 0, 0, 0.0)
    s.record(0, check_step(StepInput(1, obs(1.0), 1.0), CONT, 1))
    assert s.blocker(0, 1) == 1
    _do(s, 1, 0, 0.1)
    assert s.blocker(0, 1) == 3  # agent 2 is no neighbour of 0: never waited for
    s.record(3, check_step(StepInput(0, obs(0.3)), CONT, 0))
    assert s.blocker(0, 1) == 3  # observed but not planned yet
    s.records[3][0].action = np.zeros(2, np.float32)
    assert s.blocker(0, 1) is None


def test_request_rows_hold_own_and_neighbour_history_up_to_t_minus_1() -> None:
    s = _session()
    for t in range(3):
        for i in (0, 1, 3):
            _do(s, i, t, 10 * i + t, None if t == 0 else float(t))
    s.record(0, check_step(StepInput(3, obs(99.0), 3.0), CONT, 3))
    rows = s.request(0, 3)
    assert len(rows) == 4
    np.testing.assert_array_equal(rows[0].observation, obs(99.0))
    for i in (0, 1, 3):  # own and neighbours: steps 1 and 2 (T_p = 2), the team rewards after them
        np.testing.assert_array_equal(rows[i].history_observations, [obs(10 * i + 1), obs(10 * i + 2)])
        np.testing.assert_array_equal(rows[i].history_actions[:, 0], [10 * i + 1, 10 * i + 2])
        np.testing.assert_array_equal(rows[i].history_rewards, [2.0, 3.0])  # 1 and 3 have not sent step 3
    assert rows[2].history_observations.shape == (0, 3)  # not a neighbour: no context, nothing to wait for
    np.testing.assert_array_equal(rows[1].observation, np.zeros(3))


def test_history_is_a_ring_of_context_len_plus_two_steps() -> None:
    s = _session()
    for t in range(12):
        _do(s, 0, t, float(t), None if t == 0 else 0.0)
    assert sorted(s.records[0]) == [8, 9, 10, 11]


def test_action_taken_replaces_the_planned_action() -> None:
    s = _session()
    _do(s, 0, 0, 0.5)
    s.record(0, check_step(StepInput(1, obs(), 1.0, action_taken=np.array([7.0, 8.0])), CONT, 1))
    np.testing.assert_array_equal(s.records[0][0].action, [7.0, 8.0])


# -- the manager against a real planning service --


@pytest.fixture
def service(tmp_path: Path) -> Iterator[PlanningService]:
    registry = open_registry(tmp_path / "home")
    publish_tiny(registry, tmp_path)
    publish_tiny(registry, tmp_path, name="tiny4", n_agents=4)
    with PlanningService(registry, ServiceConfig(max_wait_ms=1.0)) as svc:
        yield svc


def spec(agent: int, session_id: str = "ep", **kw: Any) -> OpenSpec:
    base: dict[str, Any] = dict(session_id=session_id, model="tiny", agent=agent, n_agents=2, planner=dict(PLANNER),
                                seed=11)
    base.update(kw)
    return OpenSpec(**base)


def test_two_agents_are_planned_like_joint_plans_of_the_same_history(service: PlanningService) -> None:
    rng = np.random.default_rng(0)
    observations = rng.normal(size=(4, 2, 3)).astype(np.float32)  # (T, A, obs_dim)

    async def run() -> list[list[Any]]:
        manager = SessionManager(service)
        handles = [await manager.open(spec(i)) for i in range(2)]

        async def agent(i: int) -> list[Any]:
            out = []
            for t in range(4):
                step = StepInput(t, observations[t, i], None if t == 0 else 0.25 * t)
                out.append((await handles[i].step(step)).action)
            handles[i].detach(clean=True)
            return out

        got = await asyncio.gather(agent(0), agent(1))
        assert len(manager) == 0
        return got

    got = asyncio.run(run())
    for t in range(4):
        h = min(t, 2)
        agents = [
            AgentState(observations[t, i], observations[t - h : t, i], np.array(got[i][t - h : t]).reshape(h, 2),
                       np.array([0.25 * (s + 1) for s in range(t - h, t)], np.float32))
            for i in range(2)
        ]
        joint = service.plan("tiny:1", agents, {**PLANNER, "seed": step_seed(11, t)})
        for i in range(2):
            np.testing.assert_array_equal(got[i][t], joint.agents[i].action)


def test_a_step_waits_until_its_neighbour_has_been_planned(service: PlanningService) -> None:
    async def run() -> None:
        manager = SessionManager(service)
        a0, a1 = [await manager.open(spec(i)) for i in range(2)]
        await a0.step(StepInput(0, obs()))
        pending = asyncio.create_task(a0.step(StepInput(1, obs(), 1.0)))
        await asyncio.sleep(0.05)
        assert not pending.done()
        await a1.step(StepInput(0, obs()))
        out = await asyncio.wait_for(pending, 5.0)
        assert out.t == 1 and out.wait_s > 0.04

    asyncio.run(run())


def test_joining_must_agree_with_the_session(service: PlanningService) -> None:
    async def run() -> None:
        manager = SessionManager(service)
        await manager.open(spec(0))
        cases = [
            (spec(1, model="tiny:1"), "open.model"),
            (spec(1, n_agents=3), "open.n_agents"),
            (spec(1, seed=12), "open.seed"),
            (spec(1, planner={"beam_width": 8}), "open.planner"),
            (spec(0), "open.agent"),
            (spec(2, session_id="other"), "open.agent"),
            (spec(0, session_id="other2", n_agents=4), "open.n_agents"),
            (spec(0, session_id="other3", planner={"beam_width": 0}), "open.planner.beam_width"),
            (spec(0, session_id=""), "open.session_id"),
        ]
        for bad, field in cases:
            with pytest.raises(InvalidRequest) as err:
                await manager.open(bad)
            assert err.value.field == field, bad
        assert list(manager.sessions) == ["ep"]  # refused openings leave nothing behind
        with pytest.raises(ModelNotFound):
            await manager.open(spec(0, session_id="x", model="nope"))

    asyncio.run(run())


def test_the_session_table_is_bounded(service: PlanningService) -> None:
    async def run() -> None:
        manager = SessionManager(service, max_sessions=2)
        await manager.open(spec(0, "a"))
        await manager.open(spec(0, "b"))
        with pytest.raises(SessionsFull):
            await manager.open(spec(0, "c"))
        await manager.open(spec(1, "a"))  # joining an existing session needs no room

    asyncio.run(run())


def test_an_abnormal_end_closes_the_session_and_frees_waiting_peers(service: PlanningService) -> None:
    async def run() -> None:
        manager = SessionManager(service)
        a0, a1 = [await manager.open(spec(i)) for i in range(2)]
        await a0.step(StepInput(0, obs()))
        pending = asyncio.create_task(a0.step(StepInput(1, obs(), 1.0)))
        await asyncio.sleep(0.01)
        a1.detach(clean=False)
        assert len(manager) == 0
        with pytest.raises(SessionAborted, match="ended abnormally"):
            await asyncio.wait_for(pending, 5.0)

    asyncio.run(run())


def test_a_peer_that_left_cleanly_before_its_step_aborts_the_waiter(service: PlanningService) -> None:
    async def run() -> None:
        manager = SessionManager(service)
        a0, a1 = [await manager.open(spec(i)) for i in range(2)]
        await a0.step(StepInput(0, obs()))
        a1.detach(clean=True)
        assert len(manager) == 1  # agent 0 is still attached
        with pytest.raises(SessionAborted, match="agent 1 left"):
            await a0.step(StepInput(1, obs(), 1.0))
        a0.detach(clean=False)
        assert len(manager) == 0

    asyncio.run(run())


def test_a_step_waiting_past_its_deadline_fails(service: PlanningService) -> None:
    async def run() -> None:
        manager = SessionManager(service)
        a0 = await manager.open(spec(0))
        await a0.step(StepInput(0, obs()))
        with pytest.raises(DeadlineExceeded, match="waiting for agent 1"):
            await a0.step(StepInput(1, obs(), 1.0), deadline=time.monotonic() + 0.05)

    asyncio.run(run())


def test_idle_sessions_are_swept(service: PlanningService) -> None:
    now = [0.0]

    async def run() -> None:
        manager = SessionManager(service, idle_s=10.0, clock=lambda: now[0])
        a0 = await manager.open(spec(0, "idle"))
        await manager.open(spec(0, "busy"))
        now[0] = 8.0
        manager.touch(manager.sessions["busy"])
        now[0] = 11.0
        assert manager.sweep() == ["idle"]
        assert list(manager.sessions) == ["busy"]
        with pytest.raises(SessionAborted, match="idle"):
            await a0.step(StepInput(0, obs()))

    asyncio.run(run())
