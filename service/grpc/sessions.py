"""Streaming episode sessions: per-agent history on the server, each agent planned once its neighbours allow.

An episode session is keyed by a caller-chosen ``session_id`` and created by the first agent stream that opens
it; it pins the model version the reference resolves to then. Every agent of the episode attaches its own
stream and sends only its own steps. The session keeps, per agent, the last ``context_len + 2`` steps
(observation, action, team reward): ``context_len`` (T_p) for the history a plan reads, plus room for a
neighbour that is one step ahead.

When agent i's step-t observation arrives it is planned as soon as each of its neighbours' (the model's
``neighbours``) step t - 1 observation and action are known; an agent's action becomes known when the server
plans it (or when the agent reports, with its next step, that it executed another one). The plan request holds
agent i in full (its own history and current observation) and each neighbour's history up to t - 1; the other
agents' rows are empty, since the model routes context only between neighbours. It is seeded
``step_seed(session_seed, t)`` and plans agent i alone (``only=[i]``), which gives the same action as a joint
plan of every agent with that seed.

Cleanup: a session goes when every attached agent has detached cleanly (the transport's explicit close); when
one agent detaches any other way (cancelled, disconnected, an error, a deadline) the whole session is closed
and its other agents get :class:`SessionAborted`; :meth:`SessionManager.sweep` closes sessions idle for
``idle_s``. Pure asyncio, no transport; the messages and their checks are in :mod:`service.grpc.steps`.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from comat_core.episode import AgentState, step_seed
from comat_core.errors import DeadlineExceeded, InvalidRequest, QueueFull, SessionAborted
from comat_core.planning.service import PlanningService, planner_config
from service.grpc.steps import OpenSpec, SessionModel, StepInput, StepOutput, check_step

MAX_SESSION_ID = 128


class SessionsFull(QueueFull):
    """The server holds as many sessions as it may; a new one was refused."""


@dataclass
class _Record:
    """One agent's step s: what it saw, what it did, and the team reward that followed (once reported)."""

    observation: np.ndarray
    legal: np.ndarray | None = None
    action: np.ndarray | int | None = None
    reward: float | None = None


class Session:
    """One episode: the pinned model, the planning settings, and every agent's recent steps."""

    def __init__(self, spec: OpenSpec, model: SessionModel, now: float) -> None:
        self.id = spec.session_id
        self.spec = spec
        self.model = model
        self.seed = spec.seed if spec.seed is not None else spec.planner.get("seed")
        self.planner = {k: v for k, v in spec.planner.items() if k != "seed"}
        self.records: list[dict[int, _Record]] = [{} for _ in range(model.shape.n_agents)]
        self.attached: set[int] = set()
        self.ended: set[int] = set()
        self.closed: str | None = None
        self.last_active = now
        self._changed = asyncio.Event()

    # -- change notification (one event loop: no locks) --

    def notify(self) -> None:
        """Wake every step waiting on this session to re-check its condition."""
        self._changed.set()
        self._changed = asyncio.Event()

    async def wait_change(self, timeout: float | None) -> None:
        """Wait for the next :meth:`notify`, at most ``timeout`` seconds (TimeoutError)."""
        await asyncio.wait_for(self._changed.wait(), timeout)

    def close(self, reason: str) -> None:
        if self.closed is None:
            self.closed = reason
            self.notify()

    # -- what a plan of agent i at step t needs --

    def blocker(self, agent: int, t: int) -> int | None:
        """A neighbour whose step t - 1 (observation and action) is still unknown, or None when i can be planned."""
        if t == 0:
            return None
        for j in self.model.neighbours[agent]:
            rec = self.records[j].get(t - 1)
            if rec is None or rec.action is None:
                return j
        return None

    def _history(self, agent: int, t: int, reader: int) -> AgentState:
        """Agent ``agent``'s last min(t, T_p) steps before t, as ``reader`` (who is at step t) sees them."""
        h = min(t, self.model.shape.context_len)
        steps = [self.records[agent][s] for s in range(t - h, t)]
        # The reward after a step is the team's: one the agent has not reported yet is the reader's report.
        rewards = [r.reward if r.reward is not None else self.records[reader][t - h + k].reward
                   for k, r in enumerate(steps)]
        m = self.model.shape
        obs = np.array([r.observation for r in steps], np.float32).reshape(h, m.obs_dim)
        acts: np.ndarray = (
            np.array([r.action for r in steps], np.int64).reshape(h)
            if m.discrete
            else np.array([r.action for r in steps], np.float32).reshape(h, m.act_dim)
        )
        return AgentState(np.zeros(m.obs_dim, np.float32), obs, acts, np.array(rewards, np.float32))

    def request(self, agent: int, t: int) -> list[AgentState]:
        """The plan request of agent ``agent`` at step ``t`` (every agent of the model, in order)."""
        m, neighbours = self.model.shape, self.model.neighbours[agent]
        states = []
        for j in range(m.n_agents):
            if j == agent or j in neighbours:
                states.append(self._history(j, t, agent))
            else:
                states.append(AgentState.start(np.zeros(m.obs_dim, np.float32), discrete=m.discrete,
                                               act_dim=m.act_dim))
        own = self.records[agent][t]
        states[agent].observation = own.observation
        states[agent].legal = own.legal
        return states

    def record(self, agent: int, step: StepInput) -> None:
        """Store a checked step: the reward and any corrected action of t - 1, the observation of t."""
        recs = self.records[agent]
        if step.t > 0:
            prev = recs[step.t - 1]
            prev.reward = step.reward
            if step.action_taken is not None:
                prev.action = step.action_taken
        recs[step.t] = _Record(step.observation, step.legal)
        recs.pop(step.t - self.model.shape.context_len - 2, None)  # older steps are never read again
        self.notify()


