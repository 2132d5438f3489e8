"""Scheduling by cost: a cheap plan is never stuck behind costly ones, and a costly one is never starved.

The cost model ranks plans by their work; each cost class of a model version has its own queue, thread and
planner; a costlier class's plan waits between two tokens while a cheaper class plans, within its share. The
orderings are forced, never timed: a gate parks a planner's search at its next token (the planner asks its
``stop`` before every token) until the test releases it. Every plan stays bit for bit what the planner alone
gives it, whichever class planned it and whatever ran beside it.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future
from typing import Any

import numpy as np
import pytest
from helpers import planner_model
from servers import make_agents

from comat_core.errors import QueueFull, ServiceClosed
from comat_core.planning.planner import Planner, PlannerConfig
from comat_core.planning.scheduling import Share, cost_class, plan_flops
from comat_core.planning.service import PlanningService, PlanResult, ServiceConfig
from comat_core.planning.settings import ValueSpec
from comat_core.registry import Registry
from service.main import load_settings

FAST = {"beam_width": 4, "horizon": 1}  # about 0.002 GFLOP on the tiny model: the cheap class
WIDE = {"beam_width": 64, "n_expand": 4, "horizon": 1}  # about 0.05 GFLOP: the costly class
CLASSES = ServiceConfig(cost_classes=(0.01e9,), max_wait_ms=0.0, preempt_burst_s=60.0)


class Gate:
    """Parks every search of ``planner`` at its next token until :attr:`release` is set (then the service's own
    ``stop`` decides, as always)."""

    def __init__(self, planner: Planner) -> None:
        self.entered = threading.Event()
        self.release = threading.Event()
        real = planner.plan

        def plan(*args: Any, stop: Callable[[], bool] | None = None, **kwargs: Any) -> Any:
            def gated() -> bool:
                self.entered.set()
                assert self.release.wait(30), "the test never released the gate"
                return stop is not None and stop()

            return real(*args, stop=gated, **kwargs)

        planner.plan = plan  # type: ignore[method-assign]


class Counter:
    """Counts the tokens of ``planner``'s searches that the service's ``stop`` let through."""

    def __init__(self, planner: Planner) -> None:
        self.tokens = 0
        real = planner.plan

        def plan(*args: Any, stop: Callable[[], bool] | None = None, **kwargs: Any) -> Any:
            def counted() -> bool:
                stopped = stop is not None and stop()
                self.tokens += not stopped
                return stopped

            return real(*args, stop=counted, **kwargs)

        planner.plan = plan  # type: ignore[method-assign]


@pytest.fixture
def service(registry: Registry) -> Iterator[PlanningService]:
    svc = PlanningService(registry, CLASSES)
    svc.loaded("tiny")  # its worker exists: the tests reach its classes' planners
    yield svc
    svc.close()


def planner_of(service: PlanningService, rank: int) -> Planner:
    """The planner of cost class ``rank`` of tiny:1."""
    return service._workers[("tiny", 1)].lanes[rank].planner


def wait_for(condition: Callable[[], bool], what: str) -> None:
    until = time.monotonic() + 30
    while not condition():
        assert time.monotonic() < until, f"never saw {what}"
        time.sleep(0.002)


def same_plan(got: PlanResult, registry: Registry, agents: Any, planner: dict[str, Any]) -> None:
    want = Planner(registry.load("tiny:1")).plan([agents], PlannerConfig(**planner))[0]
    for a, b in zip(got.agents, want.agents, strict=True):
        np.testing.assert_array_equal(a.action, b.action)
        assert a.predicted_return == b.predicted_return


def test_plan_flops_ranks_plans_by_their_work() -> None:
    model = planner_model().config

    def flops(n_planned: int = 2, **planner: Any) -> float:
        return plan_flops(model, PlannerConfig(**planner).for_model(model, ValueSpec()), 2, n_planned)

    assert flops(mode="greedy") < flops(beam_width=4) < flops(beam_width=64) < flops(beam_width=256, n_expand=16)
    assert flops(beam_width=16, horizon=1) < flops(beam_width=16, horizon=2)
    assert flops(beam_width=16, n_expand=2) < flops(beam_width=16, n_expand=4)
    assert flops(n_planned=1, beam_width=16) < flops(n_planned=2, beam_width=16)
    assert flops(beam_width=16, mode="beam") * 10 < flops(beam_width=16, mode="naive")
    assert [cost_class(x, (1.0, 2.0)) for x in (0.5, 1.0, 1.5, 2.0, 3.0)] == [0, 0, 1, 1, 2]
    assert cost_class(5.0, ()) == 0  # one class when not scheduling by cost


def test_the_share_bucket_lets_a_burst_through_and_then_a_share() -> None:
    share = Share(0.5, 2.0, now=0.0)
    assert share.update(1.0, held=True) == 1.0
    assert share.update(3.0, held=True) == 0.0  # the burst is spent
    assert share.update(4.0, held=False) == 1.0  # a second of running earns a second of holding back
    assert share.update(100.0, held=False) == 2.0  # never more than the burst
    assert Share(0.75, 1.0, now=0.0).rate == 3.0
    assert Share(0.0, 0.0, now=0.0).update(5.0, held=False) == 0.0
    with pytest.raises(ValueError, match="share"):
        Share(1.0, 1.0, now=0.0)


def test_a_cheap_plan_is_answered_while_a_costly_one_is_in_flight(service: PlanningService,
                                                                  registry: Registry) -> None:
    gate = Gate(planner_of(service, 1))
    wide = service.submit("tiny", make_agents(seed=1), {**WIDE, "seed": 1})
    assert gate.entered.wait(30)  # the costly plan is in flight, parked at a token
    agents = make_agents(seed=2)
    cheap = service.submit("tiny", agents, {**FAST, "seed": 2}).result(30)
    assert not wide.done()
    same_plan(cheap, registry, agents, {**FAST, "seed": 2})
    assert [c["in_flight"] for c in service.stats()["models"]["tiny:1"]["classes"]] == [0, 1]
    gate.release.set()
    same_plan(wide.result(30), registry, make_agents(seed=1), {**WIDE, "seed": 1})


def test_without_scheduling_by_cost_the_cheap_plan_waits_behind(registry: Registry) -> None:
    with PlanningService(registry, ServiceConfig(schedule_by_cost=False, max_wait_ms=0.0)) as svc:
        svc.loaded("tiny")
        assert len(svc._workers[("tiny", 1)].lanes) == 1
        gate = Gate(planner_of(svc, 0))
        wide = svc.submit("tiny", make_agents(seed=1), WIDE)
        assert gate.entered.wait(30)
        cheap = svc.submit("tiny", make_agents(seed=2), FAST)
        stats = svc.stats()
        assert (stats["queue_depth"], stats["in_flight"]) == (1, 1)  # queued behind the costly plan
        gate.release.set()
        assert cheap.result(30).agents and wide.result(30).agents


def test_a_costly_plan_is_held_between_tokens_while_a_cheaper_one_plans(service: PlanningService,
                                                                        registry: Registry) -> None:
    gate = Gate(planner_of(service, 0))
    counter = Counter(planner_of(service, 1))
    cheap = service.submit("tiny", make_agents(seed=2), FAST)
    assert gate.entered.wait(30)  # the cheap plan is in flight
    agents = make_agents(seed=1)
    wide = service.submit("tiny", agents, {**WIDE, "seed": 1})
    wait_for(lambda: service.stats()["models"]["tiny:1"]["classes"][1]["held"], "the costly plan held back")
    assert counter.tokens == 0 and not wide.done()  # held at its first token
    gate.release.set()
    assert cheap.result(30).agents
    same_plan(wide.result(30), registry, agents, {**WIDE, "seed": 1})  # the pause changed nothing
    assert counter.tokens > 0


@pytest.mark.parametrize("share, burst_s", [(0.0, 0.0), (0.5, 0.05)], ids=["no-share", "burst-spent"])
def test_a_held_plan_goes_on_once_its_share_is_spent(registry: Registry, share: float, burst_s: float) -> None:
    config = ServiceConfig(cost_classes=(0.01e9,), max_wait_ms=0.0, preempt_share=share, preempt_burst_s=burst_s)
    with PlanningService(registry, config) as svc:
        svc.loaded("tiny")
        gate = Gate(planner_of(svc, 0))
        cheap = svc.submit("tiny", make_agents(seed=2), FAST)
        assert gate.entered.wait(30)
        assert svc.submit("tiny", make_agents(seed=1), WIDE).result(30).agents  # while the cheap one is parked
        assert not cheap.done()
        gate.release.set()
        assert cheap.result(30).agents


def test_closing_the_service_stops_a_held_plan(service: PlanningService) -> None:
    gate = Gate(planner_of(service, 0))
    cheap = service.submit("tiny", make_agents(seed=2), FAST)
    assert gate.entered.wait(30)
    wide = service.submit("tiny", make_agents(seed=1), WIDE)
    wait_for(lambda: service.stats()["models"]["tiny:1"]["classes"][1]["held"], "the costly plan held back")
    closer = threading.Thread(target=service.close)
    closer.start()
    with pytest.raises(ServiceClosed, match="the plan was stopped"):
        wide.result(30)
    gate.release.set()
    closer.join(30)
    with pytest.raises(ServiceClosed):
        cheap.result(30)


def test_plans_do_not_depend_on_their_class_or_what_runs_beside(registry: Registry) -> None:
    requests = [(make_agents(seed=s), {**(WIDE if s % 3 == 0 else FAST), "seed": s}) for s in range(9)]
    requests.append((make_agents(seed=9), {"mode": "greedy"}))
    answers: dict[bool, list[PlanResult]] = {}
    for by_cost in (True, False):
        config = ServiceConfig(cost_classes=(0.01e9,), schedule_by_cost=by_cost, max_wait_ms=5.0)
        with PlanningService(registry, config) as svc:
            futures: list[Future[PlanResult]] = [svc.submit("tiny", a, p) for a, p in requests]
            answers[by_cost] = [f.result(60) for f in futures]
    for (agents, planner), on, off in zip(requests, answers[True], answers[False], strict=True):
        same_plan(on, registry, agents, planner)
        same_plan(off, registry, agents, planner)


def test_each_cost_class_has_its_own_queue_bound(registry: Registry) -> None:
    config = ServiceConfig(cost_classes=(0.01e9,), max_wait_ms=0.0, max_queue=1)
    with PlanningService(registry, config) as svc:
        svc.loaded("tiny")
        gate = Gate(planner_of(svc, 1))
        running = svc.submit("tiny", make_agents(), WIDE)
        assert gate.entered.wait(30)
        queued = svc.submit("tiny", make_agents(), WIDE)
        with pytest.raises(QueueFull, match=r"in its cost class \(1\)"):
            svc.submit("tiny", make_agents(), WIDE)
        assert svc.submit("tiny", make_agents(), FAST).result(30).agents  # the cheap class has room
        gate.release.set()
        assert running.result(30).agents and queued.result(30).agents


def test_the_flags_reach_the_service() -> None:
    config = load_settings(["--no-schedule-by-cost", "--cost-classes-gflop", "0.5", "4", "--preempt-share",
                            "0.25", "--no-release-memory", "--retain-mib", "8"]).service_config()
    assert (config.schedule_by_cost, config.cost_classes, config.preempt_share) == (False, (0.5e9, 4e9), 0.25)
    assert (config.release_memory, config.retain_bytes) == (False, 8 << 20)
    assert load_settings([]).service_config().cost_classes == ServiceConfig().cost_classes
    with pytest.raises(SystemExit):
        load_settings(["--cost-classes-gflop", "4", "1"])
    with pytest.raises(ValueError, match="cost_classes"):
        ServiceConfig(cost_classes=(2.0, 1.0))
