"""JaxMARL's SMAX, the SMAC-style stand-in, behind :class:`MultiAgentEnv` (installed by ``make setup``).

StarCraft II cannot be installed here, so the SMAC maps run on SMAX, JaxMARL's re-implementation of SMAC's
unit micromanagement in JAX. It is *not* SMAC: the observations differ in size (5m_vs_6m: 140 per agent
instead of SMAC's 55), the episode limit is 100 steps, units move in a simplified 2-D world and the enemy is
SMAX's scripted heuristic (``HeuristicEnemySMAX``). JAX runs on the CPU and every step is jitted.

Actions are SMAX's discrete ones: 0-3 move, 4 stop, 5+ attack enemy ``k - 5``; a legal-action mask comes with
every step. The team reward is SMAX's shared one (enemy health removed, plus 1 for a won battle).

Where the enemy is one unit type that neither carries shields nor regenerates (marines or marauders: 3m, 8m,
5m_vs_6m), a battle's last step also reports its return on SMAC's scale (``info["smac_return"]``, at most 20):
SMAX's return is the fraction of the enemy team's health removed plus 1 for a win, and with the kills at the
end that gives SMAC's dense reward exactly (:func:`smac_return`).
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
from collections.abc import Iterator
from typing import Any

import numpy as np

from comat_core.config import EnvSpec
from comat_core.envs.base import MultiAgentEnv, Step
from comat_core.errors import ComatError

SMAC_DEATH_REWARD, SMAC_WIN_REWARD, SMAC_MAX_RETURN = 10.0, 200.0, 20.0
"""SMAC's dense reward with its defaults (``reward_only_positive``): the enemy health (and shields) removed, 10 for
each enemy killed and 200 for a won battle, scaled so that the largest return of a map is 20."""
SMAC_EXACT_TYPES = frozenset({"marine", "marauder"})
"""Enemy unit types whose SMAX health is SMAC's and that have no shields and no regeneration, so that SMAX's
damage fraction is SMAC's damage."""


def smac_return(smax_return: float, kills: int, won: bool, n_enemies: int, unit_health: float) -> float:
    """A battle's return on SMAC's scale, from SMAX's return (damage fraction + 1 for a won battle), the enemies
    killed and the win, for an enemy team of ``n_enemies`` units of ``unit_health`` each (SMAC's ``max_reward``:
    the team's health, 10 per unit and the win's 200, mapped to 20)."""
    damage = (smax_return - float(won)) * n_enemies * unit_health
    total = damage + SMAC_DEATH_REWARD * kills + SMAC_WIN_REWARD * float(won)
    return SMAC_MAX_RETURN * total / (n_enemies * (unit_health + SMAC_DEATH_REWARD) + SMAC_WIN_REWARD)


INSTALL_HINT = ("the SMAX tasks need JaxMARL: pip install 'comat[smax]' && pip install --no-deps -r "
                "requirements/smax-no-deps.txt (make setup does both)")


def import_jaxmarl() -> tuple[Any, Any]:
    """``(jax, jaxmarl.environments.smax)``, or a ComatError telling how to install them."""
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    try:
        import jax

        with _quiet_stdout():
            from jaxmarl.environments import smax
    except ImportError as exc:
        raise ComatError(f"{INSTALL_HINT} ({exc})") from exc
    return jax, smax


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    """Swallow what jaxmarl prints on import (a line about its git submodules). Its MaBrax module points
    ``sys.stdout`` and ``sys.stderr`` back at ``sys.__stdout__`` / ``__stderr__`` on the way, so both are put
    back as they were (a test runner's or a server's capture included)."""
    saved = sys.stdout, sys.stderr, sys.__stdout__
    sink = io.StringIO()
    sys.stdout = sink
    setattr(sys, "__stdout__", sink)  # noqa: B010  (a "final" name to type checkers, an attribute at run time)
    try:
        yield
    finally:
        sys.stdout, sys.stderr = saved[:2]
        setattr(sys, "__stdout__", saved[2])  # noqa: B010