def _why_stuck(session: Session, agent: int, t: int, blocker: int) -> str | None:
    """Why agent i can never be planned at step t (its neighbour left before providing step t - 1), if so."""
    if blocker in session.ended:
        return f"agent {blocker} left the session before its step {t - 1}; agent {agent} cannot be planned at step {t}"
    return None


class AgentHandle:
    """One agent stream attached to a session."""

    def __init__(self, manager: SessionManager, session: Session, agent: int) -> None:
        self.manager = manager
        self.session = session
        self.agent = agent
        self.next_t = 0
        self._detached = False

    def _check_open(self) -> None:
        if self.session.closed is not None:
            raise SessionAborted(f"session {self.session.id!r} was closed: {self.session.closed}")

    async def step(self, step: StepInput, deadline: float | None = None) -> StepOutput:
        """Record this agent's step, wait for its neighbours' previous step, plan it, and return the action.

        ``deadline`` is an absolute ``time.monotonic()`` (None: no limit). Raises InvalidRequest (a bad step),
        DeadlineExceeded, SessionAborted, and whatever the planning service raises.
        """
        s, i = self.session, self.agent
        self._check_open()
        checked = check_step(step, s.model, self.next_t)
        self.manager.touch(s)
        s.record(i, checked)
        t = checked.t
        waited = time.monotonic()
        while (blocker := s.blocker(i, t)) is not None:
            self._check_open()
            stuck = _why_stuck(s, i, t, blocker)
            if stuck:
                raise SessionAborted(stuck)
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                raise DeadlineExceeded(f"step {t}: deadline passed while waiting for agent {blocker}'s step {t - 1}")
            with contextlib.suppress(TimeoutError):
                await s.wait_change(remaining)
        wait_s = time.monotonic() - waited
        planner = dict(s.planner)
        if s.seed is not None:
            planner["seed"] = step_seed(s.seed, t)
        result = await self.manager.service.plan_async(s.model.ref, s.request(i, t), planner, deadline=deadline,
                                                       only=[i])
        self._check_open()
        plan = result.agents[0]
        s.records[i][t].action = plan.action
        self.next_t = t + 1
        self.manager.touch(s)
        s.notify()
        return StepOutput(t, i, plan.action, float(plan.predicted_return), result.model, result.version,
                          dict(result.timings), wait_s)

    def detach(self, clean: bool) -> None:
        """End this agent's stream: ``clean`` (the client half-closed) or not (cancelled, failed)."""
        if self._detached:
            return
        self._detached = True
        self.manager._detach(self, clean)


