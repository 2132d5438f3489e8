"""How ``comat-eval`` reaches a planner: in-process, over REST, or over gRPC (unary, or one stream per agent).

Every transport answers one question, "the actions of these agents at step t of this episode", so the episode
loop in :mod:`comat_eval.evaluate` is the same for all of them. The seeded protocol lives here too: an episode is
opened with a session seed ``s`` and step ``t`` is planned with seed ``step_seed(s, t)``. Joint transports
(local, REST, gRPC unary) put that seed in each request; the gRPC streams send ``s`` once when they open and the
server derives the same per-step seeds, so every transport plans the same actions for the same seeds.
"""

from __future__ import annotations

import os
import queue
import threading
import time
import uuid
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from comat_core.episode import AgentState, Decision, as_action, planner_act, step_seed
from comat_core.errors import ComatError, InvalidRequest
from comat_wire.models import ModelShape, parse_ref, resolve_remote

TRANSPORTS = ("local", "rest", "grpc", "grpc-unary", "decentral")


@dataclass(frozen=True)
class ModelInfo:
    """The model version a transport plans with, pinned when the transport opens, and its shape."""

    name: str
    version: int
    shape: ModelShape | None = None
    """None when the transport cannot tell (gRPC streams from a server that sends no shape, and no REST URL): the
    environment decides; the server keeps the history."""

    @property
    def ref(self) -> str:
        return f"{self.name}:{self.version}"


class Transport(ABC):
    """One way to get plans. Open, then per episode: ``begin_episode``, ``act`` per step, ``end_episode``.

    A ``batched`` transport (the in-process one) also answers ``act_many``: step t of several episodes in one
    call, so the evaluation plays its episodes in lockstep.
    """

    name: str = ""
    info: ModelInfo
    batched: bool = False

    def __init__(self, model: str, planner: Mapping[str, Any] | None = None) -> None:
        self.model = model
        self.planner = dict(planner or {})
        """Planner overrides (PlannerConfig field names) sent with every plan; the seed is set per step."""
        if "seed" in self.planner:
            raise InvalidRequest("planner.seed: seeds are set per step by the seeded protocol", "planner.seed")
        self.session_seed = 0

    def begin_episode(self, session_seed: int) -> None:
        """Start an episode whose step t is planned with seed ``step_seed(session_seed, t)``."""
        self.session_seed = session_seed

    @abstractmethod
    def act(self, t: int, agents: list[AgentState]) -> Decision:
        """The actions of every agent at step ``t``; ``agents`` holds each agent's state in agent order.

        A joint transport sends the whole states; a streaming one sends each agent only its own current
        observation, the reward after the previous step and its legal mask (the server keeps the history).
        """

    def act_many(self, t: int, sessions: list[int], teams: list[list[AgentState]]) -> list[Decision]:
        """Step ``t`` of several episodes at once (``batched`` transports only)."""
        raise NotImplementedError(f"the {self.name} transport plans one episode at a time")

    def end_episode(self) -> None:  # noqa: B027 (only the streaming transport has per-episode state)
        """Finish the episode (streams close their sessions)."""

    def close(self) -> None:  # noqa: B027 (optional hook)
        """Release connections."""

    def __enter__(self) -> Transport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def step_planner(self, t: int) -> dict[str, Any]:
        """The overrides of step ``t``: the fixed ones plus the step's seed."""
        return {**self.planner, "seed": step_seed(self.session_seed, t)}


# ------------------------------------------------------------------------------------------ in-process


def default_workers(mode: str) -> int:
    """Search threads of in-process planning when none are asked for: one for greedy plans (a prefix pass and a
    few tokens, which threads only hand back and forth: slower both ways in ``bench/batched_eval.py``), else as
    many as ``comat-serve``'s default, 2, on a machine with 2 cores or more (8 lockstep episodes of beam search:
    18.0 s against 28.9 s with one worker, ``docs/evaluation.md``)."""
    if mode == "greedy":
        return 1
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return min(2, cores)


