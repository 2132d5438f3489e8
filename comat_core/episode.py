"""The one episode loop: agent histories, the seeded protocol, and episodes played in lockstep.

Everything that plays an episode with a planner goes through :func:`play_episodes`: ``comat-eval`` over each of
its transports, ``comat experiment``, the benchmarks and the bundled model's check. Whoever plans is a function
``act(t, sessions, teams)`` that returns one :class:`Decision` per team; in-process planning answers every
running episode in one call (:func:`planner_act`), a remote transport one episode at a time.

The seeded protocol: the episode with environment seed ``s`` under planner seed ``p`` has session seed
``step_seed(p, s)``, and its step ``t`` is planned with seed ``step_seed(session, t)``. Seeded plans do not depend
on what shares their batch, so an episode plays the same alone, in lockstep with others, or over any transport.

This module loads neither torch nor a planner: a client that only drives environments can import it.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from comat_core.envs.base import MultiAgentEnv
from comat_wire.agents import AgentHistory, AgentState, step_seed

if TYPE_CHECKING:
    from comat_core.planning.planner import PlannerConfig

@dataclass
class Decision:
    """The answer for one team at one step: one action per agent, in agent order."""

    actions: list[Any]
    """Per agent: an (act_dim,) float32 vector, or a discrete action index."""
    predicted_returns: list[float]
    latency_ms: list[float]
    """Per agent: from asking to getting its action, milliseconds."""


@dataclass
class EpisodeResult:
    """One played episode."""

    seed: int
    """The environment seed."""
    session_seed: int
    """``step_seed(planner_seed, seed)``: step t was planned with ``step_seed(session_seed, t)``."""
    episode_return: float = 0.0
    length: int = 0
    ended: bool = False
    """The task ended the episode (terminated or truncated), rather than the step cap."""
    won: bool | None = None
    """Discrete (SMAC-style) tasks: whether the battle was won; None for the others."""
    smac_return: float | None = None
    """SMAX maps where it is exact: the battle's return on SMAC's 0-20 scale (``comat_core.envs.smax``)."""
    latency_ms: list[float] = field(default_factory=list)
    """Every agent decision's latency, step by step."""
    step_ms: list[float] = field(default_factory=list)
    """Per step: the slowest agent's latency (for joint planning, the plan call's)."""


ActFn = Callable[[int, list[int], list[list[AgentState]]], list[Decision]]
"""``act(t, sessions, teams)``: the decisions of step ``t`` for the running episodes' teams, one per team;
``sessions[k]`` is team k's session seed."""
StepHook = Callable[[int, int, MultiAgentEnv, np.ndarray], None]
"""``on_step(episode, t, env, actions)``, called before a step is taken, the environment still in the state the
actions were planned for (diagnostics read ``env.state()`` there)."""


def play_episodes(envs: Sequence[MultiAgentEnv], seeds: Sequence[int], act: ActFn, *, history_len: int,
                  planner_seed: int = 0, max_steps: int | None = None, on_step: StepHook | None = None,
                  ) -> list[EpisodeResult]:
    """Episode ``seeds[k]`` on ``envs[k]``, all in lockstep: one ``act`` call per step for every running episode.

    Each agent keeps its own last ``history_len`` steps. An episode stops when the task ends it or after
    ``max_steps`` (at most the task's own limit).
    """
    if len(envs) != len(seeds):
        raise ValueError(f"one environment per seed: {len(envs)} environments, {len(seeds)} seeds")
    if not envs:
        return []
    spec = envs[0].spec
    act_shape: tuple[int, ...] = () if spec.discrete else (spec.act_dim,)
    histories = [[AgentHistory(history_len) for _ in range(spec.n_agents)] for _ in envs]
    results = [EpisodeResult(seed, step_seed(planner_seed, seed)) for seed in seeds]
    limits = [min(max_steps or env.episode_limit, env.episode_limit) for env in envs]
    obs = [env.reset(seed=seed) for env, seed in zip(envs, seeds, strict=True)]
    running = [k for k in range(len(envs)) if limits[k] > 0]
    t = 0
    while running:
        teams = []
        for k in running:
            legal = envs[k].legal_actions()
            teams.append([h.state(obs[k][i], act_shape, None if legal is None else legal[i])
                          for i, h in enumerate(histories[k])])
        decisions = act(t, [results[k].session_seed for k in running], teams)
        if len(decisions) != len(running):
            raise ValueError(f"act answered {len(decisions)} teams, asked for {len(running)}")
        still = []
        for k, decision in zip(running, decisions, strict=True):
            env, result = envs[k], results[k]
            actions = np.array(decision.actions)  # (A, act_dim) float32 or (A,) int
            if on_step is not None:
                on_step(k, t, env, actions)
            out = env.step(actions)
            for i, h in enumerate(histories[k]):
                h.push(obs[k][i], actions[i], out.reward)
            result.episode_return += float(out.reward)
            result.length = t + 1
            result.latency_ms.extend(decision.latency_ms)
            result.step_ms.append(max(decision.latency_ms, default=0.0))
            obs[k] = out.observations
            if out.terminated or out.truncated:
                result.ended = True
                if spec.discrete:
                    result.won = bool(out.info.get("won", False))
                    smac = out.info.get("smac_return")
                    result.smac_return = None if smac is None else float(smac)
            elif t + 1 < limits[k]:
                still.append(k)
        running = still
        t += 1
    return results


def planner_act(planner: Any, config: PlannerConfig) -> ActFn:
    """In-process planning of every running episode in one planner call, each team with its step's seed."""

    def act(t: int, sessions: list[int], teams: list[list[AgentState]]) -> list[Decision]:
        start = time.perf_counter()
        plans = planner.plan(teams, config, seeds=[step_seed(s, t) for s in sessions])
        ms = (time.perf_counter() - start) * 1e3
        return [Decision([as_action(a.action) for a in p.agents], [float(a.predicted_return) for a in p.agents],
                         [ms] * len(p.agents)) for p in plans]

    return act


def as_action(value: Any) -> np.ndarray | int:
    """A planned action as the environment takes it: an (act_dim,) float32 vector, or a discrete index."""
    if isinstance(value, int | np.integer):
        return int(value)
    return np.asarray(value, dtype=np.float32)


def run_planned_episodes(envs: Sequence[MultiAgentEnv], planner: Any, config: PlannerConfig, seeds: Sequence[int],
                         max_steps: int | None = None, on_step: StepHook | None = None) -> list[EpisodeResult]:
    """Episodes ``seeds[k]`` on ``envs[k]`` planned in-process by ``planner`` (a :class:`Planner` or a
    :class:`~comat_core.planning.bc_policy.BCPolicy`) in lockstep, seeded with planner seed ``config.seed`` (0 when
    unset) as ``comat-eval`` seeds them."""
    return play_episodes(envs, seeds, planner_act(planner, config), history_len=planner.history_len,
                         planner_seed=config.seed or 0, max_steps=max_steps, on_step=on_step)


def run_planned_episode(env: MultiAgentEnv, planner: Any, config: PlannerConfig, seed: int,
                        max_steps: int | None = None, on_step: StepHook | None = None) -> EpisodeResult:
    """One episode of :func:`run_planned_episodes`."""
    return run_planned_episodes([env], planner, config, [seed], max_steps, on_step)[0]
