"""How ``comat-eval`` reaches a planner: in-process, over REST, or over gRPC (unary, or one stream per agent).

Every transport answers one question, "the actions of these agents at step t of this episode", so the episode
loop in :mod:`client.evaluate` is the same for all of them. The seeded protocol lives here too: an episode is
opened with a session seed ``s`` and step ``t`` is planned with seed ``step_seed(s, t)``. Joint transports
(local, REST, gRPC unary) put that seed in each request; the gRPC streams send ``s`` once when they open and the
server derives the same per-step seeds, so every transport plans the same actions for the same seeds.
"""

from __future__ import annotations

import queue
import threading
import time
import uuid
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from comat_core.errors import ComatError, InvalidRequest
from comat_core.planning import step_seed
from comat_core.request import AgentState

TRANSPORTS = ("local", "rest", "grpc", "grpc-unary")


@dataclass(frozen=True)
class ModelInfo:
    """The model version a transport plans with, pinned when the transport opens."""

    name: str
    version: int
    n_agents: int
    context_len: int
    """T_p: how many history steps a joint request may carry."""
    horizon: int
    """The model's T_h (the most a planner horizon may ask for)."""

    @property
    def ref(self) -> str:
        return f"{self.name}:{self.version}"


@dataclass
class Decision:
    """The answer for one joint step: one action per agent, in agent order."""

    actions: list[np.ndarray | int]
    predicted_returns: list[float]
    latency_ms: list[float]
    """Per agent: from asking to getting its action, milliseconds."""


def _action(value: Any, discrete: bool) -> np.ndarray | int:
    """A wire action (a list of floats, or an int) as the environment takes it."""
    if discrete:
        return int(value)
    return np.asarray(value, dtype=np.float32)


class Transport(ABC):
    """One way to get plans. Open, then per episode: ``begin_episode``, ``act`` per step, ``end_episode``."""

    name: str = ""
    info: ModelInfo

    def __init__(self, model: str, planner: Mapping[str, Any] | None = None) -> None:
        self.model = model
        self.planner = dict(planner or {})
        """Planner overrides (PlannerConfig field names) sent with every plan; the seed is set per step."""
        if "seed" in self.planner:
            raise InvalidRequest("planner.seed: seeds are set per step by the seeded protocol", "planner.seed")
        self.session_seed = 0
        self.discrete = False

    def begin_episode(self, session_seed: int) -> None:
        """Start an episode whose step t is planned with seed ``step_seed(session_seed, t)``."""
        self.session_seed = session_seed

    @abstractmethod
    def act(self, t: int, agents: list[AgentState]) -> Decision:
        """The actions of every agent at step ``t``; ``agents`` holds each agent's state in agent order.

        A joint transport sends the whole states; a streaming one sends each agent only its own current
        observation, the reward after the previous step and its legal mask (the server keeps the history).
        """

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


class LocalTransport(Transport):
    """The model loaded from the local registry and planned in this process (``comat-eval --local``)."""

    name = "local"

    def __init__(self, model: str, planner: Mapping[str, Any] | None = None, registry: Any = None,
                 device: str = "cpu") -> None:
        super().__init__(model, planner)
        from comat_core.planner import Planner
        from comat_core.planning import planner_config
        from comat_core.registry import open_registry

        registry = registry if registry is not None else open_registry()
        version = registry.resolve(model)
        loaded = registry.load(version.ref, device=device)
        self.config = planner_config(self.planner, loaded)  # the same resolution of overrides as the server's
        self.planner_impl = Planner(loaded, device=device)
        cfg = loaded.config
        self.discrete = loaded.env_spec.discrete
        self.info = ModelInfo(version.name, version.version, cfg.n_agents, cfg.context_len, cfg.horizon)

    def act(self, t: int, agents: list[AgentState]) -> Decision:
        start = time.perf_counter()
        plan = self.planner_impl.plan([agents], self.config, seeds=[step_seed(self.session_seed, t)])[0]
        ms = (time.perf_counter() - start) * 1e3
        return Decision(
            [_action(a.action, self.discrete) for a in plan.agents],
            [float(a.predicted_return) for a in plan.agents],
            [ms] * len(plan.agents),
        )


