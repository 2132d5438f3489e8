"""PlanningService: plans from a real registry, batches concurrent requests, refuses what it cannot serve."""

from __future__ import annotations

import asyncio
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from servers import block_worker, make_agents, publish_tiny

from comat_core.episode import step_seed
from comat_core.errors import DeadlineExceeded, InvalidRequest, ModelNotFound, QueueFull
from comat_core.planning.planner import Planner, PlannerConfig, plan_bytes
from comat_core.planning.service import BatchReport, PlanningService, PlanResult, ServiceClosed, ServiceConfig
from comat_core.registry import Registry, open_registry

FAST = {"beam_width": 4, "horizon": 1}


@pytest.fixture
def service(registry: Registry) -> Iterator[PlanningService]:
    svc = PlanningService(registry, ServiceConfig(max_wait_ms=20.0))
    yield svc
    svc.close()


class Clock:
    """The planning modules' ``time``, whose ``monotonic()`` the test moves on by hand: deadlines pass when the
    test says so, not when a machine happens to be slow enough."""

    def __init__(self) -> None:
        self.ahead = 0.0

    def monotonic(self) -> float:
        return time.monotonic() + self.ahead

    def __getattr__(self, name: str) -> Any:
        return getattr(time, name)


@pytest.fixture
def clock(monkeypatch: pytest.MonkeyPatch) -> Clock:
    """A Clock as the ``time`` of every planning module that reads it (the service's, its workers')."""
    fake = Clock()
    for name, module in list(sys.modules.items()):
        if name.startswith("comat_core.planning") and getattr(module, "time", None) is time:
            monkeypatch.setattr(module, "time", fake)
    return fake


@pytest.fixture
def hold(monkeypatch: pytest.MonkeyPatch) -> tuple[threading.Event, threading.Event]:
    """(entered, release): the next plan that has a stop check is parked at its first one (before its first
    token), ``entered`` set, until ``release`` is set; the check then answers as it would have."""
    real = Planner.plan
    entered, release = threading.Event(), threading.Event()

    def plan(self: Planner, *args: Any, stop: Any = None, **kwargs: Any) -> Any:
        if stop is None or entered.is_set():
            return real(self, *args, stop=stop, **kwargs)

        def held() -> bool:
            if not entered.is_set():
                entered.set()
                release.wait(30)
            return bool(stop())

        return real(self, *args, stop=held, **kwargs)

    monkeypatch.setattr(Planner, "plan", plan)
    return entered, release


def test_step_seed_is_pure_and_in_range() -> None:
    assert step_seed(3, 7) == step_seed(3, 7)
    assert len({step_seed(3, t) for t in range(100)}) == 100
    assert all(0 <= step_seed(s, t) < 2**62 for s in (0, 1, 2**62 - 1) for t in (0, 1, 10**6))


def test_plan_answers_every_agent(service: PlanningService) -> None:
    result = service.plan("tiny", make_agents(), FAST)
    assert (result.model, result.version) == ("tiny", 1)
    assert [a.agent for a in result.agents] == [0, 1]
    assert all(np.asarray(a.action).shape == (2,) and np.isfinite(a.predicted_return) for a in result.agents)
    assert set(result.timings) == {"queue_s", "plan_s", "total_s", "batch_size"}
    assert result.timings["batch_size"] == 1


def test_seeded_plan_equals_direct_planner(service: PlanningService, registry: Registry) -> None:
    agents = make_agents(h=2, seed=3)
    result = service.plan("tiny@default", agents, {**FAST, "seed": 11})
    direct = Planner(registry.load("tiny:1")).plan([agents], PlannerConfig(beam_width=4, horizon=1, seed=11))[0]
    for got, want in zip(result.agents, direct.agents, strict=True):
        np.testing.assert_array_equal(got.action, want.action)
        assert got.predicted_return == pytest.approx(want.predicted_return)


def test_plan_only_some_agents(service: PlanningService) -> None:
    agents = make_agents(seed=4)
    joint = service.plan("tiny", agents, {**FAST, "seed": 5})
    alone = service.plan("tiny", agents, {**FAST, "seed": 5}, only=[1])
    assert [a.agent for a in alone.agents] == [1]
    np.testing.assert_array_equal(alone.agents[0].action, joint.agents[1].action)


