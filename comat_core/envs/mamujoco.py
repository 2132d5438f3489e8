"""Multi-agent MuJoCo (gymnasium-robotics' MaMuJoCo) behind :class:`MultiAgentEnv`.

MaMuJoCo splits one single-agent MuJoCo robot between agents. Each agent's observation is a fixed selection of
the single-agent observation (``observation_factorization``) and each agent drives a fixed subset of the
actuators, so we keep both as index arrays: ``obs_index[i]`` (obs_dim,) selects agent i's observation from the
global one and ``act_index[i]`` (act_dim,) names the global actuators agent i drives. The maps between local
and global data are then exact array indexing, batched over any leading axes.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from comat_core.config import EnvSpec
from comat_core.envs.base import MultiAgentEnv, Step
from comat_core.errors import ComatError

_KNOWN_NOTICES = ("compiler attribute 'settotalmass' is deprecated",)
"""MuJoCo warnings about gymnasium-robotics' own model files, printed on every environment built: not ours to fix."""


def _mujoco_warning(message: str) -> None:
    if not message.startswith(_KNOWN_NOTICES):
        warnings.warn(f"MuJoCo: {message}", RuntimeWarning, stacklevel=2)


def _quiet_imports() -> None:
    """Silence the two notices the stack prints on every run: gymnasium-robotics' note on its Adroit hand tasks
    (printed on import; this project uses none of them) and MuJoCo's deprecation line for the MaMuJoCo model
    files. Every other MuJoCo warning still reaches Python's warnings."""
    import importlib.metadata

    import mujoco

    try:
        from farama_notifications import notifications

        notifications.get("gymnasium_robotics", {}).pop(importlib.metadata.version("gymnasium-robotics"), None)
    except Exception:
        pass
    mujoco.set_mju_user_warning(_mujoco_warning)


class MaMuJoCoEnv(MultiAgentEnv):
    """``mamujoco_v1.parallel_env(scenario, agent_conf, agent_obsk=1)`` with arrays in agent order."""

    def __init__(self, name: str, scenario: str, agent_conf: str, agent_obsk: int = 1, **kwargs: Any) -> None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            _quiet_imports()
            from gymnasium_robotics import mamujoco_v1

            self._env = mamujoco_v1.parallel_env(scenario, agent_conf, agent_obsk=agent_obsk, **kwargs)
        self._raw = self._env.unwrapped
        self.agents: list[str] = list(self._env.possible_agents)
        self.obs_index = np.stack(
            [np.asarray(self._raw.observation_factorization[a], dtype=np.int64) for a in self.agents]
        )  # (n_agents, obs_dim)
        self.act_index = np.asarray(
            [[int(node.act_ids) for node in part] for part in self._raw.agent_action_partitions],
            dtype=np.int64,
        )  # (n_agents, act_dim)
        single = self._raw.single_agent_env
        self.single_agent_id: str = single.spec.id
        self.global_obs_dim = int(single.observation_space.shape[0])
        self.global_act_dim = int(single.action_space.shape[0])
        self.episode_limit = int(single.spec.max_episode_steps)
        space = self._env.action_space(self.agents[0])
        self.spec = EnvSpec(
            name=name,
            n_agents=len(self.agents),
            obs_dim=int(self.obs_index.shape[1]),
            act_dim=int(self.act_index.shape[1]),
            action_kind="continuous",
            action_low=float(space.low.min()),
            action_high=float(space.high.max()),
        )
        self._needs_reset = True

    # ------------------------------------------------------------------ exact local <-> global maps
    def global_to_local_obs(self, global_obs: np.ndarray) -> np.ndarray:
        """(..., global_obs_dim) single-agent observations -> (..., n_agents, obs_dim) per-agent ones."""
        global_obs = np.asarray(global_obs)
        if global_obs.shape[-1] != self.global_obs_dim:
            raise ComatError(
                f"{self.spec.name}: expected global observations of size {self.global_obs_dim}, "
                f"got shape {global_obs.shape}"
            )
        return global_obs[..., self.obs_index]

    def local_to_global_obs(self, local_obs: np.ndarray) -> np.ndarray:
        """(..., n_agents, obs_dim) -> (..., global_obs_dim); every global entry is seen by some agent."""
        local_obs = np.asarray(local_obs)
        expected = (self.spec.n_agents, self.spec.obs_dim)
        if local_obs.shape[-2:] != expected:
            raise ComatError(f"{self.spec.name}: expected local observations (..., {expected}), got {local_obs.shape}")
        out = np.full((*local_obs.shape[:-2], self.global_obs_dim), np.nan, dtype=local_obs.dtype)
        for i in range(self.spec.n_agents):
            out[..., self.obs_index[i]] = local_obs[..., i, :]
        return out

    def global_to_local_action(self, global_action: np.ndarray) -> np.ndarray:
        """(..., global_act_dim) single-agent actions -> (..., n_agents, act_dim)."""
        global_action = np.asarray(global_action)
        if global_action.shape[-1] != self.global_act_dim:
            raise ComatError(
                f"{self.spec.name}: expected global actions of size {self.global_act_dim}, got {global_action.shape}"
            )
        return global_action[..., self.act_index]

    def local_to_global_action(self, local_action: np.ndarray) -> np.ndarray:
        """(..., n_agents, act_dim) -> (..., global_act_dim); each actuator belongs to exactly one agent."""
        local_action = np.asarray(local_action)
        expected = (self.spec.n_agents, self.spec.act_dim)
        if local_action.shape[-2:] != expected:
            raise ComatError(f"{self.spec.name}: expected local actions (..., {expected}), got {local_action.shape}")
        out = np.zeros((*local_action.shape[:-2], self.global_act_dim), dtype=local_action.dtype)
        out[..., self.act_index.reshape(-1)] = local_action.reshape(*local_action.shape[:-2], -1)
        return out

    # ------------------------------------------------------------------ the interface
    def reset(self, seed: int | None = None) -> np.ndarray:
        obs, _ = self._env.reset(seed=seed)
        self._needs_reset = False
        return self._stack(obs)

    def step(self, actions: Any) -> Step:
        if self._needs_reset:
            raise ComatError(f"{self.spec.name}: call reset() before step() (and after an episode ends)")
        arr = self.check_actions(actions)
        obs, rewards, terms, truncs, infos = self._env.step({a: arr[i] for i, a in enumerate(self.agents)})
        first = self.agents[0]
        terminated, truncated = bool(terms[first]), bool(truncs[first])
        self._needs_reset = terminated or truncated
        return Step(self._stack(obs), float(rewards[first]), terminated, truncated, dict(infos[first]))

    def state(self) -> np.ndarray:
        """The single-agent observation (global_obs_dim,) float32, the input of a centralized policy."""
        return np.asarray(self._raw.state(), dtype=np.float32)

    def close(self) -> None:
        self._env.close()

    def _stack(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return np.stack([np.asarray(obs[a], dtype=np.float32) for a in self.agents])  # (n_agents, obs_dim)