# ------------------------------------------------------------------------------------------ remote, joint


class _JointRemote(Transport):
    """Shared by REST and gRPC unary: one joint request per step, answers in agent order."""

    client: Any

    def _open(self, info: Mapping[str, Any]) -> None:
        self.info = ModelInfo(
            str(info["name"]), int(info["version"]), int(info["n_agents"]), int(info["context_len"]),
            int(info["horizon"]),
        )
        self.discrete = bool(info.get("discrete", False))

    def _plan(self, agents: list[AgentState], planner: dict[str, Any]) -> dict[str, Any]:
        raise NotImplementedError

    def act(self, t: int, agents: list[AgentState]) -> Decision:
        start = time.perf_counter()
        response = self._plan(agents, self.step_planner(t))
        ms = (time.perf_counter() - start) * 1e3
        got = response["model"]
        if (got["name"], int(got["version"])) != (self.info.name, self.info.version):
            raise ComatError(f"the server planned with {got['name']}:{got['version']}, not the pinned {self.info.ref}")
        plans = sorted(response["agents"], key=lambda a: int(a["agent"]))
        return Decision(
            [_action(a["action"], self.discrete) for a in plans],
            [float(a["predicted_return"]) for a in plans],
            [ms] * len(plans),
        )

    def close(self) -> None:
        self.client.close()


def describe_remote(model_doc: Mapping[str, Any]) -> dict[str, Any]:
    """The fields a transport needs (n_agents, context_len, horizon, discrete) from a model version document.

    Accepts a manifest (``config`` and ``env_spec`` keys) or a document holding one under ``manifest``.
    """
    manifest = model_doc.get("manifest", model_doc)
    cfg = manifest.get("config") or manifest.get("model_config")
    if not isinstance(cfg, Mapping):
        raise ComatError("the server's model description carries no model config (n_agents, context_len)")
    spec = manifest.get("env_spec") or {}
    return {
        "n_agents": int(cfg["n_agents"]),
        "context_len": int(cfg["context_len"]),
        "horizon": int(cfg["horizon"]),
        "discrete": spec.get("action_kind") == "discrete" or cfg.get("n_actions", 0) > 0,
    }


class HttpTransport(_JointRemote):
    """``POST /v1/plan`` per step through :class:`client.http.PlannerHttpClient`."""

    name = "rest"

    def __init__(self, model: str, url: str, planner: Mapping[str, Any] | None = None, timeout: float = 60.0,
                 describe: Mapping[str, Any] | None = None) -> None:
        super().__init__(model, planner)
        from client.http import PlannerHttpClient

        self.client = PlannerHttpClient(url, timeout=timeout)
        self._open(describe if describe is not None else self._describe())

    def _describe(self) -> dict[str, Any]:
        return remote_info(self.client, self.model)

    def _plan(self, agents: list[AgentState], planner: dict[str, Any]) -> dict[str, Any]:
        out: dict[str, Any] = self.client.plan(self.info.ref, agents, planner=planner)
        return out


class GrpcUnaryTransport(_JointRemote):
    """The unary ``Plan`` RPC per step through :class:`client.grpc.PlannerGrpcClient`."""

    name = "grpc-unary"

    def __init__(self, model: str, target: str, planner: Mapping[str, Any] | None = None,
                 timeout: float = 60.0, describe: Mapping[str, Any] | None = None) -> None:
        super().__init__(model, planner)
        from client.grpc import PlannerGrpcClient

        self.timeout = timeout
        self.client = PlannerGrpcClient(target)
        self._open(describe if describe is not None else remote_info(self.client, self.model))

    def _plan(self, agents: list[AgentState], planner: dict[str, Any]) -> dict[str, Any]:
        out: dict[str, Any] = self.client.plan(self.info.ref, agents, planner=planner, timeout_s=self.timeout)
        return out