def test_concurrent_submits_are_batched_and_all_answered(service: PlanningService, registry: Registry) -> None:
    """24 requests queued while the worker is busy are planned in batches of at most max_batch (16)."""
    release = block_worker(service)
    reports: list[BatchReport] = []
    service.observers.append(reports.append)
    requests = [make_agents(seed=s) for s in range(24)]
    futures = [service.submit("tiny", a, {**FAST, "seed": s}) for s, a in enumerate(requests)]
    release.set()
    results = [f.result(10) for f in futures]
    assert [r.size for r in reports] == [16, 8]
    assert [r.timings["batch_size"] for r in results] == [16.0] * 16 + [8.0] * 8
    planner = Planner(registry.load("tiny:1"))
    for s, (agents, result) in enumerate(zip(requests, results, strict=True)):  # batching changes no plan
        want = planner.plan([agents], PlannerConfig(beam_width=4, horizon=1, seed=s))[0]
        np.testing.assert_array_equal(result.agents[0].action, want.agents[0].action)


def test_different_planner_configs_never_share_a_batch(service: PlanningService) -> None:
    """Eight queued requests, beam widths 2 and 3 in turn: one batch of each width, in the order they came."""
    release = block_worker(service)
    reports: list[BatchReport] = []
    service.observers.append(reports.append)
    futures = [service.submit("tiny", make_agents(), {"beam_width": 2 + s % 2, "horizon": 1}) for s in range(8)]
    release.set()
    results = [f.result(10) for f in futures]
    assert [r.size for r in reports] == [4, 4]
    assert [r.timings["batch_size"] for r in results] == [4.0] * 8


def test_no_batching_plans_one_at_a_time(registry: Registry) -> None:
    with PlanningService(registry, ServiceConfig(batching=False, max_wait_ms=20.0)) as svc:
        release = block_worker(svc)  # all six queued together, as a batching service would batch them
        futures = [svc.submit("tiny", make_agents(), FAST) for _ in range(6)]
        release.set()
        assert [f.result(10).timings["batch_size"] for f in futures] == [1.0] * 6


def test_full_queue_is_refused(registry: Registry) -> None:
    with PlanningService(registry, ServiceConfig(max_queue=2, max_wait_ms=0.0)) as svc:
        release = block_worker(svc)
        queued = [svc.submit("tiny", make_agents(), FAST) for _ in range(2)]
        with pytest.raises(QueueFull):
            svc.submit("tiny", make_agents(), FAST)
        assert svc.stats()["queue_depth"] == 2
        release.set()
        assert all(len(f.result(10).agents) == 2 for f in queued)


def test_expired_deadline_is_not_planned(registry: Registry, clock: Clock) -> None:
    with PlanningService(registry, ServiceConfig(max_wait_ms=0.0)) as svc:
        release = block_worker(svc)
        late = svc.submit("tiny", make_agents(), FAST, deadline=clock.monotonic() + 60)
        clock.ahead = 120  # its deadline passes while it waits behind the blocking request
        release.set()
        with pytest.raises(DeadlineExceeded, match="in the queue"):
            late.result(10)
        assert len(svc.plan("tiny", make_agents(), FAST).agents) == 2  # planned after the late one was dropped
        counts = svc.stats()["models"]["tiny:1"]
        assert (counts["batches"], counts["planned"]) == (2, 2)  # the blocking request and the last one only
        with pytest.raises(DeadlineExceeded):
            svc.plan("tiny", make_agents(), FAST, deadline=clock.monotonic() - 1.0)


def test_unknown_model(service: PlanningService) -> None:
    for ref in ("nope", "tiny:9", "tiny@prod"):
        with pytest.raises(ModelNotFound):
            service.submit(ref, make_agents())


@pytest.mark.parametrize(
    ("planner", "only", "agents", "field"),
    [
        ({"beam_widht": 4}, None, None, "planner.beam_widht"),
        ({"beam_width": 0}, None, None, "planner.beam_width"),
        ({"beam_width": "4"}, None, None, "planner.beam_width"),
        ({"beam_width": True}, None, None, "planner.beam_width"),
        ({"cdf_act": float("nan")}, None, None, "planner.cdf_act"),
        ({"mode": "best"}, None, None, "planner.mode"),
        ({"horizon": 3}, None, None, "planner.horizon"),
        ({"seed": -1}, None, None, "planner.seed"),
        ({"beam_width": 100_000}, None, None, "planner.beam_width"),
        (None, [2], None, "plan_agents"),
        (None, [], None, "plan_agents"),
        (None, [0, 0], None, "plan_agents"),
        (None, None, make_agents(3), "agents"),
        (None, None, make_agents(h=3), "agents[0].history"),
        (None, None, make_agents(obs_dim=4), "agents[0].observation"),
    ],
)
def test_bad_requests_name_the_field(
    service: PlanningService, planner: dict | None, only: list[int] | None, agents: list | None, field: str
) -> None:
    with pytest.raises(InvalidRequest) as err:
        service.submit("tiny", agents or make_agents(), planner, only=only)
    assert err.value.field == field


