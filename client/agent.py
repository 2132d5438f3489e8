"""A decentralized agent: it keeps only its own history, plans through a per-agent plan call, and exchanges
context messages with its neighbours through a channel. Light: no torch, no MuJoCo (``comat_wire`` only).

    agent = Agent(index=0, context_len=3, plan=grpc_planner([target], "model:1"), channel=my_channel)
    action = agent.act(t, observation, reward_after_previous_step, session_seed=s)

Each step the agent reads the messages its neighbours sent it for this step (none at t = 0), asks the server for
its action with its own window and those messages, and sends the messages of the answer on for the next step.
Its neighbours are the receivers of those messages (the model's neighbourhoods are symmetric), so it needs to
know nothing of the model but its history length T_p.
Step t is planned with seed ``step_seed(session_seed, t)``, as every other transport plans it, so an episode
gives the same returns as the joint transports for the same seeds. :func:`run_agent_process` runs one agent in
its own process, talking to the episode loop and to its neighbours through multiprocessing queues.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol

import numpy as np

from comat_wire.agents import AgentHistory, AgentState, Message, step_seed

PlanCall = Callable[[int, AgentState, Sequence[Message], Mapping[str, Any]], dict[str, Any]]
"""``plan(agent, state, received, planner) -> answer`` with ``answer["agent"]["action"]`` and
``answer["messages"]`` (:class:`Message` objects): a per-agent plan call over REST or gRPC."""


class Channel(Protocol):
    """How an agent's messages reach its neighbours."""

    def send(self, t: int, message: Message) -> None:
        """Deliver ``message`` to ``message.receiver`` for its step ``t``."""

    def receive(self, agent: int, t: int, senders: Sequence[int]) -> list[Message]:
        """The messages ``agent`` gets for step ``t``: one from each of ``senders`` (waits for them)."""


class Agent:
    """One agent of a team, planned by a server from its own history and its neighbours' messages."""

    def __init__(self, index: int, context_len: int, plan: PlanCall, channel: Channel,
                 planner: Mapping[str, Any] | None = None) -> None:
        self.index, self.context_len = index, context_len
        self.plan_call, self.channel = plan, channel
        self.planner = dict(planner or {})
        self.neighbours: tuple[int, ...] = ()
        """Who this agent hears from: the receivers of its last answer's messages (none before its first)."""
        self.history = AgentHistory(context_len)
        self.act_shape: tuple[int, ...] = ()
        """One action's shape, learned from the first answer (the history is empty until then)."""
        self.pending: tuple[np.ndarray, Any] | None = None
        self.session_seed = 0
        self.latency_ms: list[float] = []

    def begin_episode(self, session_seed: int) -> None:
        self.history.clear()
        self.pending = None
        self.session_seed = session_seed

    def state(self, observation: np.ndarray, legal: np.ndarray | None = None) -> AgentState:
        """This agent's window: the current observation and its own last ``context_len`` steps (at an episode's
        start none: the server gives empty histories the model's shapes)."""
        return self.history.state(observation, self.act_shape, legal)

    def act(self, t: int, observation: np.ndarray, reward: float | None = None,
            legal: np.ndarray | None = None) -> Any:
        """This agent's action at step ``t``; ``reward`` is the team reward after step t - 1 (None at t = 0)."""
        if self.pending is not None:
            obs, action = self.pending
            self.history.push(obs, action, float(reward or 0.0))
        received = self.channel.receive(self.index, t, self.neighbours) if t else []
        state = self.state(observation, legal)
        start = time.perf_counter()
        answer = self.plan_call(self.index, state, received, {**self.planner, "seed": step_seed(self.session_seed, t)})
        self.latency_ms.append((time.perf_counter() - start) * 1e3)
        action = answer["agent"]["action"]
        action = int(action) if isinstance(action, int) else np.asarray(action, np.float32)
        self.act_shape = np.shape(action)
        self.neighbours = tuple(sorted(m.receiver for m in answer["messages"]))
        for message in answer["messages"]:
            self.channel.send(t + 1, message)
        self.pending = (np.asarray(observation, np.float32), action)
        return action


def grpc_planner(targets: Sequence[str], model: str, timeout_s: float = 60.0) -> PlanCall:
    """Per-agent plan calls over gRPC ``PlanAgent``, round-robin over ``targets`` (replicas of one registry)."""
    from client.grpc import PlannerGrpcClient

    clients = [PlannerGrpcClient(t) for t in targets]
    calls = [0]

    def plan(agent: int, state: AgentState, received: Sequence[Message], planner: Mapping[str, Any]
             ) -> dict[str, Any]:
        client = clients[calls[0] % len(clients)]
        calls[0] += 1
        return client.plan_agent(model, agent, state, received, planner, timeout_s=timeout_s)

    return plan


def http_planner(urls: Sequence[str], model: str, timeout_s: float = 60.0) -> PlanCall:
    """Per-agent plan calls over REST ``POST /v1/plan/agent``, round-robin over ``urls``."""
    from client.http import PlannerHttpClient

    clients = [PlannerHttpClient(u, timeout=timeout_s) for u in urls]
    calls = [0]

    def plan(agent: int, state: AgentState, received: Sequence[Message], planner: Mapping[str, Any]
             ) -> dict[str, Any]:
        client = clients[calls[0] % len(clients)]
        calls[0] += 1
        return client.plan_agent(model, agent, state, received, planner)

    return plan


class QueueChannel:
    """Messages through one multiprocessing queue per receiving agent (each agent process holds all of them)."""

    def __init__(self, inboxes: Sequence[Any], timeout_s: float = 60.0) -> None:
        self.inboxes, self.timeout_s = list(inboxes), timeout_s
        self.early: dict[tuple[int, int], list[Message]] = {}

    def send(self, t: int, message: Message) -> None:
        self.inboxes[message.receiver].put((t, message.sender, message.receiver,
                                            np.asarray(message.context, np.float32), np.asarray(message.valid, bool)))

    def receive(self, agent: int, t: int, senders: Sequence[int]) -> list[Message]:
        got = self.early.pop((agent, t), [])
        while len(got) < len(senders):
            step, sender, receiver, context, valid = self.inboxes[agent].get(timeout=self.timeout_s)
            message = Message(sender, receiver, context, valid)
            if step == t:
                got.append(message)
            else:  # a neighbour already a step ahead
                self.early.setdefault((agent, step), []).append(message)
        return sorted(got, key=lambda m: m.sender)


def run_agent_process(index: int, context_len: int, transport: str, servers: Sequence[str], model: str,
                      planner: Mapping[str, Any], commands: Any, answers: Any, inboxes: Sequence[Any]) -> None:
    """One agent in its own process: ``commands`` brings ("begin", session_seed), ("act", t, observation,
    reward, legal) and ("stop",); ``answers`` takes each action (or ("error", message))."""
    plan = (grpc_planner if transport == "grpc" else http_planner)(servers, model)
    agent = Agent(index, context_len, plan, QueueChannel(inboxes), planner)
    while True:
        command = commands.get()
        try:
            if command[0] == "stop":
                return
            if command[0] == "begin":
                agent.begin_episode(int(command[1]))
                continue
            _, t, observation, reward, legal = command
            answers.put(("ok", agent.act(int(t), observation, reward, legal), agent.latency_ms[-1]))
        except Exception as exc:  # reported to the episode loop, which raises it
            answers.put(("error", f"agent {index}: {type(exc).__name__}: {exc}", 0.0))
