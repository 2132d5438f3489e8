"""Rebuild offline datasets deterministically from the shipped behaviour policies.

Quality levels (D4RL's for MuJoCo, OG-MARL's for the SMAC-style tasks):

* ``random``: uniform random actions.
* ``medium`` / ``expert``: episodes sampled from the shipped ``<env>-medium`` / ``<env>-expert`` policy.
* ``medium-replay``: episodes sampled, in equal shares, from the policy snapshots saved along the medium
  policy's training run (``<env>-medium-replay/``), oldest first: what the learner saw on its way to medium.
* ``medium-expert``: the medium episodes followed by as many expert episodes.
* ``good`` / ``medium`` / ``poor`` (SMAX), as OG-MARL defines them, by a trained team's win rate: episodes
  sampled from the shipped MAPPO team ``<map>-team`` (good), an earlier checkpoint of its run
  (``<map>-medium``) and an early one (``<map>-poor``); see :mod:`comat_lab.behaviour.train_smax`. A map with no
  trained team shipped falls back to SMAX's heuristic policy taking a uniformly random legal action with
  probability 0, 0.25 and 0.5 (:data:`SMAX_RANDOM_PROB`), and its metadata says so.

Episode ``i`` of a build with seed ``s`` resets the simulator with ``s * 1_000_003 + i`` and draws its actions
from ``numpy.random.default_rng([s, i])``, so the same arguments give the same arrays and sha256.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from comat_core.config import EnvSpec
from comat_core.data.dataset import MultiAgentDataset
from comat_core.envs.base import MultiAgentEnv
from comat_core.envs.mamujoco import MaMuJoCoEnv
from comat_core.envs.policies import MLPPolicy, load_shipped_policy, policies_dir
from comat_core.envs.registry import make_env, task_info
from comat_core.envs.scores import has_references, normalized_score
from comat_core.envs.smax import SMAXEnv
from comat_core.envs.team_policy import FORMATS as TEAM_FORMATS
from comat_core.envs.team_policy import TeamPolicy, team_path
from comat_core.errors import ComatError

SMAX_RANDOM_PROB = {"good": 0.0, "medium": 0.25, "poor": 0.5}
SMAX_TEAM_LEVEL = {"good": "team", "medium": "medium", "poor": "poor"}
ActFn = Callable[[MultiAgentEnv, np.random.Generator], np.ndarray]


@dataclass
class Episode:
    """One episode's arrays, time-major."""

    observations: list[np.ndarray] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    legals: list[np.ndarray] = field(default_factory=list)
    states: list[np.ndarray] = field(default_factory=list)
    terminated: bool = False
    truncated: bool = False
    won: bool = False


def run_episode(env: MultiAgentEnv, act: ActFn, reset_seed: int, rng: np.random.Generator) -> Episode:
    """Play one episode with ``act(env, rng)`` choosing each step's actions."""
    ep = Episode()
    obs = env.reset(seed=reset_seed)
    while True:
        legal, state = env.legal_actions(), env.state()
        actions = act(env, rng)
        step = env.step(actions)
        ep.observations.append(obs)
        ep.actions.append(np.asarray(actions))
        ep.rewards.append(step.reward)
        if legal is not None:
            ep.legals.append(legal)
        if state is not None:
            ep.states.append(state)
        obs = step.observations
        if step.terminated or step.truncated:
            ep.terminated, ep.truncated = step.terminated, step.truncated
            ep.won = bool(step.info.get("won", False))
            return ep


def policy_actor(policy: MLPPolicy, stochastic: bool = True) -> ActFn:
    """Drive a MaMuJoCo task with a single-agent policy through the exact global -> local action map."""

    def act(env: MultiAgentEnv, rng: np.random.Generator) -> np.ndarray:
        if not isinstance(env, MaMuJoCoEnv):
            raise ComatError(f"a single-agent MuJoCo policy cannot drive {env.spec.name}")
        global_action = policy.act(env.state(), rng if stochastic else None)
        return env.global_to_local_action(global_action)

    return act


