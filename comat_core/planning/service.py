"""The planning service both transports share: resolve a model, validate a request, batch it, plan it.

:class:`PlanningService` resolves a model reference through the registry on every request (so a moved alias
serves its new version from the next request on, while requests already queued finish on the old one),
validates the request synchronously (a bad request never reaches a batch), estimates its cost, and hands it to
the micro-batcher of its model version (:class:`~comat_core.planning.worker.VersionWorker`): per cost class, a
bounded queue and one worker thread owning one :class:`~comat_core.planning.planner.Planner`. The worker gathers
up to ``max_batch`` queued requests of the class with the same planner config (seeds aside: every request keeps
its own) for at most ``max_wait_ms`` and plans them in one call, so throughput grows with concurrency; a costlier
class's plan pauses between tokens while a cheaper class plans (:mod:`comat_core.planning.scheduling`), so a
cheap plan never waits behind a queue of expensive ones. A full queue is refused
(:class:`~comat_core.errors.QueueFull`) instead of letting latency grow without bound; a request still queued past
its deadline fails with :class:`~comat_core.errors.DeadlineExceeded` without being planned; an answer with a
non-finite number fails with :class:`~comat_wire.errors.NonFinitePlan`.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import math
import random
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import KW_ONLY, dataclass
from functools import partial
from typing import Any

import numpy as np

from comat_core import tracing
from comat_core.artifact import LoadedModel
from comat_core.episode import AgentState
from comat_core.errors import DeadlineExceeded, InvalidRequest, ServiceClosed
from comat_core.planning.planner import plan_bytes
from comat_core.planning.request import validate_agents
from comat_core.planning.scheduling import plan_flops
from comat_core.planning.settings import SETTING, PlannerConfig, SettingError, ValueSpec, unknown_settings
from comat_core.planning.worker import BatchReport, PlanResult, Request, VersionWorker
from comat_core.registry import ModelVersion, Registry
from comat_wire.agents import Message, message_shape
from comat_wire.calls import called_with

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ServiceConfig:
    """Deployment knobs of the planning service (the model's own hyperparameters travel with its weights)."""

    max_batch: int = 16
    """Most requests planned in one planner call."""
    max_wait_ms: float = 2.0
    """How long a worker waits for more requests to fill a batch, milliseconds."""
    max_queue: int = 256
    """Queued requests per model version and cost class before new ones are refused with QueueFull."""
    batching: bool = True
    """False: every request is planned on its own."""
    device: str = "cpu"
    max_agents: int = 64
    """Requests with more agents are refused (InvalidRequest, field ``agents``)."""
    max_beam_width: int = 256
    """Largest ``planner.beam_width`` a request may ask for (memory grows with it)."""
    max_n_expand: int = 16
    """Largest ``planner.n_expand`` a request may ask for."""
    max_search_rows: int = 16384
    """Largest ``beam_width * n_expand * planned agents`` of one request: the rows its search carries, which
    bound its memory and its time per token."""
    max_plan_bytes: int = 2 << 30
    """Largest estimated working memory of one planner call (:func:`~comat_core.planning.planner.plan_bytes`): a request
    estimated above it is refused, and a batch takes queued requests only while their sum stays within it."""
    allow_naive: bool = True
    """Whether ``planner.mode`` 'naive' (the full-recomputation reference) is accepted; ``comat-serve`` turns it
    off unless ``--allow-naive``."""
    idle_worker_s: float = 300.0
    """A version's worker with nothing to do for this long is retired (it restarts on the next request)."""
    search_threads: int = 1
    """Threads that search the agents of one planner call in parallel (``Planner(workers=...)``); plans do not
    depend on it."""
    schedule_by_cost: bool = True
    """Sort requests into the cost classes of ``cost_classes``, each with its own queue, thread and planner, a
    class's plan pausing between two tokens while a cheaper class plans; False: one queue per model version,
    served oldest first."""
    cost_classes: tuple[float, ...] = (1e9, 16e9)
    """Ascending boundaries of the cost classes, in estimated floating-point operations
    (:func:`~comat_core.planning.scheduling.plan_flops`): a request estimated at most the first is of the
    cheapest class, one above the last of the costliest. For the bundled model: greedy and beam 16 plans (0.06
    and 0.3 to 0.5 GFLOP), the default beam 64 plan (2 GFLOP), beam 256 x 16 (40 GFLOP)."""
    preempt_share: float = 0.5
    """Most of the time a class's plan is held back for cheaper classes, over a long stretch."""
    preempt_burst_s: float = 2.0
    """Longest a burst of cheaper work holds a class's plan back in one go."""
    release_memory: bool = True
    """After a planner call estimated above ``retain_bytes`` (or one that grew its planner's reusable buffers past
    it): let the buffers go and hand the C heap's free pages back to the operating system."""
    retain_bytes: int = 64 << 20
    """Reusable search buffers a planner keeps between plans."""

    def __post_init__(self) -> None:
        for name in ("max_batch", "max_queue", "max_agents", "max_beam_width", "max_n_expand", "max_search_rows",
                     "max_plan_bytes", "search_threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.max_wait_ms >= 0:
            raise ValueError(f"max_wait_ms must be >= 0, got {self.max_wait_ms}")
        if not self.idle_worker_s > 0:
            raise ValueError(f"idle_worker_s must be > 0, got {self.idle_worker_s}")
        bounds = list(self.cost_classes)
        if not all(b > 0 and math.isfinite(b) for b in bounds) or bounds != sorted(set(bounds)):
            raise ValueError(f"cost_classes must be finite, positive and ascending, got {self.cost_classes}")
        if not 0.0 <= self.preempt_share < 1.0:
            raise ValueError(f"preempt_share must be in [0, 1), got {self.preempt_share}")
        if not self.preempt_burst_s >= 0:
            raise ValueError(f"preempt_burst_s must be >= 0, got {self.preempt_burst_s}")
        if self.retain_bytes < 0:
            raise ValueError(f"retain_bytes must be >= 0, got {self.retain_bytes}")


@dataclass(frozen=True)
class PlanCall:
    """One plan request as a caller makes it, before any check: the arguments of :meth:`PlanningService.submit`,
    :meth:`~PlanningService.plan` and :meth:`~PlanningService.plan_async`."""

    model: str
    """``name``, ``name:version`` or ``name@alias``."""
    agents: list[AgentState]
    """Every agent of the model, in order."""
    planner: Mapping[str, Any] | None = None
    """Planner overrides (PlannerConfig field names)."""
    _: KW_ONLY
    deadline: float | None = None
    """An absolute ``time.monotonic()``: a request still queued past it fails with DeadlineExceeded."""
    only: Sequence[int] | None = None
    """The agents planned (default all)."""
    received: Sequence[Message] | None = None
    """Makes the request decentralized: ``only`` names the one agent planned, ``agents[only[0]]`` is its state (the
    other entries are never read) and these are the messages its neighbours sent it; the result carries the
    messages it sends them for the next step."""


def planner_config(
    overrides: Mapping[str, Any] | None, loaded: LoadedModel, config: ServiceConfig = ServiceConfig()
) -> PlannerConfig:
    """The :class:`PlannerConfig` a request's overrides ask for, checked against the model and the service, with
    the model's horizon and discount where none is given.

    Unknown keys and bad values raise :class:`InvalidRequest` with field ``planner.<key>``; each value is checked
    by its row of the settings table (:mod:`comat_core.planning.settings`) when the config is made.
    """
    kwargs = dict(overrides or {})
    unknown = unknown_settings(kwargs)
    if unknown:
        raise InvalidRequest(f"planner.{unknown[0]}: unknown planner setting (known: {', '.join(sorted(SETTING))})",
                             f"planner.{unknown[0]}")
    try:
        cfg = PlannerConfig(**kwargs)
    except SettingError as exc:
        raise InvalidRequest(f"planner.{exc}", f"planner.{exc.setting}") from exc
    model_horizon = loaded.config.horizon
    if cfg.horizon is not None and cfg.horizon > model_horizon:
        raise InvalidRequest(f"planner.horizon: at most the model's horizon {model_horizon}, got {cfg.horizon}",
                             "planner.horizon")
    for key, limit in (("beam_width", config.max_beam_width), ("n_expand", config.max_n_expand)):
        if getattr(cfg, key) > limit and key in kwargs:
            raise InvalidRequest(f"planner.{key}: at most {limit} on this server, got {kwargs[key]}", f"planner.{key}")
    if cfg.mode == "naive" and not config.allow_naive:
        raise InvalidRequest("planner.mode: 'naive' (the full-recomputation reference) is off on this server "
                             "(comat-serve --allow-naive turns it on)", "planner.mode")
    return cfg.for_model(loaded.config, ValueSpec.of(loaded.manifest))


def check_search_size(cfg: PlannerConfig, loaded: LoadedModel, n_agents: int, n_planned: int,
                      config: ServiceConfig) -> int:
    """Refuse a request whose search would carry more than ``config.max_search_rows`` rows, or whose working
    memory is estimated above ``config.max_plan_bytes``; returns that estimate, bytes."""
    rows = (1 if cfg.mode == "greedy" else cfg.beam_width * cfg.n_expand) * n_planned
    if rows > config.max_search_rows:
        raise InvalidRequest(
            f"planner.beam_width: beam_width x n_expand x planned agents = {rows} rows, at most "
            f"{config.max_search_rows} on this server", "planner.beam_width")
    need = plan_bytes(loaded.config, cfg, n_agents, n_planned)
    if need > config.max_plan_bytes:
        field = "planner.mode" if cfg.mode == "naive" else "planner.beam_width"
        raise InvalidRequest(
            f"{field}: this plan needs about {need / 2**20:.0f} MiB of working memory (beam_width x n_expand x "
            f"planned agents, horizon, the model's size), at most {config.max_plan_bytes / 2**20:.0f} MiB on this "
            "server", field)
    return need


MAX_MESSAGE_VALUE = 1e6
"""Largest magnitude of a received message's context value. A model's messages are activations of order one
(the bundled model's stay below 2); from about 1e19 on, a finite float32 value overflows the receiver's layer norm
and the plan comes out NaN."""


def check_messages(received: Sequence[Message], picked: list[int] | None, loaded: LoadedModel,
                   history_steps: int) -> list[Message]:
    """A decentralized request's messages: for its one planned agent, from its neighbours, in the model's shape,
    finite and within :data:`MAX_MESSAGE_VALUE`, one from every neighbour once the agent has history
    (InvalidRequest naming ``messages[k]`` or ``messages`` otherwise). Only an episode's first step, with no
    history yet, goes without."""
    cfg = loaded.config
    if picked is None or len(picked) != 1:
        raise InvalidRequest("agent: a decentralized request plans exactly one agent", "agent")
    receiver = picked[0]
    shape = message_shape(cfg.to_dict())
    out = []
    for k, m in enumerate(received):
        field = f"messages[{k}]"
        if shape is None:
            raise InvalidRequest(f"{field}: this model (context 'none') exchanges no messages", field)
        tc = shape[0]
        if int(m.receiver) != receiver or int(m.sender) not in cfg.neighbours[receiver]:
            raise InvalidRequest(f"{field}: agent {receiver} receives from its neighbours "
                                 f"{list(cfg.neighbours[receiver])}, not from agent {m.sender}", f"{field}.sender")
        context = np.asarray(m.context, np.float32)
        valid = np.asarray(m.valid, bool)
        if context.shape != shape or valid.shape != (tc,):
            raise InvalidRequest(f"{field}: a message is {tc} x {shape[1]} context values with {tc} valid flags, "
                                 f"got {list(context.shape)} and {list(valid.shape)}", field)
        if not np.isfinite(context).all():
            raise InvalidRequest(f"{field}.context: values must be finite", f"{field}.context")
        if np.abs(context).max() > MAX_MESSAGE_VALUE:
            raise InvalidRequest(f"{field}.context: values must lie within |x| <= {MAX_MESSAGE_VALUE:g} (a "
                                 "model's messages are of order one)", f"{field}.context")
        out.append(Message(int(m.sender), receiver, context, valid))
    if len({m.sender for m in out}) != len(out):
        raise InvalidRequest("messages: at most one message per neighbour", "messages")
    missing = sorted(set(cfg.neighbours[receiver]) - {m.sender for m in out})
    if history_steps and shape is not None and missing:
        raise InvalidRequest(f"messages: agent {receiver} has {history_steps} history steps, so the model reads "
                             f"its neighbours' messages, and none came from {missing} (only an episode's first "
                             "step, with no history yet, goes without)", "messages")
    return out


def _check_only(only: Sequence[int] | None, n_agents: int) -> list[int] | None:
    if only is None:
        return None
    picked = list(only)
    if not picked:
        raise InvalidRequest("plan_agents: name at least one agent (or leave it out to plan all)", "plan_agents")
    for i in picked:
        if isinstance(i, bool) or not isinstance(i, int) or not 0 <= i < n_agents:
            raise InvalidRequest(
                f"plan_agents: agent indices are integers in [0, {n_agents}), got {i!r}", "plan_agents"
            )
    if len(set(picked)) != len(picked):
        raise InvalidRequest(f"plan_agents: each agent at most once, got {picked}", "plan_agents")
    return sorted(picked)


def _is_empty(values: Any) -> bool:
    """Whether an array, or nested lists (perhaps ragged), hold no value."""
    if isinstance(values, list | tuple):
        return all(_is_empty(v) for v in values)
    return bool(np.size(values) == 0)


def _shape_empty_histories(agents: Sequence[AgentState], loaded: LoadedModel) -> list[AgentState]:
    """Give empty histories their model's shapes: JSON and protobuf cannot tell ``[]`` from ``[[]]``."""
    cfg = loaded.config
    out = []
    for st in agents:
        if _is_empty(st.history_observations) and _is_empty(st.history_actions):
            acts = np.zeros((0,), np.int64) if loaded.env_spec.discrete else np.zeros((0, cfg.act_dim), np.float32)
            st = AgentState(
                st.observation,
                np.zeros((0, loaded.obs_dim), np.float32),
                acts,
                np.zeros((0,), np.float32) if _is_empty(st.history_rewards) else st.history_rewards,
                st.legal,
            )
        out.append(st)
    return out


def _trace_batch(parent: Any, rid: str | None, ref: str, submitted: float,
                 future: concurrent.futures.Future[PlanResult]) -> None:
    """Record a planned request's wait for its batch (``comat.queue``) and the planner call that served it
    (``comat.search``) as spans under the request's own, from the worker's timings."""
    if future.cancelled() or future.exception() is not None:
        return
    timings = future.result().timings
    searched = submitted + timings["queue_s"]
    tracing.record("comat.queue", submitted, searched, parent=parent, rid=rid, version=ref)
    tracing.record("comat.search", searched, searched + timings["plan_s"], parent=parent, rid=rid, version=ref,
                   batch_size=int(timings["batch_size"]))


class PlanningService:
    """Plans requests for any model of ``registry``, batching concurrent requests per model version.

    Thread-safe: submit from any thread or event loop. Each model version gets one worker thread per cost class,
    each with its own planner; workers idle for ``config.idle_worker_s`` are retired.
    """

    def __init__(self, registry: Registry, config: ServiceConfig = ServiceConfig()) -> None:
        self.registry = registry
        self.config = config
        self.observers: list[Callable[[BatchReport], None]] = []
        """Called from the worker threads after every planner call (keep them cheap)."""
        self._workers: dict[tuple[str, int], VersionWorker] = {}
        self._lock = threading.Lock()
        self._closed = False

    def resolve(self, ref: str) -> ModelVersion:
        """The version ``ref`` names now (``name``, ``name:3`` or ``name@alias``); ModelNotFound if none."""
        with tracing.span("comat.registry.resolve", model=ref) as opened:
            version = self.registry.resolve(ref)
            tracing.annotate(opened, version=version.ref)
        return version

    def loaded(self, ref: str) -> tuple[ModelVersion, LoadedModel]:
        """The version ``ref`` names and its loaded model (cached by content)."""
        version = self.resolve(ref)
        return version, self._worker(version).loaded

    @called_with(PlanCall)
    def submit(self, call: PlanCall) -> concurrent.futures.Future[PlanResult]:
        """Validate and queue one request (the arguments of :class:`PlanCall`); the future holds its
        :class:`PlanResult`.

        Raises synchronously: ModelNotFound (unknown ``model``), InvalidRequest (bad agents, planner overrides
        ``planner.<key>`` or ``only`` indices ``plan_agents``), QueueFull.
        """
        return self._queue(call)

    @called_with(PlanCall)
    def plan(self, call: PlanCall) -> PlanResult:
        """:meth:`submit` and wait for the result (at most until ``deadline``)."""
        with tracing.span("comat.plan", model=call.model):
            future = self._queue(call)
            timeout = None if call.deadline is None else max(0.0, call.deadline - time.monotonic())
            try:
                return future.result(timeout)
            except concurrent.futures.TimeoutError:
                future.cancel()
                raise DeadlineExceeded("deadline passed before the plan was ready") from None

    @called_with(PlanCall)
    async def plan_async(self, call: PlanCall) -> PlanResult:
        """:meth:`submit` and await the result without blocking the event loop (at most until ``deadline``).

        The submission itself (the registry lookup, a first load of the model, validation) runs in the loop's
        default executor, a bounded thread pool, so a slow disk never stalls the other requests.
        """
        with tracing.span("comat.plan", model=call.model):
            future = await asyncio.to_thread(self._queue, call)
            return await self._result(future, call.deadline)

    def _queue(self, call: PlanCall) -> concurrent.futures.Future[PlanResult]:
        submitted = time.monotonic()
        if self._closed:
            raise ServiceClosed("the planning service is shutting down")
        agents = call.agents
        if len(agents) > self.config.max_agents:
            raise InvalidRequest(
                f"agents: at most {self.config.max_agents} agents per request on this server, got {len(agents)}",
                "agents",
            )
        version = self.resolve(call.model)
        worker = self._worker(version)
        loaded = worker.loaded
        checked = validate_agents(loaded, _shape_empty_histories(agents, loaded))
        cfg = planner_config(call.planner, loaded, self.config)
        picked = _check_only(call.only, loaded.config.n_agents)
        n_planned = len(picked) if picked is not None else len(checked)
        need = check_search_size(cfg, loaded, len(checked), n_planned, self.config)
        seed = cfg.seed if cfg.seed is not None else random.getrandbits(62)
        request = Request(
            agents=checked,
            config=cfg.replace(seed=None),
            seed=seed,
            only=picked,
            deadline=call.deadline,
            submitted=submitted,
            received=None if call.received is None else check_messages(
                call.received, picked, loaded, checked[picked[0]].history_observations.shape[0] if picked else 0),
            bytes=need,
            flops=plan_flops(loaded.config, cfg, len(checked), n_planned),
        )
        if tracing.enabled():  # the queue wait and the planner call, timed by the worker, as spans of this request
            request.future.add_done_callback(partial(_trace_batch, tracing.current(), tracing.request_id.get(),
                                                     version.ref, submitted))
        while not worker.enqueue(request):  # it retired between lookup and enqueue
            worker = self._worker(version, retired=worker)
        return request.future

    def submit_agent(self, model: str, agent: int, state: AgentState, received: Sequence[Message],
                     planner: Mapping[str, Any] | None = None, *, deadline: float | None = None,
                     ) -> concurrent.futures.Future[PlanResult]:
        """Decentralized: queue agent ``agent``'s plan from its own ``state`` and the messages its neighbours sent
        it (InvalidRequest ``agent`` for an index the model does not have). ``model`` is resolved once."""
        version, loaded = self.loaded(model)
        n_agents = loaded.config.n_agents
        if isinstance(agent, bool) or not 0 <= agent < n_agents:
            raise InvalidRequest(f"agent: an index in [0, {n_agents}), got {agent}", "agent")
        try:
            return self.submit(version.ref, [state] * n_agents, planner, deadline=deadline, only=[agent],
                               received=received)
        except InvalidRequest as exc:  # the one state stands in every agent's slot: name it as the caller does
            field = exc.field or ""
            if not field.startswith("agents[0]"):
                raise
            raise InvalidRequest("state" + str(exc).removeprefix("agents[0]"),
                                 "state" + field.removeprefix("agents[0]")) from None

    async def plan_agent_async(self, model: str, agent: int, state: AgentState, received: Sequence[Message],
                               planner: Mapping[str, Any] | None = None, *, deadline: float | None = None,
                               ) -> PlanResult:
        """:meth:`submit_agent` and await the result, as :meth:`plan_async` does."""
        with tracing.span("comat.plan_agent", model=model, agent=agent):
            future = await asyncio.to_thread(self.submit_agent, model, agent, state, received, planner,
                                             deadline=deadline)
            return await self._result(future, deadline)

    @staticmethod
    async def _result(future: concurrent.futures.Future[PlanResult], deadline: float | None) -> PlanResult:
        waiter = asyncio.wrap_future(future)
        if deadline is None:
            return await waiter
        try:
            return await asyncio.wait_for(waiter, max(0.0, deadline - time.monotonic()))
        except TimeoutError:  # wait_for cancelled the future: if it was still queued it will not be planned
            raise DeadlineExceeded("deadline passed before the plan was ready") from None

    def _worker(self, version: ModelVersion, retired: VersionWorker | None = None) -> VersionWorker:
        key = (version.name, version.version)
        with self._lock:
            if self._closed:
                raise ServiceClosed("the planning service is shutting down")
            worker = self._workers.get(key)
            if worker is None or worker is retired or worker.closed:
                with tracing.span("comat.registry.load", version=version.ref, device=self.config.device):
                    loaded = self.registry.load(version.ref, device=self.config.device)
                worker = VersionWorker(version, loaded, self.config, self._observe, self._forget)
                self._workers[key] = worker
            return worker

    def _forget(self, worker: VersionWorker) -> None:
        """Drop a retired worker (its planner and model) unless a fresh one already took its place."""
        with self._lock:
            key = (worker.version.name, worker.version.version)
            if self._workers.get(key) is worker:
                del self._workers[key]

    def _observe(self, report: BatchReport) -> None:
        for fn in list(self.observers):
            try:
                fn(report)
            except Exception:  # a broken observer must not stop planning
                log.exception("batch observer failed")

    def stats(self) -> dict[str, Any]:
        """Queue depth (queued, not yet planned) and counters per loaded model version, and in total."""
        with self._lock:
            workers = {f"{n}:{v}": w for (n, v), w in self._workers.items() if not w.closed}
        per = {ref: w.stats() for ref, w in workers.items()}
        return {
            "queue_depth": sum(s["queue_depth"] for s in per.values()),
            "in_flight": sum(s["in_flight"] for s in per.values()),
            "models": per,
        }

    def close(self, timeout: float = 10.0) -> None:
        """Stop taking requests, fail the queued ones (ServiceClosed), let running batches finish."""
        with self._lock:
            self._closed = True
            workers = list(self._workers.values())
            self._workers.clear()
        for w in workers:
            w.close("the planning service is shutting down")
        until = time.monotonic() + timeout
        for w in workers:
            w.join(max(0.0, until - time.monotonic()))

    def __enter__(self) -> PlanningService:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
