"""PlanningService: plans from a real registry, batches concurrent requests, refuses what it cannot serve."""

from __future__ import annotations

import asyncio
import threading
import time
from pathlib import Path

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
def registry(tmp_path: Path) -> Registry:
    reg = open_registry()
    publish_tiny(reg, tmp_path)
    return reg


@pytest.fixture
def service(registry: Registry) -> PlanningService:
    svc = PlanningService(registry, ServiceConfig(max_wait_ms=20.0))
    yield svc
    svc.close()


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
    reports: list[BatchReport] = []
    service.observers.append(reports.append)
    requests = [make_agents(seed=s) for s in range(24)]
    futures = [service.submit("tiny", a, {**FAST, "seed": s}) for s, a in enumerate(requests)]
    results = [f.result(10) for f in futures]
    assert max(r.timings["batch_size"] for r in results) > 1
    assert sum(r.size for r in reports) == 24
    planner = Planner(registry.load("tiny:1"))
    for s, (agents, result) in enumerate(zip(requests, results, strict=True)):  # batching changes no plan
        want = planner.plan([agents], PlannerConfig(beam_width=4, horizon=1, seed=s))[0]
        np.testing.assert_array_equal(result.agents[0].action, want.agents[0].action)


def test_different_planner_configs_never_share_a_batch(service: PlanningService) -> None:
    reports: list[BatchReport] = []
    service.observers.append(reports.append)
    futures = [service.submit("tiny", make_agents(), {"beam_width": 2 + s % 2, "horizon": 1}) for s in range(8)]
    results = [f.result(10) for f in futures]
    assert all(r.timings["batch_size"] <= 4 for r in results)
    assert sum(r.size for r in reports) == 8


def test_no_batching_plans_one_at_a_time(registry: Registry) -> None:
    with PlanningService(registry, ServiceConfig(batching=False, max_wait_ms=20.0)) as svc:
        futures = [svc.submit("tiny", make_agents(), FAST) for _ in range(6)]
        assert all(f.result(10).timings["batch_size"] == 1 for f in futures)


def test_full_queue_is_refused(registry: Registry) -> None:
    with PlanningService(registry, ServiceConfig(max_queue=2, max_wait_ms=0.0)) as svc:
        release = block_worker(svc)
        queued = [svc.submit("tiny", make_agents(), FAST) for _ in range(2)]
        with pytest.raises(QueueFull):
            svc.submit("tiny", make_agents(), FAST)
        assert svc.stats()["queue_depth"] == 2
        release.set()
        assert all(len(f.result(10).agents) == 2 for f in queued)


def test_expired_deadline_is_not_planned(registry: Registry) -> None:
    with PlanningService(registry, ServiceConfig(max_wait_ms=0.0)) as svc:
        release = block_worker(svc)
        late = svc.submit("tiny", make_agents(), FAST, deadline=time.monotonic() + 0.05)
        time.sleep(0.1)
        release.set()
        with pytest.raises(DeadlineExceeded):
            late.result(10)
        time.sleep(0.1)
        assert svc.stats()["models"]["tiny:1"]["planned"] == 1  # only the blocking request was planned
        with pytest.raises(DeadlineExceeded):
            svc.plan("tiny", make_agents(), FAST, deadline=time.monotonic() - 1.0)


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
        time.sleep(0.3)
        assert svc.stats()["models"] == {}
        assert svc._workers == {}  # retired workers let go of their planner
        assert len(svc.plan("tiny", make_agents(), FAST).agents) == 2


def test_close_fails_queued_requests(registry: Registry) -> None:
    svc = PlanningService(registry, ServiceConfig(max_wait_ms=0.0))
    release = block_worker(svc)
    queued = svc.submit("tiny", make_agents(), FAST)
    threading.Timer(0.2, release.set).start()
    svc.close()
    with pytest.raises(ServiceClosed):
        queued.result(1)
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


HEAVY = {"beam_width": 1024, "n_expand": 16, "horizon": 1}  # hundreds of milliseconds for the tiny model
WIDE = ServiceConfig(max_beam_width=1024, max_search_rows=1 << 20, max_wait_ms=0.0)


def _in_flight(svc: PlanningService) -> None:
    until = time.monotonic() + 10.0
    while svc.stats()["in_flight"] < 1:
        assert time.monotonic() < until
        time.sleep(0.005)


def test_a_plan_past_its_deadline_is_stopped_between_tokens(registry: Registry) -> None:
    """Nobody waits for it any more, so it stops costing anything: the next request is planned at once."""
    # Four times HEAVY (seconds of search) against a quarter-second deadline: long enough for the idle worker
    # to take the request up on a loaded machine, far shorter than the search.
    heavier = {**HEAVY, "beam_width": 4096}
    config = ServiceConfig(max_beam_width=4096, max_search_rows=1 << 20, max_wait_ms=0.0)
    with PlanningService(registry, config) as svc:
        late = svc.submit("tiny", make_agents(), heavier, deadline=time.monotonic() + 0.25)
        with pytest.raises(DeadlineExceeded, match="the plan was stopped"):
            late.result(30)
        assert svc.plan("tiny", make_agents(), FAST).agents  # the worker is free again


def test_closing_the_service_stops_the_plan_in_flight(registry: Registry) -> None:
    svc = PlanningService(registry, WIDE)
    running = svc.submit("tiny", make_agents(), HEAVY)
    _in_flight(svc)
    svc.close()
    with pytest.raises(ServiceClosed, match="the plan was stopped"):
        running.result(30)


def test_a_plan_with_time_left_is_not_stopped(registry: Registry) -> None:
    with PlanningService(registry, WIDE) as svc:
        result = svc.submit("tiny", make_agents(), FAST, deadline=time.monotonic() + 60).result(30)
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
    assert max(r.timings["batch_size"] for r in results) == 2
    assert sum(r.size for r in reports if r.size > 1) + sum(1 for r in reports if r.size == 1) >= 6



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
