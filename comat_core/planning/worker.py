"""One model version's micro-batcher: queues by cost class, the threads that drain them, and what a batch answers.

:class:`VersionWorker` owns, for each cost class (:mod:`comat_core.planning.scheduling`), a bounded queue, a thread
and a :class:`~comat_core.planning.planner.Planner`. A class's thread takes its oldest request, gathers for at
most ``max_wait_ms`` up to ``max_batch`` queued requests of the class with the same planner config (seeds aside)
while their estimated working memory fits ``max_plan_bytes``, and plans them in one call. Between two tokens of
that call (the planner's ``stop`` check) it stops once shutting down or once every request's deadline passed,
and it waits while a cheaper class is planning, within its :class:`~comat_core.planning.scheduling.Share`. Every
answer is checked: a non-finite action, predicted return or message fails its request with
:class:`~comat_wire.errors.NonFinitePlan` naming the model version. After a large call the planner's buffers are
let go and the C heap's free pages handed back.

Without scheduling by cost there is one class: one queue served oldest first, as the service always did.
"""

from __future__ import annotations

import concurrent.futures
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from comat_core.artifact import LoadedModel
from comat_core.errors import DeadlineExceeded, QueueFull, ServiceClosed
from comat_core.planning.planner import AgentPlan, JointPlan, Planner, SearchStopped, next_history
from comat_core.planning.request import CheckedAgents
from comat_core.planning.scheduling import Share, cost_class, release_free_memory
from comat_core.planning.settings import PlannerConfig
from comat_core.registry import ModelVersion
from comat_wire.agents import Message
from comat_wire.errors import NonFinitePlan

if TYPE_CHECKING:
    from comat_core.planning.service import ServiceConfig

log = logging.getLogger(__name__)


@dataclass
class PlanResult:
    """The answer to one request: the version that planned it, one plan per planned agent, and timings."""

    model: str
    version: int
    agents: list[AgentPlan]
    timings: dict[str, float]
    """queue_s, plan_s, total_s (seconds) and batch_size (requests in the planner call)."""
    messages: list[Message] | None = None
    """Decentralized requests: the messages the planned agent sends its neighbours for the next step."""


@dataclass(frozen=True)
class BatchReport:
    """What one planner call did, for metrics observers."""

    model: str
    version: int
    size: int
    plan_s: float
    ok: bool
    cost_class: int = 0
    """The cost class that planned it (0: the cheapest; always 0 without scheduling by cost)."""
    non_finite: int = 0
    """Requests of the call whose answer was non-finite, failed with NonFinitePlan instead."""


@dataclass
class Request:
    """One validated request, queued."""

    agents: CheckedAgents  # validated once, at submit: the planner trusts them
    config: PlannerConfig  # seed cleared: requests with equal configs share a batch
    seed: int
    only: list[int] | None
    deadline: float | None
    submitted: float
    future: concurrent.futures.Future[PlanResult] = field(default_factory=concurrent.futures.Future)
    received: list[Message] | None = None
    """Decentralized: the messages the one planned agent received; None for a joint request."""
    bytes: int = 0
    """The plan's estimated working memory (:func:`~comat_core.planning.planner.plan_bytes`)."""
    flops: float = 0.0
    """The plan's estimated work (:func:`~comat_core.planning.scheduling.plan_flops`): its cost class."""


@dataclass(eq=False)
class _Lane:
    """One cost class of a model version: its queue, and the thread and planner that drain it."""

    rank: int
    """0: the cheapest class."""
    planner: Planner
    share: Share
    """How long its plans may still be held back for cheaper classes."""
    ready: threading.Condition
    """Notified (on the worker's lock) when a request is queued here or the worker closes."""
    queue: deque[Request] = field(default_factory=deque)
    in_flight: int = 0
    holding: int = 0
    """Search threads of its plan now waiting for a cheaper class."""
    thread: threading.Thread | None = None