def test_nan_observation_and_too_many_agents(registry: Registry) -> None:
    agents = make_agents()
    agents[1].observation[0] = np.nan
    with PlanningService(registry, ServiceConfig(max_agents=2)) as svc:
        with pytest.raises(InvalidRequest) as err:
            svc.submit("tiny", agents)
        assert err.value.field == "agents[1].observation"
        with pytest.raises(InvalidRequest) as err:
            svc.submit("tiny", make_agents(3))
        assert err.value.field == "agents" and "at most 2" in str(err.value)


def test_alias_move_is_picked_up(service: PlanningService, registry: Registry, tmp_path: Path) -> None:
    publish_tiny(registry, tmp_path, seed=1, aliases=())
    assert service.plan("tiny@default", make_agents(), FAST).version == 1
    registry.set_alias("tiny", "default", 2)
    assert service.plan("tiny@default", make_agents(), FAST).version == 2
    assert service.plan("tiny:1", make_agents(), FAST).version == 1
    assert set(service.stats()["models"]) == {"tiny:1", "tiny:2"}


def test_idle_workers_retire_and_come_back(registry: Registry) -> None:
    with PlanningService(registry, ServiceConfig(idle_worker_s=0.05)) as svc:
        svc.plan("tiny", make_agents(), FAST)
        until = time.monotonic() + 30
        while svc._workers:  # once idle for 50 ms it retires, and the service lets go of it and its planners
            assert time.monotonic() < until, "the idle worker never retired"
            time.sleep(0.01)
        assert svc.stats()["models"] == {}
        assert len(svc.plan("tiny", make_agents(), FAST).agents) == 2


def test_close_fails_queued_requests(registry: Registry) -> None:
    svc = PlanningService(registry, ServiceConfig(max_wait_ms=0.0))
    release = block_worker(svc)
    queued = svc.submit("tiny", make_agents(), FAST)
    closing = threading.Thread(target=svc.close)  # waits for the blocked batch to finish
    closing.start()
    with pytest.raises(ServiceClosed):
        queued.result(30)  # failed by close() while the worker was still busy with the batch before it
    release.set()
    closing.join(30)
    assert not closing.is_alive()
    with pytest.raises(ServiceClosed):
        svc.submit("tiny", make_agents())


def test_a_failing_batch_leaves_the_worker_alive(service: PlanningService) -> None:
    service.plan("tiny", make_agents(), FAST)
    worker = next(iter(service._workers.values()))
    real = worker.planner.plan

    def broken(*args: object, **kwargs: object) -> object:
        worker.planner.plan = real  # type: ignore[method-assign]
        raise RuntimeError("boom")

    worker.planner.plan = broken  # type: ignore[method-assign]
    with pytest.raises(RuntimeError, match="boom"):
        service.plan("tiny", make_agents(), FAST)
    assert len(service.plan("tiny", make_agents(), FAST).agents) == 2


def test_plan_async_and_its_deadline(service: PlanningService) -> None:
    async def go() -> tuple[PlanResult, BaseException | None]:
        result = await service.plan_async("tiny", make_agents(), FAST)
        release = block_worker(service)
        try:
            await service.plan_async("tiny", make_agents(), FAST, deadline=time.monotonic() + 0.05)
        except DeadlineExceeded as exc:
            return result, exc
        finally:
            release.set()
        return result, None

    result, err = asyncio.run(go())
    assert len(result.agents) == 2
    assert isinstance(err, DeadlineExceeded)


def test_a_plan_past_its_deadline_is_stopped_between_tokens(
    registry: Registry, clock: Clock, hold: tuple[threading.Event, threading.Event]
) -> None:
    """Nobody waits for it any more, so it stops costing anything: the next request is planned at once."""
    entered, release = hold
    with PlanningService(registry, ServiceConfig(max_wait_ms=0.0)) as svc:
        late = svc.submit("tiny", make_agents(), FAST, deadline=clock.monotonic() + 60)
        assert entered.wait(30)  # taken up in time, and about to generate its first token
        clock.ahead = 120  # now its deadline has passed
        release.set()
        with pytest.raises(DeadlineExceeded, match="the plan was stopped"):
            late.result(30)
        assert svc.plan("tiny", make_agents(), FAST).agents  # the worker is free again