class LocalTransport(Transport):
    """The model loaded from the local registry and planned in this process (``comat-eval --local``); ``model``
    may also be the directory of a trained BC-MLP baseline (``comat train --method bc-mlp``). ``workers`` > 1
    searches a step's agents in that many threads (``Planner(workers=...)``); the plans do not change. None
    (the default): :func:`default_workers` of the resolved planner mode."""

    name = "local"

    def __init__(self, model: str, planner: Mapping[str, Any] | None = None, registry: Any = None,
                 device: str = "cpu", workers: int | None = None) -> None:
        super().__init__(model, planner)
        from comat_core.bundled import BUNDLED_NAME, publish_bundled
        from comat_core.planning.bc_policy import BCPolicy, is_bc_mlp
        from comat_core.planning.planner import Planner, PlannerConfig
        from comat_core.planning.service import planner_config
        from comat_core.registry import open_registry

        self.planner_impl: Planner | BCPolicy
        if is_bc_mlp(model):
            self.planner_impl = BCPolicy.load(model)
            self.config = PlannerConfig(mode="greedy")
            spec = self.planner_impl.spec
            shape = ModelShape(spec.n_agents, spec.obs_dim, spec.act_dim, spec.n_actions, spec.discrete,
                               context_len=0, horizon=0)  # it reads no history and plans no horizon
            self.info = ModelInfo(f"bc-mlp:{model}", 0, shape)
            return

        registry = registry if registry is not None else open_registry()
        if parse_ref(model).name == BUNDLED_NAME:  # a fresh machine plans with the shipped model, as the server does
            publish_bundled(registry, only_if_empty=False)
        version = registry.resolve(model)
        loaded = registry.load(version.ref, device=device)
        self.config = planner_config(self.planner, loaded)  # the same resolution of overrides as the server's
        self.planner_impl = Planner(loaded, device=device,
                                    workers=default_workers(self.config.mode) if workers is None else workers)
        self.info = ModelInfo(version.name, version.version, loaded.shape)

    batched = True

    def act_many(self, t: int, sessions: list[int], teams: list[list[AgentState]]) -> list[Decision]:
        """Step ``t`` of the episodes with these session seeds, one planner call for every team."""
        return planner_act(self.planner_impl, self.config)(t, sessions, teams)

    def act(self, t: int, agents: list[AgentState]) -> Decision:
        return self.act_many(t, [self.session_seed], [agents])[0]

    def close(self) -> None:
        """Stop the planner's search threads (``workers`` > 1)."""
        close = getattr(self.planner_impl, "close", None)  # a BC-MLP policy has no threads to stop
        if close is not None:
            close()


# ------------------------------------------------------------------------------------------ remote


def describe_http(client: Any, ref: str) -> ModelInfo:
    """Pin ``ref`` to the version it names now and read its shape through the REST model endpoints."""
    name = parse_ref(ref).name
    version = resolve_remote(client.model(name), ref)
    doc = client.version(name, version)
    return ModelInfo(name, version, ModelShape.from_config(doc["config"], doc["env_spec"]))


def _describe_grpc(client: Any, ref: str, url: str, timeout: float) -> ModelInfo:
    """Pin ``ref`` and read its shape from gRPC ``GetModel`` (from REST at ``url`` if the server sends none)."""
    name = parse_ref(ref).name
    doc = client.model(name)
    version = resolve_remote(doc, ref)
    shape = next((v.get("shape") for v in doc["versions"] if int(v["version"]) == version), None)
    if shape:
        return ModelInfo(name, version, ModelShape.from_dict(shape))
    if url:
        from client.http import PlannerHttpClient

        with PlannerHttpClient(url, timeout=timeout) as http:
            return describe_http(http, f"{name}:{version}")
    return ModelInfo(name, version)


class _JointRemote(Transport):
    """Shared by REST and gRPC unary: one joint request per step, answers in agent order."""

    client: Any

    @abstractmethod
    def _plan(self, agents: list[AgentState], planner: dict[str, Any]) -> dict[str, Any]:
        """One joint plan request: the server's answer as JSON-like data."""

    def act(self, t: int, agents: list[AgentState]) -> Decision:
        start = time.perf_counter()
        response = self._plan(agents, self.step_planner(t))
        ms = (time.perf_counter() - start) * 1e3
        got = response["model"]
        if (got["name"], int(got["version"])) != (self.info.name, self.info.version):
            raise ComatError(f"the server planned with {got['name']}:{got['version']}, not the pinned {self.info.ref}")
        plans = sorted(response["agents"], key=lambda a: int(a["agent"]))
        return Decision(
            [as_action(a["action"]) for a in plans],
            [float(a["predicted_return"]) for a in plans],
            [ms] * len(plans),
        )

    def close(self) -> None:
        self.client.close()


class HttpTransport(_JointRemote):
    """``POST /v1/plan`` per step through :class:`client.http.PlannerHttpClient`."""

    name = "rest"

    def __init__(self, model: str, url: str, planner: Mapping[str, Any] | None = None, timeout: float = 60.0) -> None:
        super().__init__(model, planner)
        from client.http import PlannerHttpClient

        self.client = PlannerHttpClient(url, timeout=timeout)
        self.info = describe_http(self.client, model)

    def _plan(self, agents: list[AgentState], planner: dict[str, Any]) -> dict[str, Any]:
        out: dict[str, Any] = self.client.plan(self.info.ref, agents, planner=planner)
        return out