def remote_info(client: Any, model: str) -> dict[str, Any]:
    """Pin ``model`` to the version it names now and read its shape, through the client's ``describe``."""
    doc: Mapping[str, Any] = client.describe(model)
    return {"name": doc["name"], "version": int(doc["version"]), **describe_remote(doc)}


# ------------------------------------------------------------------------------------------ remote, streams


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
    """One ``PlanStream`` per agent, each driven from its own thread; only the agent's own step is sent."""

    name = "grpc"

    def __init__(self, model: str, target: str, planner: Mapping[str, Any] | None = None,
                 describe: Mapping[str, Any] | None = None, timeout: float = 60.0) -> None:
        super().__init__(model, planner)
        from client.grpc import PlannerGrpcClient

        self.client = PlannerGrpcClient(target)
        doc = describe if describe is not None else remote_info(self.client, model)
        self.info = ModelInfo(str(doc["name"]), int(doc["version"]), int(doc["n_agents"]),
                              int(doc["context_len"]), int(doc["horizon"]))
        self.discrete = bool(doc.get("discrete", False))
        self.timeout = timeout
        self.workers: list[_AgentWorker] = []

    def begin_episode(self, session_seed: int) -> None:
        super().begin_episode(session_seed)
        session = f"eval-{uuid.uuid4().hex}"
        self.workers = []
        for i in range(self.info.n_agents):
            stream = self.client.agent_stream(session, self.info.ref, i, self.info.n_agents,
                                              planner=self.planner or None, seed=session_seed)
            worker = _AgentWorker(stream, i)
            worker.start()
            self.workers.append(worker)

    def act(self, t: int, agents: list[AgentState]) -> Decision:
        if len(self.workers) != len(agents):
            raise ComatError(f"act: {len(agents)} agents but {len(self.workers)} open streams (begin_episode first)")
        for worker, state in zip(self.workers, agents, strict=True):
            reward = float(state.history_rewards[-1]) if t > 0 else None
            worker.inbox.put({"observation": state.observation, "reward": reward, "legal": state.legal})
        actions: list[np.ndarray | int] = []
        returns, latencies = [], []
        for worker in self.workers:  # every agent answers before the environment steps
            reply, ms, error = worker.outbox.get(timeout=self.timeout)
            if error is not None:
                self.end_episode()
                raise error
            assert reply is not None
            if int(reply["t"]) != t:
                raise ComatError(f"agent {worker.agent}: the stream answered step {reply['t']}, expected {t}")
            actions.append(_action(reply["action"], self.discrete))
            returns.append(float(reply["predicted_return"]))
            latencies.append(ms)
        return Decision(actions, returns, latencies)

    def end_episode(self) -> None:
        for worker in self.workers:
            worker.inbox.put(None)
        for worker in self.workers:
            worker.join(timeout=self.timeout)
            worker.stream.close()
        self.workers = []

    def close(self) -> None:
        self.end_episode()
        self.client.close()


def open_transport(kind: str, model: str, planner: Mapping[str, Any] | None = None, *, url: str = "",
                   target: str = "", timeout: float = 60.0) -> Transport:
    """Build the transport ``kind`` (one of :data:`TRANSPORTS`) for ``model``."""
    if kind == "local":
        return LocalTransport(model, planner)
    if kind == "rest":
        if not url:
            raise InvalidRequest("--url: the REST transport needs the server's base URL", "url")
        return HttpTransport(model, url, planner, timeout=timeout)
    if kind in ("grpc", "grpc-unary"):
        if not target:
            raise InvalidRequest("--target: the gRPC transport needs the server's host:port", "target")
        cls = GrpcStreamTransport if kind == "grpc" else GrpcUnaryTransport
        return cls(model, target, planner, timeout=timeout)
    raise InvalidRequest(f"transport: expected one of {', '.join(TRANSPORTS)}, got {kind!r}", "transport")