def heuristic_policy(env: Any) -> tuple[Any, Any]:
    """SMAX's scripted policy for our team (shooting the closest enemy) on ``HeuristicEnemySMAX`` ``env``, and
    its initial state for every one of our units, stacked: what the adapter and the batched build both run."""
    jax, _ = import_jaxmarl()
    from jaxmarl.environments.smax.heuristic_enemy import (
        create_heuristic_policy,
        get_heuristic_policy_initial_state,
    )

    policy = create_heuristic_policy(env._env, 0, shoot=True, attack_mode="closest")
    state = jax.tree.map(lambda *xs: jax.numpy.stack(xs), *([get_heuristic_policy_initial_state()] * len(env.agents)))
    return policy, state


def team_arrays(env: Any, obs: dict[str, Any], state: Any) -> tuple[Any, Any, Any]:
    """JaxMARL's per-agent dicts as our team's arrays, inside jitted code: observations (n_agents, obs_dim) and
    legal-action masks (n_agents, n_actions) in ``env.agents`` order, and the world state."""
    import jax.numpy as jnp

    avail = env.get_avail_actions(state)
    return (jnp.stack([obs[a] for a in env.agents]), obs["world_state"],
            jnp.stack([avail[a] for a in env.agents]).astype(bool))


_COMPILED: dict[str, tuple[Any, Any, Any]] = {}