def non_finite(ref: str, agents: Sequence[AgentPlan], messages: Sequence[Message] | None) -> str | None:
    """Why an answer of model version ``ref`` must be withheld (a non-finite action, predicted return or message),
    or None when every number in it is finite."""
    for a in agents:
        what = ("action" if not np.isfinite(np.asarray(a.action, np.float64)).all()
                else "predicted return" if not math.isfinite(a.predicted_return) else None)
        if what is not None:
            return (f"{ref}: the model answered a non-finite {what} for agent {a.agent} (action "
                    f"{np.asarray(a.action).tolist()}, predicted return {a.predicted_return}); the plan was withheld: "
                    "check the model's weights")
    for m in messages or ():
        if not np.isfinite(np.asarray(m.context, np.float64)).all():
            return (f"{ref}: the model computed a non-finite message from agent {m.sender} to agent {m.receiver}; "
                    "the plan was withheld: check the model's weights")
    return None


class VersionWorker:
    """One model version's queues, one per cost class, and the threads that drain them into planner batches."""

    def __init__(
        self,
        version: ModelVersion,
        loaded: LoadedModel,
        config: ServiceConfig,
        observe: Callable[[BatchReport], None],
        retired: Callable[[VersionWorker], None],
    ) -> None:
        self.version, self.loaded, self.config, self.observe = version, loaded, config, observe
        self.retired = retired
        self.lock = threading.Lock()
        self.resume = threading.Condition(self.lock)
        """Notified when a class's plan ends (a costlier plan held back for it may go on) or the worker closes."""
        self.bounds = tuple(config.cost_classes) if config.schedule_by_cost else ()
        now = time.monotonic()
        self.lanes = [
            _Lane(rank, Planner(loaded, device=config.device, workers=config.search_threads),
                  Share(config.preempt_share, config.preempt_burst_s, now), threading.Condition(self.lock))
            for rank in range(len(self.bounds) + 1)
        ]
        self.closed = False
        self.stopping = False
        """Set by close(): the plans in flight stop at their next token (an idle retirement only sets closed)."""
        self.active = now
        """When a request last came or a batch last ended: idle retirement counts from it."""
        self.batches = 0
        self.planned = 0
        for lane in self.lanes:
            suffix = f"-c{lane.rank}" if len(self.lanes) > 1 else ""
            lane.thread = threading.Thread(target=self._run, args=(lane,), name=f"comat-plan-{version.ref}{suffix}",
                                           daemon=True)
            lane.thread.start()

    @property
    def planner(self) -> Planner:
        """The cheapest class's planner (the only one without scheduling by cost)."""
        return self.lanes[0].planner

    def enqueue(self, request: Request) -> bool:
        """Queue ``request`` in its cost class; False when this worker has retired (the caller makes a new one)."""
        lane = self.lanes[cost_class(request.flops, self.bounds)]
        with self.lock:
            if self.closed:
                return False
            if len(lane.queue) >= self.config.max_queue:
                where = f" in its cost class ({lane.rank})" if len(self.lanes) > 1 else ""
                raise QueueFull(f"{self.version.ref}: {len(lane.queue)} requests queued{where} (max_queue "
                                f"{self.config.max_queue}); retry later")
            lane.queue.append(request)
            self.active = time.monotonic()
            lane.ready.notify()
            return True

    def close(self, reason: str) -> None:
        """Refuse new work, fail what is queued, and stop the plans in flight at their next token."""
        with self.lock:
            self.closed = True
            self.stopping = True
            pending = [req for lane in self.lanes for req in lane.queue]
            for lane in self.lanes:
                lane.queue.clear()
                lane.ready.notify_all()
            self.resume.notify_all()
        for req in pending:
            if req.future.set_running_or_notify_cancel():
                req.future.set_exception(ServiceClosed(reason))

    def join(self, timeout: float) -> None:
        """Wait at most ``timeout`` seconds in all for every class's thread to end."""
        until = time.monotonic() + timeout
        for lane in self.lanes:
            if lane.thread is not None:
                lane.thread.join(max(0.0, until - time.monotonic()))

    def _run(self, lane: _Lane) -> None:
        while (batch := self._next_batch(lane)) is not None:
            if batch:
                self._plan(lane, batch)
        lane.planner.close()
        if self.config.release_memory:
            release_free_memory()
        self.retired(self)

    def _idle(self) -> bool:
        return not any(lane.queue or lane.in_flight for lane in self.lanes)

    def _next_batch(self, lane: _Lane) -> list[Request] | None:
        """Wait for work of ``lane``'s class and gather one batch; None once closed or retired when idle."""
        with self.lock:
            while not lane.queue:
                if self.closed:
                    return None
                left = self.config.idle_worker_s - (time.monotonic() - self.active)
                if left <= 0 and self._idle():
                    self.closed = True  # retire: enqueue() now refuses, the service makes a fresh worker
                    for other in self.lanes:
                        other.ready.notify_all()
                    return None
                lane.ready.wait(left if left > 0 else self.config.idle_worker_s)
            first = lane.queue.popleft()
            batch = [first]
            lane.in_flight = 1  # taken: the worker is not idle while it gathers
            if self.config.batching:
                self._gather(lane, batch, first.config)
            lane.in_flight = len(batch)
        return self._admit(batch)

    def _gather(self, lane: _Lane, batch: list[Request], key: PlannerConfig) -> None:
        """Move ``lane``'s queued requests with planner config ``key`` into ``batch`` for at most max_wait_ms, while
        the batch's estimated working memory stays within max_plan_bytes."""
        until = time.monotonic() + self.config.max_wait_ms / 1000.0
        held = sum(r.bytes for r in batch)
        while True:
            keep: deque[Request] = deque()
            while lane.queue:
                req = lane.queue.popleft()
                if (len(batch) < self.config.max_batch and req.config == key
                        and held + req.bytes <= self.config.max_plan_bytes):
                    batch.append(req)
                    held += req.bytes
                else:
                    keep.append(req)
            lane.queue = keep
            left = until - time.monotonic()
            if len(batch) >= self.config.max_batch or left <= 0 or self.closed:
                return
            lane.ready.wait(left)

    @staticmethod
    def _admit(batch: list[Request]) -> list[Request]:
        """Drop cancelled requests and fail the expired ones; the rest are planned."""
        now = time.monotonic()
        admitted = []
        for req in batch:
            if not req.future.set_running_or_notify_cancel():
                continue
            if req.deadline is not None and now > req.deadline:
                waited = (now - req.submitted) * 1000
                req.future.set_exception(DeadlineExceeded(f"deadline passed after {waited:.1f} ms in the queue"))
                continue
            admitted.append(req)
        return admitted

    def _stopper(self, lane: _Lane, deadlines: Sequence[float | None]) -> Callable[[], bool]:
        """The ``stop`` of ``lane``'s plan, asked before every token: True once shutting down or once every
        deadline passed; while a cheaper class is planning it first holds the plan back (within its share)."""
        latest = None if any(d is None for d in deadlines) else max(d for d in deadlines if d is not None)
        cheaper = self.lanes[: lane.rank]

        def stop() -> bool:
            if self.stopping or (latest is not None and time.monotonic() > latest):
                return True
            if any(other.in_flight for other in cheaper):  # read without the lock: a stale answer costs one token
                return self._hold(lane, cheaper, latest)
            return False

        return stop

    def _hold(self, lane: _Lane, cheaper: Sequence[_Lane], latest: float | None) -> bool:
        """Wait while a cheaper class is planning, as long as ``lane``'s share allows; True: stop the plan."""
        with self.lock:
            lane.share.update(time.monotonic(), held=lane.holding > 0)
            lane.holding += 1
            try:
                while not self.stopping and any(other.in_flight for other in cheaper):
                    now = time.monotonic()
                    credit = lane.share.update(now, held=True)
                    if credit <= 0 or (latest is not None and now > latest):
                        break
                    self.resume.wait(credit if latest is None else min(credit, latest - now))
            finally:
                lane.share.update(time.monotonic(), held=True)
                lane.holding -= 1
        return self.stopping or (latest is not None and time.monotonic() > latest)

    def _call(self, planner: Planner, batch: list[Request], stop: Callable[[], bool],
              ) -> tuple[list[JointPlan], dict[int, list[Message]]]:
        """One planner call for ``batch``: its plans, and the messages each decentralized request sends."""
        only = [r.only for r in batch]
        received = [r.received for r in batch]
        plans = planner.plan(
            [r.agents for r in batch],
            batch[0].config,
            seeds=[r.seed for r in batch],
            only=only if any(o is not None for o in only) else None,
            stop=stop,
            received=received if any(m is not None for m in received) else None,
        )
        # A non-finite action sends nothing (its plan is withheld as NonFinitePlan): its next window is no request.
        senders = [(k, r.only[0], next_history(r.agents[r.only[0]], plans[k].agents[0].action,
                                               self.loaded.config.context_len))
                   for k, r in enumerate(batch) if r.received is not None and r.only
                   and np.isfinite(np.asarray(plans[k].agents[0].action, np.float64)).all()]
        sent = planner.messages([(agent, nxt) for _, agent, nxt in senders], batch[0].config.precision)
        return plans, {k: m for (k, _, _), m in zip(senders, sent, strict=True)}

    def _plan(self, lane: _Lane, batch: list[Request]) -> None:
        start = time.monotonic()
        found: tuple[list[JointPlan], dict[int, list[Message]]] | None = None
        try:
            found = self._call(lane.planner, batch, self._stopper(lane, [r.deadline for r in batch]))
        except SearchStopped:
            spent = (time.monotonic() - start) * 1000
            for req in batch:
                req.future.set_exception(
                    ServiceClosed(f"the planning service is shutting down: the plan was stopped after {spent:.0f} ms")
                    if self.stopping else
                    DeadlineExceeded(f"deadline passed while planning: the plan was stopped after {spent:.0f} ms"))
        except Exception as exc:  # validated requests should never fail; if one does, fail its batch only
            log.exception("planning a batch of %d on %s failed", len(batch), self.version.ref)
            for req in batch:
                req.future.set_exception(exc)
        end = time.monotonic()
        withheld = {} if found is None else {
            k: why for k, plan in enumerate(found[0])
            if (why := non_finite(self.version.ref, plan.agents, found[1].get(k))) is not None}
        with self.lock:
            lane.in_flight = 0
            self.batches += 1
            self.planned += len(batch)
            self.active = end
            self.resume.notify_all()
        self.observe(BatchReport(self.version.name, self.version.version, len(batch), end - start, found is not None,
                                 lane.rank, len(withheld)))
        if found is not None:
            self._deliver(batch, found, withheld, start, end)
        self._release(lane, batch)

    def _deliver(self, batch: list[Request], found: tuple[list[JointPlan], dict[int, list[Message]]],
                 withheld: dict[int, str], start: float, end: float) -> None:
        plans, outgoing = found
        if withheld:
            log.error("withheld %d non-finite answers of %s", len(withheld), self.version.ref,
                      extra={"model": self.version.ref})
        for k, (req, plan) in enumerate(zip(batch, plans, strict=True)):
            timings = {
                "queue_s": start - req.submitted,
                "plan_s": end - start,
                "total_s": time.monotonic() - req.submitted,
                "batch_size": float(len(batch)),
            }
            if k in withheld:
                req.future.set_exception(NonFinitePlan(withheld[k]))
            elif req.deadline is not None and end > req.deadline:
                req.future.set_exception(
                    DeadlineExceeded(f"deadline passed while planning ({timings['total_s'] * 1000:.1f} ms in all)")
                )
            else:
                req.future.set_result(PlanResult(self.version.name, self.version.version, plan.agents, timings,
                                                 outgoing.get(k)))

    def _release(self, lane: _Lane, batch: list[Request]) -> None:
        """After a planner call estimated above ``retain_bytes``, or one that grew the planner's buffers past it:
        let the buffers go and hand the C heap's free pages back, so a burst of large plans leaves no high-water
        mark behind."""
        if not self.config.release_memory:
            return
        released = lane.planner.release_workspaces(self.config.retain_bytes)
        if released or sum(r.bytes for r in batch) > self.config.retain_bytes:
            release_free_memory()

    def stats(self) -> dict[str, Any]:
        """Queued and in-flight requests, in all and per cost class (with whether its plan is held back for a
        cheaper one now), and the counters of planner calls."""
        with self.lock:
            return {
                "queue_depth": sum(len(lane.queue) for lane in self.lanes),
                "in_flight": sum(lane.in_flight for lane in self.lanes),
                "batches": self.batches,
                "planned": self.planned,
                "classes": [{"queue_depth": len(lane.queue), "in_flight": lane.in_flight, "held": lane.holding > 0}
                            for lane in self.lanes],
            }
