"""Small builders shared by the core-library tests: tiny configs, random windows, seeded models."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from comat_core.artifact import LoadedModel
from comat_core.config import EnvSpec, ModelConfig
from comat_core.data.dataset import MultiAgentDataset
from comat_core.envs.base import MultiAgentEnv, Step
from comat_core.episode import AgentState
from comat_core.errors import ComatError
from comat_core.model import COMAT
from comat_core.tokenizer import Tokenizer


def tiny_config(n_agents: int = 2, **overrides: Any) -> ModelConfig:
    """A model small enough to run a forward in milliseconds (1 layer, 16 wide, 2-step history, 1-step horizon)."""
    base: dict[str, Any] = dict(
        n_agents=n_agents, obs_dim=3, act_dim=2, n_bins=7, context_len=2, horizon=1,
        n_embd=16, n_layer=1, n_head=2, dropout=0.0,
    )
    base.update(overrides)
    return ModelConfig(**base)


def tiny_model(config: ModelConfig, seed: int = 0) -> COMAT:
    """A seeded model in eval mode, with its zero-initialised parameters perturbed so no path is silent."""
    torch.manual_seed(seed)
    model = COMAT(config).eval()
    with torch.no_grad():
        # pos_emb and the head bias start at zero; give them values so a test cannot pass by a zero weight.
        model.pos_emb.normal_(0.0, 0.3)
        model.head_b.normal_(0.0, 0.3)
    return model


def random_tokens(config: ModelConfig, batch: int = 2, seed: int = 0) -> torch.Tensor:
    """Valid random tokens (B, A, L): every value below the vocabulary of its column."""
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, config.n_bins, (batch, config.n_agents, config.block_size), generator=g)


def all_valid(config: ModelConfig, batch: int = 2) -> torch.Tensor:
    return torch.ones(batch, config.window_steps, dtype=torch.bool)


def position(config: ModelConfig, step: int, col: int) -> int:
    """Window position of column ``col`` of window step ``step``."""
    return step * config.transition_dim + col


def planner_model(
    n_agents: int = 2, discrete: bool = False, context: str = "attention", seed: int = 0, perturb: bool = False,
    **overrides: Any,
) -> LoadedModel:
    """A small seeded model with its tokenizer for planner tests (3-dim observations; 2-dim continuous actions,
    or one of 5 discrete actions). ``perturb``: give the zero-initialised parameters values (see tiny_model)."""
    spec = EnvSpec(name="test", n_agents=n_agents, obs_dim=3, act_dim=1 if discrete else 2,
                   action_kind="discrete" if discrete else "continuous", n_actions=5 if discrete else 0)
    base: dict[str, Any] = dict(n_bins=8, n_embd=16, n_layer=2, n_head=2, dropout=0.0, context_len=3, horizon=2,
                                context=context)
    base.update(overrides)
    cfg = ModelConfig.for_env(spec, **base)
    torch.manual_seed(seed)
    model = COMAT(cfg).eval()
    if perturb:
        with torch.no_grad():
            model.pos_emb.normal_(0.0, 0.3)
            model.head_b.normal_(0.0, 0.3)
    rng = np.random.default_rng(seed)
    cols = rng.normal(size=(400, n_agents, cfg.transition_dim))
    if discrete:
        cols[:, :, 3] = rng.integers(0, 5, size=(400, n_agents))
    tok = Tokenizer.fit(cols, 3, cfg.act_dim, cfg.n_bins, n_actions=5 if discrete else 0)
    return LoadedModel(model, tok, spec, {})


def agent_states(config: ModelConfig, h: int, seed: int = 0, legal: np.ndarray | None = None) -> list[AgentState]:
    """Random states of every agent with ``h`` history steps (legal[i]: agent i's action mask, if given)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(config.n_agents):
        if config.n_actions:
            acts = rng.integers(0, config.n_actions, size=h)
        else:
            acts = rng.uniform(-1, 1, size=(h, config.act_dim))
        out.append(AgentState(rng.normal(size=config.obs_dim), rng.normal(size=(h, config.obs_dim)), acts,
                              rng.normal(size=h), None if legal is None else legal[i]))
    return out


def plan_results(plans: list[Any]) -> tuple[np.ndarray, np.ndarray]:
    """Every planned agent's action (as float rows) and predicted return, requests and agents in order."""
    acts = np.array([np.atleast_1d(a.action) for p in plans for a in p.agents], dtype=np.float64)
    return acts, np.array([a.predicted_return for p in plans for a in p.agents])


class Rendezvous(MultiAgentEnv):
    """The smallest winnable SMAX-like battle: ``n_agents`` units on a line of ``cells`` cells must all stand on
    the target cell at once within ``episode_limit`` steps (reward 1, a won battle; nothing else pays).

    Actions: 0 left, 1 stay, 2 right (a move off the line is illegal: legal-action masks as on SMAX). Each agent
    observes its position, the target's and the next agent's (scaled to [0, 1]), then columns that never vary,
    as SMAX's unit-type one-hots and padding do: a unit-type one-hot (every agent a "marine"), a one-hot of the
    agent's index (constant per agent, different between agents) and two padding zeros.
    """

    OBS_VARYING = 3
    """The observation columns that vary: own, target and next agent's positions; the other 6 are constant."""

    def __init__(self, n_agents: int = 2, cells: int = 5, episode_limit: int = 8) -> None:
        self.cells, self.episode_limit = cells, episode_limit
        self.spec = EnvSpec(name="rendezvous", n_agents=n_agents, obs_dim=self.OBS_VARYING + 2 + n_agents + 2,
                            act_dim=1, action_kind="discrete", n_actions=3)
        self.pos = np.zeros(n_agents, np.int64)
        self.target = 0
        self.t = 0

    def _obs(self) -> np.ndarray:
        n, scale = self.spec.n_agents, self.cells - 1
        out = np.zeros((n, self.spec.obs_dim), np.float32)
        out[:, 0] = self.pos / scale
        out[:, 1] = self.target / scale
        out[:, 2] = np.roll(self.pos, -1) / scale
        out[:, 3] = 1.0  # unit type: marine (the second type column stays 0)
        out[np.arange(n), 5 + np.arange(n)] = 1.0  # the agent's index
        return out

    def reset(self, seed: int | None = None) -> np.ndarray:
        rng = np.random.default_rng(seed)
        self.target = int(rng.integers(self.cells))
        self.pos = rng.integers(self.cells, size=self.spec.n_agents)
        while np.all(self.pos == self.target):
            self.pos = rng.integers(self.cells, size=self.spec.n_agents)
        self.t = 0
        return self._obs()

    def legal_actions(self) -> np.ndarray:
        legal = np.ones((self.spec.n_agents, 3), dtype=bool)
        legal[self.pos == 0, 0] = False
        legal[self.pos == self.cells - 1, 2] = False
        return legal

    def step(self, actions: Any) -> Step:
        arr = self.check_actions(actions)
        if not self.legal_actions()[np.arange(self.spec.n_agents), arr].all():
            raise ComatError(f"rendezvous: illegal action(s) {arr.tolist()} at positions {self.pos.tolist()}")
        self.pos = self.pos + arr - 1
        self.t += 1
        won = bool(np.all(self.pos == self.target))
        return Step(self._obs(), 1.0 if won else 0.0, won, not won and self.t >= self.episode_limit, {"won": won})

    def scripted(self, rng: np.random.Generator, noise: float) -> np.ndarray:
        """Every agent steps towards the target (stays on it), or with probability ``noise`` takes a uniformly
        random legal action."""
        actions = np.sign(self.target - self.pos) + 1
        legal = self.legal_actions()
        for i in range(self.spec.n_agents):
            if rng.random() < noise:
                actions[i] = rng.choice(np.flatnonzero(legal[i]))
        return actions.astype(np.int64)


def rendezvous_dataset(episodes: int, noise: float = 0.3, seed: int = 0) -> MultiAgentDataset:
    """Battles of :class:`Rendezvous` played by its scripted policy with ``noise``, through the dataset builder's
    own episode loop and assembly."""
    from comat_core.data.build import assemble, run_episode

    env = Rendezvous()
    played = [run_episode(env, lambda e, rng: env.scripted(rng, noise), seed * 1_000_003 + i,
                          np.random.default_rng([seed, i])) for i in range(episodes)]
    return assemble(env.spec, "good", played, seed, {f"scripted(noise={noise})": episodes}, 0.0)