class GrpcUnaryTransport(_JointRemote):
    """The unary ``Plan`` RPC per step through :class:`client.grpc.PlannerGrpcClient`.

    A joint request carries each agent's history, so this transport needs the model's ``context_len``: it reads
    it from ``GetModel`` (or from the REST model endpoint when ``url`` is given).
    """

    name = "grpc-unary"

    def __init__(self, model: str, target: str, planner: Mapping[str, Any] | None = None, *, url: str = "",
                 timeout: float = 60.0) -> None:
        super().__init__(model, planner)
        from client.grpc import PlannerGrpcClient

        self.timeout = timeout
        self.client = PlannerGrpcClient(target)
        self.info = _describe_grpc(self.client, model, url, timeout)

    def _plan(self, agents: list[AgentState], planner: dict[str, Any]) -> dict[str, Any]:
        out: dict[str, Any] = self.client.plan(self.info.ref, agents, planner=planner, timeout_s=self.timeout)
        return out


class _AgentWorker(threading.Thread):
    """One decentralized agent: its own thread and its own stream, fed one step at a time."""

    def __init__(self, stream: Any, agent: int) -> None:
        super().__init__(name=f"agent-{agent}", daemon=True)
        self.stream, self.agent = stream, agent
        self.inbox: queue.Queue[dict[str, Any] | None] = queue.Queue()
        self.outbox: queue.Queue[tuple[dict[str, Any] | None, float, BaseException | None]] = queue.Queue()

    def run(self) -> None:
        while (step := self.inbox.get()) is not None:
            start = time.perf_counter()
            try:
                reply = self.stream.step(**step)
                self.outbox.put((reply, (time.perf_counter() - start) * 1e3, None))
            except BaseException as exc:  # handed to the episode loop, which raises it
                self.outbox.put((None, 0.0, exc))


class GrpcStreamTransport(Transport):
    """One ``PlanStream`` per agent, each driven from its own thread; each sends only its agent's own step.

    The server keeps every agent's history in the episode session, so no ``context_len`` is needed here; the
    streams open at the episode's first step (one per agent the environment has) with the session seed.
    """

    name = "grpc"

    def __init__(self, model: str, target: str, planner: Mapping[str, Any] | None = None, *, url: str = "",
                 timeout: float = 60.0) -> None:
        super().__init__(model, planner)
        from client.grpc import PlannerGrpcClient

        self.client = PlannerGrpcClient(target)
        self.info = _describe_grpc(self.client, model, url, timeout)
        self.timeout = timeout
        self.workers: list[_AgentWorker] = []
        self.session = ""

    def begin_episode(self, session_seed: int) -> None:
        super().begin_episode(session_seed)
        self.end_episode()
        self.session = f"eval-{uuid.uuid4().hex}"

    def _open(self, n_agents: int) -> None:
        for i in range(n_agents):
            stream = self.client.agent_stream(self.session, self.info.ref, i, n_agents,
                                              planner=self.planner or None, seed=self.session_seed)
            worker = _AgentWorker(stream, i)
            worker.start()
            self.workers.append(worker)

    def act(self, t: int, agents: list[AgentState]) -> Decision:
        if t == 0:
            self._open(len(agents))
        if len(self.workers) != len(agents):
            raise ComatError(f"act: {len(agents)} agents but {len(self.workers)} open streams (begin_episode first)")
        for worker, state in zip(self.workers, agents, strict=True):
            reward = float(state.history_rewards[-1]) if t > 0 else None
            worker.inbox.put({"observation": state.observation, "reward": reward, "legal": state.legal})
        try:
            replies = [worker.outbox.get(timeout=self.timeout) for worker in self.workers]  # every agent answers
        except queue.Empty:
            raise ComatError(f"step {t}: an agent's stream gave no answer within {self.timeout:.0f} s") from None
        for reply, _, error in replies:
            if error is not None:
                raise error
            if reply is None or int(reply["t"]) != t:
                raise ComatError(f"a stream answered step {None if reply is None else reply['t']}, expected {t}")
        return Decision(
            [as_action(r["action"]) for r, _, _ in replies if r is not None],
            [float(r["predicted_return"]) for r, _, _ in replies if r is not None],
            [ms for _, ms, _ in replies],
        )

    def end_episode(self) -> None:
        """Half-close every agent's stream (the session ends with the last) and stop the agent threads."""
        workers, self.workers = self.workers, []
        for worker in workers:
            worker.inbox.put(None)
        for worker in workers:
            worker.join(timeout=self.timeout)
            try:
                worker.stream.close()
            except ComatError:
                worker.stream.cancel()  # an aborted session: nothing left to finish

    def close(self) -> None:
        self.end_episode()
        self.client.close()