class SMAXEnv(MultiAgentEnv):
    """A SMAX map (for example ``5m_vs_6m``) played by our team against SMAX's heuristic enemy.

    Each step is one jitted call (environment step, next legal-action mask and observations together), and
    the scripted policy another, because op-by-op JAX dispatch costs milliseconds per call on a busy CPU.
    """

    def __init__(self, map_name: str) -> None:
        jax, smax = import_jaxmarl()
        self._jax = jax
        scenario = smax.map_name_to_scenario(map_name)
        self._env = smax.HeuristicEnemySMAX(scenario=scenario)
        self.agents: list[str] = list(self._env.agents)
        self.episode_limit = int(self._env.max_steps)
        n_actions = int(self._env.action_spaces[self.agents[0]].n)
        obs_dim = int(self._env.observation_spaces[self.agents[0]].shape[0])
        self.spec = EnvSpec(map_name, len(self.agents), obs_dim, 1, "discrete", n_actions)
        self.n_enemies = int(self._env.num_enemies)
        enemy_types = {int(t) for t in np.asarray(scenario.unit_types)[int(scenario.num_allies):]}
        names = [self._env.unit_type_names[t] for t in enemy_types]
        self.smac_unit_health: float | None = None
        """The enemy units' health where :func:`smac_return` is exact on this map (one type in
        :data:`SMAC_EXACT_TYPES`), else None."""
        if len(enemy_types) == 1 and names[0] in SMAC_EXACT_TYPES:
            self.smac_unit_health = float(np.asarray(self._env.unit_type_health)[enemy_types.pop()])
        policy, self._initial_policy_state = heuristic_policy(self._env)
        if map_name not in _COMPILED:  # jitted once per map and process: compiling takes seconds
            _COMPILED[map_name] = (
                jax.jit(self._reset_arrays),
                jax.jit(self._step_arrays),
                jax.jit(lambda key, ps, obs: jax.vmap(policy)(jax.random.split(key, len(obs)), ps, obs)),
            )
        self._reset_fn, self._step_fn, self._policy_fn = _COMPILED[map_name]
        self._state: Any = None
        self._out: dict[str, Any] = {}

    # ------------------------------------------------------------------ jitted bodies
    def _arrays(self, obs: dict[str, Any], state: Any) -> dict[str, Any]:
        team_obs, world_state, legal = team_arrays(self._env, obs, state)
        return {"obs": team_obs, "world_state": world_state, "legal": legal, "alive": state.state.unit_alive}

    def _reset_arrays(self, key: Any) -> tuple[Any, Any, dict[str, Any]]:
        key, sub = self._jax.random.split(key)
        obs, state = self._env.reset(sub)
        return key, state, self._arrays(obs, state)

    def _step_arrays(self, key: Any, state: Any, actions: Any) -> tuple[Any, Any, dict[str, Any]]:
        key, sub = self._jax.random.split(key)
        acts = {a: actions[i] for i, a in enumerate(self.agents)}
        obs, state, rewards, dones, _ = self._env.step_env(sub, state, acts)
        out = self._arrays(obs, state)
        out["reward"], out["done"] = rewards[self.agents[0]], dones["__all__"]
        return key, state, out

    # ------------------------------------------------------------------ the interface
    def reset(self, seed: int | None = None) -> np.ndarray:
        key = np.array([0, 0 if seed is None else seed], dtype=np.uint32)  # == jax.random.PRNGKey(seed)
        self._key, self._state, out = self._reset_fn(key)
        self._out = {k: np.asarray(v) for k, v in out.items()}
        self._policy_state = self._initial_policy_state
        self._steps = 0
        self._return = 0.0
        return self._out["obs"].astype(np.float32)

    def step(self, actions: Any) -> Step:
        if self._state is None:
            raise ComatError(f"{self.spec.name}: call reset() before step() (and after an episode ends)")
        arr = self.check_actions(actions)
        legal = self._out["legal"]
        illegal = [i for i in range(self.spec.n_agents) if not legal[i, arr[i]]]
        if illegal:
            raise ComatError(f"{self.spec.name}: illegal action for agent(s) {illegal}: {arr.tolist()}")
        self._key, self._state, out = self._step_fn(self._key, self._state, arr.astype(np.int32))
        self._out = {k: np.asarray(v) for k, v in out.items()}
        self._steps += 1
        alive = self._out["alive"]
        won = bool(not alive[self.spec.n_agents :].any())
        lost = bool(not alive[: self.spec.n_agents].any())
        done = bool(self._out["done"])
        terminated = done and (won or lost)
        reward = float(self._out["reward"])
        self._return += reward
        info: dict[str, Any] = {"won": won, "battle_over": won or lost, "step": self._steps}
        if done:
            kills = int(self.n_enemies - alive[self.spec.n_agents :].sum())
            info["kills"] = kills
            if self.smac_unit_health is not None:  # SMAX pays the win only with a unit of ours alive (no draw)
                info["smac_return"] = smac_return(self._return, kills, won and not lost, self.n_enemies,
                                                  self.smac_unit_health)
        obs = self._out["obs"].astype(np.float32)
        step = Step(obs, reward, terminated, done and not terminated, info)
        if done:
            self._state = None
        return step

    def legal_actions(self) -> np.ndarray:
        """(n_agents, n_actions) bool; a dead unit may only stop (action 4)."""
        if self._state is None:
            raise ComatError(f"{self.spec.name}: no episode in progress")
        return np.array(self._out["legal"], dtype=bool)

    @property
    def battle_step(self) -> int:
        """Steps played since the last reset: 0 at a battle's first decision (a recurrent team restarts its
        memory there)."""
        return self._steps

    @property
    def jax_env(self) -> Any:
        """The JaxMARL environment underneath (``HeuristicEnemySMAX``), for code that jits its own loops."""
        return self._env

    def observations(self) -> np.ndarray:
        """(n_agents, obs_dim) float32: what the last reset or step returned."""
        if self._state is None:
            raise ComatError(f"{self.spec.name}: no episode in progress")
        return self._out["obs"].astype(np.float32)

    def state(self) -> np.ndarray | None:
        """SMAX's world state (state_dim,) float32."""
        if self._state is None:
            return None
        return self._out["world_state"].astype(np.float32)

    def heuristic_actions(self, rng: np.random.Generator, random_prob: float = 0.0) -> np.ndarray:
        """SMAX's scripted policy for our team; each agent instead acts at random with ``random_prob``.

        Random actions are drawn uniformly among the legal ones; a scripted action that is not legal (a dead
        unit) is replaced by a legal one too.
        """
        legal = self.legal_actions()
        key = np.array([1, int(rng.integers(2**31))], dtype=np.uint32)
        scripted, self._policy_state = self._policy_fn(key, self._policy_state, self._out["obs"])
        actions = np.asarray(scripted, dtype=np.int64)
        for i in range(self.spec.n_agents):
            if rng.random() < random_prob or not legal[i, actions[i]]:
                actions[i] = int(rng.choice(np.flatnonzero(legal[i])))
        return actions
