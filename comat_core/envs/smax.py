"""JaxMARL's SMAX, the SMAC-style stand-in, behind :class:`MultiAgentEnv` (optional extra ``comat[smax]``).

StarCraft II cannot be installed here, so the SMAC maps run on SMAX, JaxMARL's re-implementation of SMAC's
unit micromanagement in JAX. It is *not* SMAC: the observations differ in size (5m_vs_6m: 140 per agent
instead of SMAC's 55), the episode limit is 100 steps, units move in a simplified 2-D world and the enemy is
SMAX's scripted heuristic (``HeuristicEnemySMAX``). JAX runs on the CPU and every step is jitted.

Actions are SMAX's discrete ones: 0-3 move, 4 stop, 5+ attack enemy ``k - 5``; a legal-action mask comes with
every step. The team reward is SMAX's shared one (enemy health removed, plus 1 for a won battle).
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from comat_core.config import EnvSpec
from comat_core.envs.base import MultiAgentEnv, Step
from comat_core.errors import ComatError

INSTALL_HINT = "the SMAX tasks need the optional extra: pip install 'comat[smax]' (JaxMARL with CPU JAX)"


def import_jaxmarl() -> tuple[Any, Any]:
    """``(jax, jaxmarl.environments.smax)``, or a ComatError telling how to install them."""
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    try:
        import jax
        from jaxmarl.environments import smax
    except ImportError as exc:
        raise ComatError(f"{INSTALL_HINT} ({exc})") from exc
    return jax, smax


class SMAXEnv(MultiAgentEnv):
    """A SMAX map (for example ``5m_vs_6m``) played by our team against SMAX's heuristic enemy."""

    def __init__(self, map_name: str) -> None:
        jax, smax = import_jaxmarl()
        from jaxmarl.environments.smax.heuristic_enemy import (
            create_heuristic_policy,
            get_heuristic_policy_initial_state,
        )

        self._jax = jax
        self._env = smax.HeuristicEnemySMAX(scenario=smax.map_name_to_scenario(map_name))
        self.agents: list[str] = list(self._env.agents)
        self.episode_limit = int(self._env.max_steps)
        n_actions = int(self._env.action_spaces[self.agents[0]].n)
        obs_dim = int(self._env.observation_spaces[self.agents[0]].shape[0])
        self.spec = EnvSpec(map_name, len(self.agents), obs_dim, 1, "discrete", n_actions)
        policy = create_heuristic_policy(self._env._env, 0, shoot=True, attack_mode="closest")
        self._heuristic = jax.jit(jax.vmap(policy))
        self._initial_policy_state = jax.tree.map(
            lambda *xs: jax.numpy.stack(xs), *([get_heuristic_policy_initial_state()] * len(self.agents))
        )
        self._step_fn = jax.jit(self._env.step_env)
        self._avail_fn = jax.jit(self._env.get_avail_actions)
        self._state: Any = None

    def reset(self, seed: int | None = None) -> np.ndarray:
        self._key = self._jax.random.PRNGKey(0 if seed is None else seed)
        self._key, key = self._jax.random.split(self._key)
        obs, self._state = self._env.reset(key)
        self._obs = obs
        self._policy_state = self._initial_policy_state
        self._steps = 0
        return self._stack(obs)

    def step(self, actions: Any) -> Step:
        if self._state is None:
            raise ComatError(f"{self.spec.name}: call reset() before step() (and after an episode ends)")
        arr = self.check_actions(actions)
        legal = self.legal_actions()
        illegal = [i for i in range(self.spec.n_agents) if not legal[i, arr[i]]]
        if illegal:
            raise ComatError(f"{self.spec.name}: illegal action for agent(s) {illegal}: {arr.tolist()}")
        self._key, key = self._jax.random.split(self._key)
        acts = {a: int(arr[i]) for i, a in enumerate(self.agents)}
        obs, self._state, rewards, dones, _ = self._step_fn(key, self._state, acts)
        self._obs, self._steps = obs, self._steps + 1
        alive = np.asarray(self._state.state.unit_alive)
        won = bool(not alive[self.spec.n_agents :].any())
        lost = bool(not alive[: self.spec.n_agents].any())
        done = bool(dones["__all__"])
        terminated = done and (won or lost)
        info = {"won": won, "battle_over": won or lost, "step": self._steps}
        step = Step(
            self._stack(obs), float(rewards[self.agents[0]]), terminated, done and not terminated, info
        )
        if done:
            self._state = None
        return step

    def legal_actions(self) -> np.ndarray:
        """(n_agents, n_actions) bool; dead units may only take the no-op."""
        if self._state is None:
            raise ComatError(f"{self.spec.name}: no episode in progress")
        avail = self._avail_fn(self._state)
        return np.stack([np.asarray(avail[a], dtype=bool) for a in self.agents])

    def state(self) -> np.ndarray | None:
        """SMAX's world state (state_dim,) float32."""
        if self._state is None:
            return None
        return np.asarray(self._obs["world_state"], dtype=np.float32)

    def heuristic_actions(self, rng: np.random.Generator, random_prob: float = 0.0) -> np.ndarray:
        """SMAX's scripted policy for our team; each agent instead acts at random with ``random_prob``.

        Random actions are drawn uniformly among the legal ones; a scripted action that is not legal (a dead
        unit) is replaced by a legal one too.
        """
        legal = self.legal_actions()
        obs = self._jax.numpy.stack([self._obs[a] for a in self.agents])
        keys = self._jax.random.split(self._jax.random.PRNGKey(int(rng.integers(2**31))), self.spec.n_agents)
        scripted, self._policy_state = self._heuristic(keys, self._policy_state, obs)
        actions = np.asarray(scripted, dtype=np.int64)
        for i in range(self.spec.n_agents):
            if rng.random() < random_prob or not legal[i, actions[i]]:
                actions[i] = int(rng.choice(np.flatnonzero(legal[i])))
        return actions

    def _stack(self, obs: dict[str, Any]) -> np.ndarray:
        return np.stack([np.asarray(obs[a], dtype=np.float32) for a in self.agents])  # (n_agents, obs_dim)