def test_closing_the_service_stops_the_plan_in_flight(
    registry: Registry, hold: tuple[threading.Event, threading.Event]
) -> None:
    entered, release = hold
    svc = PlanningService(registry, ServiceConfig(max_wait_ms=0.0))
    running = svc.submit("tiny", make_agents(), FAST)
    assert entered.wait(30)
    svc.close(timeout=0.0)  # tells the plan in flight to stop, and does not wait for it
    release.set()
    with pytest.raises(ServiceClosed, match="the plan was stopped"):
        running.result(30)


def test_a_plan_with_time_left_is_not_stopped(
    registry: Registry, clock: Clock, hold: tuple[threading.Event, threading.Event]
) -> None:
    entered, release = hold
    with PlanningService(registry, ServiceConfig(max_wait_ms=0.0)) as svc:
        running = svc.submit("tiny", make_agents(), FAST, deadline=clock.monotonic() + 60)
        assert entered.wait(30)
        clock.ahead = 30  # half its time gone: it goes on
        release.set()
        result = running.result(30)
    assert len(result.agents) == 2


def test_a_plan_above_the_memory_budget_is_refused_naming_the_estimate(registry: Registry) -> None:
    loaded = registry.load("tiny:1")
    need = plan_bytes(loaded.config, PlannerConfig(beam_width=64, n_expand=4, horizon=1), 2, 2)
    with PlanningService(registry, ServiceConfig(max_plan_bytes=need - 1)) as svc:
        with pytest.raises(InvalidRequest, match="MiB of working memory") as err:
            svc.submit("tiny", make_agents(), {"beam_width": 64, "n_expand": 4, "horizon": 1})
        assert err.value.field == "planner.beam_width"
        assert svc.stats()["queue_depth"] == 0  # refused before it was queued
        assert svc.plan("tiny", make_agents(), FAST).agents  # smaller plans go on


def test_a_batch_holds_no_more_than_the_memory_budget(registry: Registry) -> None:
    """Six queued requests that fit two at a time are planned in batches of at most two."""
    loaded = registry.load("tiny:1")
    wide = {"beam_width": 32, "n_expand": 2, "horizon": 1}
    need = plan_bytes(loaded.config, PlannerConfig(**wide), 2, 2)
    with PlanningService(registry, ServiceConfig(max_plan_bytes=2 * need + need // 2, max_wait_ms=0.0)) as svc:
        release = block_worker(svc)
        reports: list[BatchReport] = []
        svc.observers.append(reports.append)
        futures = [svc.submit("tiny", make_agents(seed=s), {**wide, "seed": s}) for s in range(6)]
        release.set()
        results = [f.result(30) for f in futures]
    assert [r.size for r in reports] == [2, 2, 2]  # in one batch of six without the budget
    assert [r.timings["batch_size"] for r in results] == [2.0] * 6


def test_a_request_is_validated_once(registry: Registry, monkeypatch: pytest.MonkeyPatch) -> None:
    """submit checks the agents into CheckedAgents; the planner's encoding trusts them and checks nothing again."""
    from comat_core.planning import request

    fields: list[str] = []
    real = request._array

    def counted(value: object, field: str, *args: object, **kwargs: object) -> np.ndarray:
        fields.append(field)
        return real(value, field, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(request, "_array", counted)
    with PlanningService(registry, ServiceConfig(max_wait_ms=0.0)) as svc:
        assert len(svc.plan("tiny", make_agents(), FAST).agents) == 2
    assert fields.count("agents[0].observation") == 1 and fields.count("agents[1].history.actions") == 1


def test_checked_agents_are_checked_again_for_another_model(registry: Registry, tmp_path: Path) -> None:
    from comat_core.planning.request import validate_agents

    loaded = registry.load("tiny:1")
    checked = validate_agents(loaded, make_agents())
    assert validate_agents(loaded, checked) is checked
    three = publish_tiny(open_registry(tmp_path / "three"), tmp_path, n_agents=3)
    with pytest.raises(InvalidRequest, match="3 agents"):
        validate_agents(open_registry(tmp_path / "three").load(three.ref), checked)
