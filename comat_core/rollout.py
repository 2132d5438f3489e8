"""Drive an environment with the planner in-process: per-agent history buffers of the last T_p steps."""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from comat_core.envs.base import MultiAgentEnv
from comat_core.model.bc_mlp import BCPolicy
from comat_core.planner import Planner, PlannerConfig
from comat_core.planning import step_seed
from comat_core.request import AgentState

StepHook = Callable[[int, MultiAgentEnv, np.ndarray], None]


class AgentHistory:
    """One agent's own last ``context_len`` (observation, action, reward) steps, oldest first."""

    def __init__(self, context_len: int) -> None:
        self.steps: deque[tuple[np.ndarray, np.ndarray, float]] = deque(maxlen=context_len)

    def push(self, observation: np.ndarray, action: np.ndarray, reward: float) -> None:
        self.steps.append((np.asarray(observation), np.asarray(action), float(reward)))

    def state(self, observation: np.ndarray, act_shape: tuple[int, ...], legal: np.ndarray | None) -> AgentState:
        h = len(self.steps)
        observation = np.asarray(observation, np.float32)
        obs = np.array([s[0] for s in self.steps]).reshape(h, observation.shape[0])
        acts = np.array([s[1] for s in self.steps]).reshape((h, *act_shape))
        rews = np.array([s[2] for s in self.steps], dtype=np.float32)
        return AgentState(observation, obs.astype(np.float32), acts, rews, legal)


@dataclass
class EpisodeResult:
    episode_return: float
    steps: int
    plan_ms: list[float] = field(default_factory=list)
    won: bool | None = None


def run_planned_episode(env: MultiAgentEnv, planner: Planner | BCPolicy, config: PlannerConfig, seed: int,
                        max_steps: int | None = None, on_step: StepHook | None = None) -> EpisodeResult:
    """One episode where every agent acts with its own plan; returns the team's return and plan latencies.

    ``on_step(t, env, actions)`` is called before each step is taken, with the environment still in the state
    the actions were planned for (diagnostics read ``env.state()`` there)."""
    spec = env.spec
    act_shape: tuple[int, ...] = () if spec.discrete else (spec.act_dim,)
    histories = [AgentHistory(planner.history_len) for _ in range(spec.n_agents)]
    obs = env.reset(seed=seed)
    result = EpisodeResult(0.0, 0)
    limit = max_steps or env.episode_limit
    for t in range(limit):
        legal = env.legal_actions()
        agents = [h.state(obs[i], act_shape, None if legal is None else legal[i]) for i, h in enumerate(histories)]
        # Step t of a seeded episode is seeded step_seed(seed, t), as a streaming session's steps are.
        step_cfg = config if config.seed is None else config.replace(seed=step_seed(config.seed, t))
        start = time.perf_counter()
        plan = planner.plan([agents], step_cfg)[0]
        result.plan_ms.append((time.perf_counter() - start) * 1e3)
        actions = np.array([a.action for a in plan.agents])
        if on_step is not None:
            on_step(t, env, actions)
        out = env.step(actions)
        for i, h in enumerate(histories):
            h.push(obs[i], actions[i], out.reward)
        result.episode_return += out.reward
        result.steps = t + 1
        obs = out.observations
        if out.terminated or out.truncated:
            if "won" in out.info:
                result.won = bool(out.info["won"])
            break
    return result
