"""SMAX datasets built ``batch`` battles at a time, in one jitted, vmapped loop (``comat data build --batch``).

The one-by-one build (:func:`comat_core.data.build.build_dataset`) crosses from JAX to numpy twice a step;
here a round of ``batch`` battles runs to its end (the 100-step limit) inside ``lax.scan``, the level's actor
(the shipped team's actor, or SMAX's heuristic with random legal actions) inside the same jitted step, and
only the finished trajectories come back. Battle ``i`` of a build with seed ``s`` draws every random number
from ``fold_in(PRNGKey(s), i)``, so the same arguments give the same arrays whatever the batch size; they are
other random streams than the one-by-one build's, so the two builds are different (equally valid) datasets.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from comat_core.data.build import SMAX_RANDOM_PROB, SMAX_TEAM_LEVEL, Episode, assemble
from comat_core.data.dataset import MultiAgentDataset
from comat_core.envs.registry import make_env, task_info
from comat_core.envs.smax import SMAXEnv, heuristic_policy, import_jaxmarl, team_arrays
from comat_core.envs.team_policy import TeamPolicy, gru_cell, team_path
from comat_core.errors import ComatError


def _actor(jax: Any, env: Any, quality: str, map_name: str, n_agents: int) -> tuple[str, Callable[..., Any], Any]:
    """(behaviour name, act(key, obs (A, D), legal (A, n), policy_state) -> (actions, policy_state), the
    policy_state a battle starts from): a recurrent team's state is its agents' hidden states, the heuristic's
    its own."""
    jnp = jax.numpy
    stem = team_path(map_name, SMAX_TEAM_LEVEL[quality])
    if stem.with_suffix(".json").exists():
        team = TeamPolicy.load(stem)
        layers = [(jnp.asarray(w.T), jnp.asarray(b)) for w, b in team.layers]
        gru = None if team.gru is None else [jnp.asarray(x) for x in team.gru]

        def act_team(key: Any, obs: Any, legal: Any, policy_state: Any) -> tuple[Any, Any]:
            x, h = obs, policy_state
            for i, (w, b) in enumerate(layers):
                if gru is not None and i == team.gru_after:
                    h = x = gru_cell(jnp, x, h, *gru)
                x = x @ w + b
                if i < len(layers) - 1:
                    x = jax.nn.relu(x)
            return jax.random.categorical(key, jnp.where(legal, x, -jnp.inf)), h

        return stem.name, act_team, jnp.asarray(team.initial_state(n_agents))

    prob = SMAX_RANDOM_PROB[quality]
    policy, policy0 = heuristic_policy(env)

    def act_heuristic(key: Any, obs: Any, legal: Any, policy_state: Any) -> tuple[Any, Any]:
        k_pol, k_coin, k_rand = jax.random.split(key, 3)
        n = obs.shape[0]
        scripted, policy_state = jax.vmap(policy)(jax.random.split(k_pol, n), policy_state, obs)
        random = jax.random.categorical(k_rand, jnp.where(legal, 0.0, -jnp.inf))
        ok = jnp.take_along_axis(legal, scripted[:, None], 1)[:, 0]
        use_random = (jax.random.uniform(k_coin, (n,)) < prob) | ~ok
        return jnp.where(use_random, random, scripted), policy_state

    return f"smax-heuristic(random_prob={prob})", act_heuristic, policy0


def build_smax_batched(map_name: str, quality: str, episodes: int, seed: int = 0, batch: int = 64,
                       progress: Callable[[int], None] | None = None) -> MultiAgentDataset:
    """``episodes`` battles of ``map_name`` at ``quality``, ``batch`` at a time; calls ``progress(steps)`` per
    finished battle."""
    if task_info(map_name).family != "smax":
        raise ComatError(f"--batch builds SMAX maps only, not {map_name}")
    if quality not in SMAX_TEAM_LEVEL:
        raise ComatError(f"unknown quality {quality!r} for {map_name}; known: {list(SMAX_TEAM_LEVEL)}")
    if episodes < 1 or batch < 1:
        raise ComatError(f"episodes and batch must be >= 1, got {episodes} and {batch}")
    jax, _ = import_jaxmarl()
    jnp = jax.numpy
    start = time.monotonic()
    with make_env(map_name) as adapter:
        assert isinstance(adapter, SMAXEnv)
        spec, limit = adapter.spec, adapter.episode_limit
        env = adapter.jax_env
        n_agents = spec.n_agents
        name, act, policy0 = _actor(jax, env, quality, map_name, n_agents)

        def battle(key: Any) -> dict[str, Any]:
            k_reset, key = jax.random.split(key)
            obs, state = env.reset(k_reset)
            o, ws, legal = team_arrays(env, obs, state)

            def step(carry: Any, _: Any) -> tuple[Any, dict[str, Any]]:
                key, state, o, ws, legal, policy_state, over = carry
                key, k_act, k_env = jax.random.split(key, 3)
                actions, policy_state = act(k_act, o, legal, policy_state)
                acts = {a: actions[i] for i, a in enumerate(adapter.agents)}
                n_obs, n_state, rewards, dones, _ = env.step_env(k_env, state, acts)
                alive = n_state.state.unit_alive
                won, lost = ~alive[n_agents:].any(), ~alive[:n_agents].any()
                record = {"obs": o, "state": ws, "legal": legal, "action": actions,
                          "reward": rewards[adapter.agents[0]], "done": dones["__all__"], "won": won,
                          "lost": lost, "valid": ~over}
                keep = lambda new, old: jax.tree.map(lambda x, y: jnp.where(over, y, x), new, old)  # noqa: E731
                n_o, n_ws, n_legal = team_arrays(env, n_obs, n_state)
                carry = (key, keep(n_state, state), keep(n_o, o), keep(n_ws, ws), keep(n_legal, legal),
                         policy_state, over | dones["__all__"])
                return carry, record

            carry = (key, state, o, ws, legal, policy0, jnp.bool_(False))
            return jax.lax.scan(step, carry, None, length=limit)[1]

        play = jax.jit(jax.vmap(battle))
        base = jax.random.PRNGKey(seed)
        played: list[Episode] = []
        for first in range(0, episodes, batch):
            ids = np.arange(first, min(first + batch, episodes))
            padded = np.resize(ids, batch)  # a full batch every round: one compiled shape
            keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.asarray(padded))
            rec = {k: np.asarray(v) for k, v in play(keys).items()}
            for b in range(len(ids)):
                n = int(rec["valid"][b].sum())
                ep = Episode(observations=list(rec["obs"][b, :n].astype(np.float32)),
                             actions=list(rec["action"][b, :n].astype(np.int64)),
                             rewards=[float(r) for r in rec["reward"][b, :n]],
                             legals=list(rec["legal"][b, :n]), states=list(rec["state"][b, :n].astype(np.float32)))
                over = bool(rec["won"][b, n - 1] or rec["lost"][b, n - 1])
                ep.terminated, ep.truncated = over, not over
                ep.won = bool(rec["won"][b, n - 1])
                played.append(ep)
                if progress is not None:
                    progress(n)
    ds = assemble(spec, quality, played, seed, {name: episodes}, time.monotonic() - start)
    ds.metadata["built_with"] = f"jitted vmapped rounds of {batch} battles (comat_core.data.smax_batch)"
    return ds