class DecentralTransport(Transport):
    """Every agent in its own process (:func:`client.agent.run_agent_process`), planned by ``PlanAgent`` over
    gRPC from its own history and the messages of its neighbours, which only the agents exchange (one queue per
    receiver). The episode loop sends each agent only its observation and the last reward. With several
    ``targets`` (replicas over one registry), each agent's calls go round-robin over them: the server keeps
    no state between an agent's steps.
    """

    name = "decentral"

    def __init__(self, model: str, targets: list[str], planner: Mapping[str, Any] | None = None, *,
                 url: str = "", timeout: float = 60.0) -> None:
        super().__init__(model, planner)
        import multiprocessing

        from client.grpc import PlannerGrpcClient

        with PlannerGrpcClient(targets[0]) as probe:
            self.info = _describe_grpc(probe, model, url, timeout)
        shape = self.info.shape
        if shape is None:
            raise ComatError(f"{targets[0]} does not state {model}'s shape (GetModel); update the server")
        self.timeout = timeout
        ctx = multiprocessing.get_context("spawn")  # a fresh interpreter per agent: nothing shared but the queues
        n = shape.n_agents
        # Held here: Process.start() drops its arguments, and a queue collected before a child has unpickled it
        # takes its semaphore with it.
        self.inboxes = inboxes = [ctx.Queue() for _ in range(n)]
        self.commands = [ctx.Queue() for _ in range(n)]
        self.answers = [ctx.Queue() for _ in range(n)]
        from client.agent import run_agent_process

        self.procs = [ctx.Process(target=run_agent_process, name=f"comat-agent-{i}", daemon=True,
                                  args=(i, shape.context_len, "grpc", list(targets), self.info.ref,
                                        self.planner, self.commands[i], self.answers[i], inboxes))
                      for i in range(n)]
        for proc in self.procs:
            proc.start()

    def begin_episode(self, session_seed: int) -> None:
        super().begin_episode(session_seed)
        for q in self.commands:
            q.put(("begin", session_seed))

    def act(self, t: int, agents: list[AgentState]) -> Decision:
        if len(agents) != len(self.procs):
            raise ComatError(f"act: {len(agents)} agents but {len(self.procs)} agent processes")
        for q, state in zip(self.commands, agents, strict=True):
            reward = float(state.history_rewards[-1]) if t > 0 else None
            q.put(("act", t, np.asarray(state.observation, np.float32), reward, state.legal))
        actions, latencies = [], []
        for i, q in enumerate(self.answers):
            try:
                kind, value, ms = q.get(timeout=self.timeout)
            except queue.Empty:
                raise ComatError(f"step {t}: agent {i} gave no action within {self.timeout:.0f} s") from None
            if kind == "error":
                raise ComatError(str(value))
            actions.append(as_action(value))
            latencies.append(float(ms))
        return Decision(actions, [0.0] * len(actions), latencies)

    def close(self) -> None:
        for q in self.commands:
            q.put(("stop",))
        for proc in self.procs:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.kill()


def open_transport(kind: str, model: str, planner: Mapping[str, Any] | None = None, *, url: str = "",
                   target: str = "", timeout: float = 60.0, device: str = "cpu", workers: int | None = None,
                   registry: Any = None) -> Transport:
    """Build the transport ``kind`` (one of :data:`TRANSPORTS`) for ``model``.

    ``url`` is the REST base URL (needed by ``rest`` and ``grpc-unary``; optional for ``grpc``, where it only
    adds the model's shape to the results), ``target`` the gRPC ``host:port``, ``device`` where ``local`` plans,
    ``workers`` its search threads and ``registry`` the registry it plans from (default: ``open_registry()``, the
    one ``COMAT_INDEX`` / ``COMAT_BLOBS`` or ``COMAT_HOME`` name); the remote transports ask their server's.
    """
    if kind == "local":
        return LocalTransport(model, planner, registry=registry, device=device, workers=workers)
    if kind == "rest":
        if not url:
            raise InvalidRequest("--url: the REST transport needs the server's base URL", "url")
        return HttpTransport(model, url, planner, timeout=timeout)
    if kind == "decentral":
        targets = [t for t in target.split(",") if t]
        if not targets:
            raise InvalidRequest("--target: the decentral transport needs one or more gRPC host:port", "target")
        return DecentralTransport(model, targets, planner, url=url, timeout=timeout)
    if kind in ("grpc", "grpc-unary"):
        if not target:
            raise InvalidRequest("--target: the gRPC transport needs the server's host:port", "target")
        cls = GrpcStreamTransport if kind == "grpc" else GrpcUnaryTransport
        return cls(model, target, planner, url=url, timeout=timeout)
    raise InvalidRequest(f"transport: expected one of {', '.join(TRANSPORTS)}, got {kind!r}", "transport")
