"""A tiny synthetic team whose agents are coupled, so that context is informative.

Agent i mostly copies its left neighbour's previous action (``a^i_t = 0.9 a^{i-1}_{t-1} + 0.4 u``, u fresh
uniform noise). Its next observation is driven by its own action and by the magnitude (not the sign) of that
neighbour's current action, so its own history does not reveal what the neighbour just did. Without the
neighbour's history an agent cannot predict its own next action well; with it (COMAT's context) it can. The
shared reward is highest when every observation stays near zero.
"""

from __future__ import annotations

import numpy as np

from comat_core.config import EnvSpec
from comat_core.data.dataset import MultiAgentDataset


def make_coupled_dataset(
    n_agents: int = 2,
    obs_dim: int = 3,
    act_dim: int = 2,
    n_episodes: int = 16,
    episode_len: int = 40,
    discrete: bool = False,
    n_actions: int = 5,
    seed: int = 0,
) -> MultiAgentDataset:
    """Generate the coupled dataset (deterministic in ``seed``).

    With ``discrete`` each agent copies its left neighbour's previous action with probability 0.7 and the
    legal-action masks hide a random subset of the other actions.
    """
    rng = np.random.default_rng(seed)
    n = n_episodes * episode_len
    a_dim = 1 if discrete else act_dim
    obs = np.zeros((n, n_agents, obs_dim), np.float32)
    act_f = np.zeros((n, n_agents, a_dim), np.float32)
    act_i = np.zeros((n, n_agents), np.int64)
    legals = np.ones((n, n_agents, n_actions), bool)
    own = rng.normal(0.0, 0.6, size=(a_dim, obs_dim))
    cross = rng.normal(0.0, 0.4, size=(a_dim, obs_dim))
    left = (np.arange(n_agents) - 1) % n_agents
    for ep in range(n_episodes):
        o = rng.normal(0.0, 0.5, size=(n_agents, obs_dim))
        prev_f = rng.uniform(-1, 1, size=(n_agents, a_dim))
        prev_i = rng.integers(0, n_actions, size=n_agents)
        for t in range(episode_len):
            k = ep * episode_len + t
            obs[k] = o
            if discrete:
                copy = rng.random(n_agents) < 0.7
                a_i = np.where(copy, prev_i[left], rng.integers(0, n_actions, size=n_agents))
                legal = rng.random((n_agents, n_actions)) < 0.7
                legal[np.arange(n_agents), a_i] = True
                legals[k] = legal
                act_i[k] = a_i
                a_vec = (a_i[:, None] / max(n_actions - 1, 1) * 2.0 - 1.0).astype(np.float64)
                prev_i = a_i
            else:
                a_vec = np.clip(0.9 * prev_f[left] + 0.4 * rng.uniform(-1, 1, size=(n_agents, a_dim)), -1, 1)
                act_f[k] = a_vec
                prev_f = a_vec
            drive = a_vec @ own + (a_vec[left] ** 2) @ cross
            o = 0.7 * o + drive + rng.normal(0.0, 0.05, size=o.shape)
    rewards = -np.mean(obs**2, axis=(1, 2)).astype(np.float32)
    truncations = np.zeros(n, bool)
    truncations[episode_len - 1 :: episode_len] = True
    spec = EnvSpec(
        name="synthetic-coupled",
        n_agents=n_agents,
        obs_dim=obs_dim,
        act_dim=a_dim,
        action_kind="discrete" if discrete else "continuous",
        n_actions=n_actions if discrete else 0,
    )
    return MultiAgentDataset(
        observations=obs,
        actions=act_i if discrete else act_f,
        rewards=rewards,
        terminals=np.zeros(n, bool),
        truncations=truncations,
        legals=legals if discrete else None,
        metadata={
            "env": spec.name,
            "env_spec": spec.to_dict(),
            "quality": "synthetic",
            "behaviour_policy": "coupled copy-left-neighbour policy",
            "seed": seed,
        },
    )