class SessionManager:
    """Every live session, bounded in number, with an idle sweep."""

    def __init__(self, service: PlanningService, *, idle_s: float = 60.0, max_sessions: int = 1024,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not idle_s > 0:
            raise ValueError(f"idle_s must be > 0, got {idle_s}")
        if max_sessions < 1:
            raise ValueError(f"max_sessions must be >= 1, got {max_sessions}")
        self.service = service
        self.idle_s = idle_s
        self.max_sessions = max_sessions
        self.clock = clock
        self.sessions: dict[str, Session] = {}

    def __len__(self) -> int:
        return len(self.sessions)

    def touch(self, session: Session) -> None:
        session.last_active = self.clock()

    async def open(self, spec: OpenSpec) -> AgentHandle:
        """Attach a stream as agent ``spec.agent`` of session ``spec.session_id``, creating the session if new.

        Raises ModelNotFound, InvalidRequest (field ``open.<name>``) or SessionsFull.
        """
        if not 0 < len(spec.session_id) <= MAX_SESSION_ID:
            raise InvalidRequest(
                f"open.session_id: 1 to {MAX_SESSION_ID} characters, got {len(spec.session_id)}", "open.session_id"
            )
        session = self.sessions.get(spec.session_id) or await self._prepare(spec)
        _check_join(session, spec)
        if self.sessions.get(spec.session_id) is not session:  # a new session: registered once it is valid
            self._check_room()
            self.sessions[spec.session_id] = session
        session.attached.add(spec.agent)
        self.touch(session)
        return AgentHandle(self, session, spec.agent)

    async def _prepare(self, spec: OpenSpec) -> Session:
        """A new session for ``spec`` (not registered yet), or the one another stream created meanwhile."""
        self._check_room()
        # Resolving and loading may read the disk: keep it off the event loop.
        version, loaded = await asyncio.to_thread(self.service.loaded, spec.model)
        existing = self.sessions.get(spec.session_id)
        if existing is not None:
            return existing
        try:
            planner_config(spec.planner, loaded, self.service.config)
        except InvalidRequest as exc:
            raise InvalidRequest(f"open.{exc}", f"open.{exc.field}") from exc
        return Session(spec, SessionModel.of(version, loaded), self.clock())

    def _check_room(self) -> None:
        if len(self.sessions) >= self.max_sessions:
            raise SessionsFull(f"open: this server holds its maximum of {self.max_sessions} sessions")

    def _detach(self, handle: AgentHandle, clean: bool) -> None:
        s = handle.session
        s.attached.discard(handle.agent)
        s.ended.add(handle.agent)
        if not clean:
            s.close(f"agent {handle.agent}'s stream ended abnormally")
        s.notify()
        if (s.closed is not None or not s.attached) and self.sessions.get(s.id) is s:
            del self.sessions[s.id]

    def sweep(self) -> list[str]:
        """Close and drop every session idle for longer than ``idle_s``; return their ids."""
        now = self.clock()
        idle = [s for s in self.sessions.values() if now - s.last_active > self.idle_s]
        for s in idle:
            s.close(f"idle for more than {self.idle_s:g} s")
            del self.sessions[s.id]
        return [s.id for s in idle]

    async def run_sweeper(self, period: float | None = None) -> None:
        """Sweep forever, every ``period`` seconds (default: a quarter of ``idle_s``, at most 5 s)."""
        period = period if period is not None else min(max(self.idle_s / 4, 0.01), 5.0)
        while True:
            await asyncio.sleep(period)
            self.sweep()

    def close_all(self, reason: str) -> None:
        """Close every session (server shutdown)."""
        for s in list(self.sessions.values()):
            s.close(reason)
        self.sessions.clear()


def _check_join(session: Session, spec: OpenSpec) -> None:
    """A stream joining an existing session must agree with it; each agent attaches once."""
    first = session.spec
    if session.closed is not None:
        raise SessionAborted(f"session {session.id!r} was closed: {session.closed}")
    for name in ("model", "n_agents", "planner", "seed"):
        if getattr(spec, name) != getattr(first, name):
            raise InvalidRequest(
                f"open.{name}: session {session.id!r} was opened with {name}={getattr(first, name)!r}, "
                f"got {getattr(spec, name)!r}",
                f"open.{name}",
            )
    n_agents = session.model.shape.n_agents
    if spec.n_agents != n_agents:
        raise InvalidRequest(
            f"open.n_agents: model {session.model.ref} plans for {n_agents} agents, got {spec.n_agents}",
            "open.n_agents",
        )
    if not 0 <= spec.agent < n_agents:
        raise InvalidRequest(f"open.agent: agent indices are in [0, {n_agents}), got {spec.agent}", "open.agent")
    if spec.agent in session.attached or spec.agent in session.ended:
        raise InvalidRequest(
            f"open.agent: agent {spec.agent} is already attached to session {session.id!r}", "open.agent"
        )