def mean_action_return(env_name: str, policy: str, seed: int, steps: int) -> float:
    """The shipped behaviour policy ``policy``'s return with its mean actions over the first ``steps`` steps of
    the episode reset with ``seed``: the reference a model's closed-loop return is read against."""
    env = make_env(env_name)
    act = policy_actor(load_shipped_policy(policy), stochastic=False)
    env.reset(seed=seed)
    total = 0.0
    for _ in range(steps):
        out = env.step(act(env, np.random.default_rng(seed)))
        total += out.reward
        if out.terminated or out.truncated:
            break
    env.close()
    return total


def random_actor(env: MultiAgentEnv, rng: np.random.Generator) -> np.ndarray:
    """Uniform random continuous actions in the task's bounds."""
    spec = env.spec
    return rng.uniform(spec.action_low, spec.action_high, (spec.n_agents, spec.act_dim)).astype(np.float32)


def smax_actor(random_prob: float) -> ActFn:
    """SMAX's heuristic policy, each agent acting uniformly at random (legally) with ``random_prob``."""

    def act(env: MultiAgentEnv, rng: np.random.Generator) -> np.ndarray:
        if not isinstance(env, SMAXEnv):
            raise ComatError(f"SMAX's heuristic policy cannot drive {env.spec.name}")
        return env.heuristic_actions(rng, random_prob)

    return act


def team_actor(team: TeamPolicy, greedy: bool = False) -> ActFn:
    """Sample each agent's action from a trained SMAX team over its legal actions (its argmax when ``greedy``); a
    recurrent team carries its agents' hidden states from step to step and restarts them at each battle's first
    step."""
    memory: dict[str, np.ndarray | None] = {"state": None}

    def act(env: MultiAgentEnv, rng: np.random.Generator) -> np.ndarray:
        if not isinstance(env, SMAXEnv):
            raise ComatError(f"a SMAX team cannot drive {env.spec.name}")
        state = None if env.battle_step == 0 else memory["state"]
        actions, memory["state"] = team.act_step(env.observations(), env.legal_actions(), rng, state, greedy)
        return actions

    return act


def smax_behaviour(env_name: str, quality: str) -> tuple[str, ActFn]:
    """The (name, actor) of a SMAX level: the shipped team's level when there is one, else the heuristic."""
    stem = team_path(env_name, SMAX_TEAM_LEVEL[quality])
    if stem.with_suffix(".json").exists():
        return stem.name, team_actor(TeamPolicy.load(stem))
    prob = SMAX_RANDOM_PROB[quality]
    return f"smax-heuristic(random_prob={prob})", smax_actor(prob)


def _snapshot_actors(env_name: str) -> list[tuple[str, ActFn]]:
    folder = policies_dir() / f"{env_name}-medium-replay"
    stems = sorted(p.with_suffix("") for p in folder.glob("*.safetensors"))
    if not stems:
        raise ComatError(f"no medium-replay snapshots shipped for {env_name} (expected them in {folder.name}/)")
    return [(f"{env_name}-medium-replay/{s.name}", policy_actor(MLPPolicy.load(s))) for s in stems]


