"""Drive an environment with the planner in-process: per-agent history buffers of the last T_p steps."""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from comat_core.envs.base import MultiAgentEnv
from comat_core.model.bc_mlp import BCPolicy
from comat_core.planner import Planner, PlannerConfig
from comat_core.planning import step_seed
from comat_core.request import AgentState

StepHook = Callable[[int, int, MultiAgentEnv, np.ndarray], None]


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

    ``on_step(episode, t, env, actions)`` is called before each step is taken, with the environment still in
    the state the actions were planned for (diagnostics read ``env.state()`` there)."""
    return run_planned_episodes([env], planner, config, [seed], max_steps, on_step)[0]


def run_planned_episodes(envs: Sequence[MultiAgentEnv], planner: Planner | BCPolicy, config: PlannerConfig,
                         seeds: Sequence[int], max_steps: int | None = None, on_step: StepHook | None = None,
                         ) -> list[EpisodeResult]:
    """Episodes ``seeds[k]`` on ``envs[k]`` in lockstep: one planner call per step plans every agent of every
    episode still running. Seeded plans do not depend on what shares their batch, so each episode plays exactly
    as it would alone (:func:`run_planned_episode`). A step's latency is recorded in every episode it planned.
    """
    if len(envs) != len(seeds):
        raise ValueError(f"one environment per seed: {len(envs)} environments, {len(seeds)} seeds")
    spec = envs[0].spec
    act_shape: tuple[int, ...] = () if spec.discrete else (spec.act_dim,)
    histories = [[AgentHistory(planner.history_len) for _ in range(spec.n_agents)] for _ in envs]
    obs = [env.reset(seed=seed) for env, seed in zip(envs, seeds, strict=True)]
    results = [EpisodeResult(0.0, 0) for _ in envs]
    limits = [max_steps or env.episode_limit for env in envs]
    running = list(range(len(envs)))
    t = 0
    while running:
        requests = []
        for k in running:
            legal = envs[k].legal_actions()
            requests.append([h.state(obs[k][i], act_shape, None if legal is None else legal[i])
                             for i, h in enumerate(histories[k])])
        # Step t of a seeded episode is seeded step_seed(seed, t), as a streaming session's steps are.
        step_cfg = config if config.seed is None else config.replace(seed=step_seed(config.seed, t))
        start = time.perf_counter()
        plans = planner.plan(requests, step_cfg)
        ms = (time.perf_counter() - start) * 1e3
        still = []
        for k, plan in zip(running, plans, strict=True):
            env, result = envs[k], results[k]
            result.plan_ms.append(ms)
            actions = np.array([a.action for a in plan.agents])
            if on_step is not None:
                on_step(k, t, env, actions)
            out = env.step(actions)
            for i, h in enumerate(histories[k]):
                h.push(obs[k][i], actions[i], out.reward)
            result.episode_return += out.reward
            result.steps = t + 1
            obs[k] = out.observations
            if out.terminated or out.truncated:
                if "won" in out.info:
                    result.won = bool(out.info["won"])
            elif t + 1 < limits[k]:
                still.append(k)
        running = still
        t += 1
    return results