def plan_episodes(env_name: str, quality: str, episodes: int) -> list[tuple[str, ActFn]]:
    """The (behaviour name, actor) of every episode of a build, in order."""
    family = task_info(env_name).family
    known = task_info(env_name).qualities + (("random",) if family == "mamujoco" else ())
    if quality not in known:
        raise ComatError(f"unknown quality {quality!r} for {env_name}; known: {list(known)}")
    if family == "smax":
        return [smax_behaviour(env_name, quality)] * episodes
    if quality == "random":
        return [("uniform-random", random_actor)] * episodes
    if quality in ("medium", "expert"):
        name = f"{env_name}-{quality}"
        return [(name, policy_actor(load_shipped_policy(name)))] * episodes
    if quality == "medium-expert":
        half = episodes // 2
        return plan_episodes(env_name, "medium", episodes - half) + plan_episodes(env_name, "expert", half)
    snaps = _snapshot_actors(env_name)
    return [snaps[i * len(snaps) // episodes] for i in range(episodes)]


def iter_episodes(env: MultiAgentEnv, quality: str, episodes: int, seed: int) -> Iterator[tuple[str, Episode]]:
    """Play the episodes of a build on ``env`` one by one, yielding (behaviour name, episode)."""
    if episodes < 1:
        raise ComatError(f"episodes must be >= 1, got {episodes}")
    plan = plan_episodes(env.spec.name, quality, episodes)
    for i, (name, act) in enumerate(plan):
        rng = np.random.default_rng([seed, i])
        yield name, run_episode(env, act, seed * 1_000_003 + i, rng)


def build_dataset(
    env_name: str, quality: str, episodes: int, seed: int = 0, progress: Callable[[int], None] | None = None,
    batch: int = 0,
) -> MultiAgentDataset:
    """Build ``episodes`` episodes of ``env_name`` at ``quality``; calls ``progress(steps)`` per episode.

    ``batch`` > 0 (SMAX maps only) plays that many battles at a time in one jitted, vmapped loop
    (:func:`comat_core.data.smax_batch.build_smax_batched`): other random streams than one by one."""
    if batch:
        from comat_core.data.smax_batch import build_smax_batched

        return build_smax_batched(env_name, quality, episodes, seed=seed, batch=batch, progress=progress)
    plan_episodes(env_name, quality, 1)  # fail on a bad name before starting a simulator
    start = time.monotonic()
    played: list[Episode] = []
    behaviours: dict[str, int] = {}
    with make_env(env_name) as env:
        for name, ep in iter_episodes(env, quality, episodes, seed):
            played.append(ep)
            behaviours[name] = behaviours.get(name, 0) + 1
            if progress is not None:
                progress(len(ep.rewards))
        spec = env.spec
    return assemble(spec, quality, played, seed, behaviours, time.monotonic() - start)


def policy_details(behaviours: dict[str, int]) -> dict[str, Any]:
    """How each shipped policy among ``behaviours`` was trained and how it evaluated (from its JSON)."""
    out: dict[str, Any] = {}
    for name in behaviours:
        meta_path = (policies_dir() / name).with_suffix(".json")
        if not meta_path.exists():
            continue
        meta = json.loads(meta_path.read_text())  # both formats keep how they were made under "info"
        info = meta.get("info", {})
        keys = _TEAM_DETAILS if meta.get("format") in TEAM_FORMATS else _POLICY_DETAILS
        out[name] = {k: info[k] for k in keys if k in info}
    return out


_POLICY_DETAILS = ("algo", "env_id", "timesteps", "wall_minutes", "eval")
_TEAM_DETAILS = ("trained_with", "env_steps", "wall_s", "evaluation")


def _last_step_flag(n: int, flag: bool) -> np.ndarray:
    out = np.zeros(n, dtype=bool)
    out[-1] = flag
    return out


def assemble(
    spec: EnvSpec, quality: str, played: list[Episode], seed: int, behaviours: dict[str, int], seconds: float
) -> MultiAgentDataset:
    """Stack played episodes into a :class:`MultiAgentDataset` with its metadata."""
    env_name = spec.name
    cat = np.concatenate
    term = cat([_last_step_flag(len(e.rewards), e.terminated) for e in played])
    trunc = cat([_last_step_flag(len(e.rewards), e.truncated) for e in played])
    act_dtype = np.int64 if spec.discrete else np.float32
    ds = MultiAgentDataset(
        observations=cat([np.stack(e.observations) for e in played]).astype(np.float32),
        actions=cat([np.stack(e.actions) for e in played]).astype(act_dtype),
        rewards=cat([np.asarray(e.rewards, dtype=np.float32) for e in played]),
        terminals=term,
        truncations=trunc,
        legals=cat([np.stack(e.legals) for e in played]).astype(bool) if spec.discrete else None,
        states=cat([np.stack(e.states) for e in played]).astype(np.float32) if played[0].states else None,
    )
    returns = ds.episode_returns()
    meta: dict[str, Any] = {
        "env": env_name,
        "env_spec": spec.to_dict(),
        "quality": quality,
        "seed": seed,
        "episodes": len(played),
        "behaviour_policy": behaviours,
        "behaviour_details": policy_details(behaviours),
        "return_mean": float(returns.mean()),
        "return_std": float(returns.std()),
        "build_seconds": round(seconds, 2),
    }
    if spec.discrete:
        meta["win_rate"] = float(np.mean([e.won for e in played]))
    if has_references(env_name):
        meta["normalized_score"] = normalized_score(env_name, meta["return_mean"])
        meta["normalized_score_ours"] = normalized_score(env_name, meta["return_mean"], reference="ours")
    ds.metadata = meta
    return ds
